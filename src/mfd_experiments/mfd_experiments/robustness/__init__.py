"""`mfd-robustness`: closed-loop faults on a small network, measured against the fault-free run.

`scenarios` (the fault runs), `relay` (commands dropped or delayed, and the
rule they must follow), `report` (what each run reports), `cli` (the
command).  The names a caller needs are re-exported here.
"""

from mfd_experiments.robustness.cli import main
from mfd_experiments.robustness.relay import HOLD_STEPS, CommandRelay, delay_fate, drop_fate, expected_sources
from mfd_experiments.robustness.report import RunReport, conservation_gap, markdown
from mfd_experiments.robustness.scenarios import (
    FAILURE_MODES,
    SCENARIOS,
    FailingSolver,
    Setup,
    run_all,
    run_coordinator_kill,
    run_relay_scenario,
    run_simulator_restart,
    run_solver_failure,
    small_network_dict,
    write_network,
)

__all__ = [
    "FAILURE_MODES", "HOLD_STEPS", "SCENARIOS", "CommandRelay", "FailingSolver", "RunReport", "Setup",
    "conservation_gap", "delay_fate", "drop_fate", "expected_sources", "main", "markdown", "run_all",
    "run_coordinator_kill", "run_relay_scenario", "run_simulator_restart", "run_solver_failure",
    "small_network_dict", "write_network",
]
