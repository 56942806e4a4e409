"""`mfd-robustness`: closed-loop faults on a small network, measured against the fault-free run.

`scenarios` (the scenario names and `run_all`), `network` (the small network
and what each run is given), `lockstep` (the ROS runs in this process),
`coordinator_kill` (the coordinator as a killed child process),
`coordinator_faults` (a frozen coordinator, and a standby taking over a killed
or frozen primary),
`solver_failure` (the failing solver, without ROS), `relay` (commands dropped
or delayed, and the rule they must follow), `report` (what each run reports),
`cli` (the command).  The names a caller needs are re-exported here.
"""

from mfd_experiments.robustness.cli import main
from mfd_experiments.robustness.coordinator_faults import run_coordinator_fault
from mfd_experiments.robustness.coordinator_kill import run_coordinator_kill
from mfd_experiments.robustness.lockstep import run_relay_scenario, run_simulator_restart
from mfd_experiments.robustness.network import Setup, small_network_dict, write_network
from mfd_experiments.robustness.relay import HOLD_STEPS, CommandRelay, delay_fate, drop_fate, expected_sources
from mfd_experiments.robustness.report import RunReport, conservation_gap, markdown
from mfd_experiments.robustness.scenarios import SCENARIOS, run_all
from mfd_experiments.robustness.solver_failure import FAILURE_MODES, FailingSolver, run_solver_failure

__all__ = [
    "FAILURE_MODES", "HOLD_STEPS", "SCENARIOS", "CommandRelay", "FailingSolver", "RunReport", "Setup",
    "conservation_gap", "delay_fate", "drop_fate", "expected_sources", "main", "markdown", "run_all",
    "run_coordinator_fault", "run_coordinator_kill", "run_relay_scenario", "run_simulator_restart",
    "run_solver_failure", "small_network_dict", "write_network",
]
