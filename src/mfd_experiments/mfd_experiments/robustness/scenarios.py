"""The fault scenarios of `mfd-robustness`, each run against the fault-free closed loop.

`SCENARIOS` names them; `run_all` builds the network (`network`), runs the
fault-free closed loop without ROS as the reference, runs the chosen
scenarios (`lockstep`: ``fault-free``, ``drop``, ``delay``,
``simulator-restart``; `coordinator_kill`; `coordinator_faults`: ``coordinator-freeze``,
``standby-kill``, ``standby-freeze``; `solver_failure`) and sums up
their reports.
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path
from typing import Callable

from mfd_coordinator.lp.settings import ProblemSettings
from mfd_experiments.closed_loop import run_closed_loop
from mfd_experiments.robustness.coordinator_faults import FAULTS, run_coordinator_fault
from mfd_experiments.robustness.coordinator_kill import run_coordinator_kill
from mfd_experiments.robustness.lockstep import run_relay_scenario, run_simulator_restart
from mfd_experiments.robustness.network import Setup, small_network_dict, write_network
from mfd_experiments.robustness.relay import HOLD_STEPS, delay_fate, drop_fate
from mfd_experiments.robustness.report import FAULT_KEYS, METRIC_KEYS, RunReport, pct, row_text
from mfd_experiments.robustness.solver_failure import run_solver_failure
from mfd_model.network import load_network
from mfd_sim.plant import run_plant

SCENARIOS = ("fault-free", "drop", "delay", "coordinator-kill", *FAULTS, "solver-failure", "simulator-restart")


def run_all(
    grid: int = 3,
    mean_veh_per_h: float = 3300.0,
    horizon: int = 5,
    seeds: int = 1,
    scenarios: tuple = SCENARIOS,
    domain_id: int | None = None,
    progress: Callable[[str], None] | None = None,
) -> dict:
    unknown = [s for s in scenarios if s not in SCENARIOS]
    if unknown:
        raise ValueError(f"scenarios: unknown {unknown[0]!r} (one of {', '.join(SCENARIOS)})")
    t0 = time.monotonic()
    d = small_network_dict(grid, mean_veh_per_h)
    reports: list[RunReport] = []
    with tempfile.TemporaryDirectory(prefix="mfd-robustness-") as tmp:
        net_path = write_network(d, Path(tmp))
        net = load_network(net_path)
        baseline = run_closed_loop(net, net.scenario(), ProblemSettings(horizon=horizon))
        _, no_control, _ = run_plant(net, net.scenario())
        setup = Setup(net, net_path, horizon, baseline, domain_id)

        def add(rep: RunReport):
            reports.append(rep)
            if progress is not None:
                progress(row_text(rep))

        for name in scenarios:
            if name == "fault-free":
                add(run_relay_scenario(setup, name, lambda k: 0, None))
            elif name in ("drop", "delay"):
                for seed in range(seeds):
                    fate = drop_fate(seed) if name == "drop" else delay_fate(seed)
                    add(run_relay_scenario(setup, name, fate, seed))
            elif name == "coordinator-kill":
                add(run_coordinator_kill(setup))
            elif name in FAULTS:
                add(run_coordinator_fault(setup, name))
            elif name == "solver-failure":
                for mode, count in (("time-limit", 3), ("infeasible", 3), ("exception", horizon + 2)):
                    add(run_solver_failure(setup, mode, count=count))
            elif name == "simulator-restart":
                add(run_simulator_restart(setup))
    bm = baseline.metrics.as_dict()
    faults = sum(r.faults.get(k, 0) for r in reports for k in FAULT_KEYS)
    return {
        "network": {"name": net.name, "regions": net.n_regions, "grid": grid, "mean_veh_per_h": mean_veh_per_h,
                    "horizon": horizon, "hold_steps": HOLD_STEPS, "sampling_time_s": net.sampling_time_s},
        "baseline": bm,
        "no_control": {**no_control.as_dict(), "degradation_pct": {k: pct(no_control.as_dict()[k], bm[k])
                                                                    for k in METRIC_KEYS}},
        "runs": [r.as_dict() for r in reports],
        "totals": {
            "runs": len(reports),
            "faults_injected": faults,
            "crashes": sum(len(r.crashes) for r in reports),
            "vehicles_lost_max": max((r.vehicles_lost for r in reports), default=0.0),
            "incomplete_runs": sum(not r.completed or not r.all_exited for r in reports),
            "fallback_not_as_documented": sum(not r.fallback_as_documented for r in reports),
            "worst_avg_total_min_pct": max((r.degradation_pct.get("avg_total_min", 0.0) for r in reports), default=0.0),
        },
        "wall_time_s": time.monotonic() - t0,
    }
