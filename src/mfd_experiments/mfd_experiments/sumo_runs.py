"""One strategy on SUMO (`SumoPlant`) in closed loop with the coordinator, as a table row and trajectory.

The row has the columns of `mfd-experiment` (`outputs.COLUMNS`) with mode "sumo"; the
trajectory the same per-step arrays plus one entry per vehicle (request, entry, exit
times, group), for the travel-time figure.  Strategy "none" runs SUMO under the plant's
default command, with no coordinator (no control).
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass

import numpy as np

from mfd_coordinator.coordinator import controller, tracking_errors
from mfd_experiments.outputs import (
    FAILED_SOURCES,
    guide_time_columns,
    plant_columns,
    solve_time_columns,
    tracking_columns,
)
from mfd_experiments.run import (
    RunOutput,
    RunSpec,
    deadline_of,
    no_solves,
    run_safely,
    step_arrays,
    step_limit,
    step_progress,
    world,
)
from mfd_model.metrics import trajectory_arrays
from mfd_model.runner import everyone_exited, run
from mfd_sim.sumo.bridge import SumoPlant
from mfd_sim.sumo.scenario import SumoScenario

SUMO_MODE = "sumo"
# SUMO's own default (300 s) clears a jam by teleporting its vehicles and so hides
# the congestion a comparison must see; a vehicle stuck this long is rather a
# deadlock of the grid's signals, which teleporting resolves (counted per run)
TELEPORT_S = 1800.0


def execute_sumo_run(scn: SumoScenario, spec: RunSpec, report=None, teleport_s: float = TELEPORT_S,
                     metering: str = "gates") -> RunOutput:
    """`spec.strategy` on a fresh SUMO run of `scn` until every vehicle has exited (or the step limit)."""
    report = report or (lambda *a, **k: None)
    net = scn.net
    limit = step_limit(net, spec)
    coord = None if spec.config is None else spec.config.coordinator(net)
    report("start", total=limit)
    t0 = time.perf_counter()
    with SumoPlant(scn, seed=spec.seed, teleport_s=teleport_s, metering=metering) as plant:
        # SUMO is the world: only what the coordinator sees of it can be made uncertain
        w = world(net, spec, plant)
        decide = controller(coord, scn.scenario, w.observe) if coord is not None else None
        trace = run(plant, decide, limit, on_step=step_progress(report))
        vehicles = list(plant.vehicles.values())
        # the station's count of `max_wait_beside_free_chargers_steps` beside each EV's own
        counts = {**plant.counts, "max_ev_wait_beside_free_chargers_steps": plant.longest_ev_wait_steps}
    wall = time.perf_counter() - t0
    per_vehicle = {
        "veh_request_s": np.array([v.trip.depart_s for v in vehicles]),
        "veh_entered_s": np.array([v.admitted_s for v in vehicles]),
        "veh_exited_s": np.array([v.exited_s for v in vehicles]),
        "veh_group": np.array([v.trip.group for v in vehicles], dtype=int),
        "veh_charge_s": np.array([max(v.charge_end_s - v.charge_start_s, 0.0) for v in vehicles]),
        "sumo_counts": np.array([f"{k}={v}" for k, v in counts.items()]),
    }
    row, traj = row_and_trajectory(net, scn.scenario, spec, SUMO_MODE, trace, coord, wall, per_vehicle,
                                   plant_columns(counts))
    report("done")
    return RunOutput(spec, row, traj, extra={"counts": counts})


def execute_mfd_run(net, spec: RunSpec, report=None) -> RunOutput:
    """The same strategy on the MFD plant (mode "mpc"; "none": the plant's default command)."""
    report = report or (lambda *a, **k: None)
    scenario = net.scenario(spec.scenario)
    coord = None if spec.config is None else spec.config.coordinator(net)
    limit = step_limit(net, spec)
    report("start", total=limit)
    t0 = time.perf_counter()
    w = world(net, spec)
    trace = run(w.plant, controller(coord, scenario, w.observe) if coord is not None else None, limit,
                step_progress(report))
    row, traj = row_and_trajectory(net, scenario, spec, "mpc", trace, coord, time.perf_counter() - t0, {})
    report("done")
    return RunOutput(spec, row, traj)


@dataclass(frozen=True)
class SumoRuns:
    """`run_all`'s `execute` for SUMO: a spec on a fresh SUMO run of its scenario's files.

    A run that raises comes back as a failed row, so the others go on.
    """

    scenarios: dict  # (scenario name, seed) -> SumoScenario
    teleport_s: float = TELEPORT_S  # SUMO's --time-to-teleport; -1: never
    metering: str = "gates"  # SumoPlant's perimeter metering: gates or signals

    def __call__(self, net, spec: RunSpec, report=None) -> RunOutput:
        return run_safely(lambda _, s, r: execute_sumo_run(self.scenarios[s.scenario, s.seed], s, r, self.teleport_s,
                                                           self.metering), net, spec, report)


def mfd_runs(net, spec: RunSpec, report=None) -> RunOutput:
    """`run_all`'s `execute` for the same strategies on the MFD plant (a failure as its row)."""
    return run_safely(execute_mfd_run, net, spec, report)


def row_and_trajectory(net, scenario, spec: RunSpec, mode: str, trace, coord, wall: float, extra: dict,
                       counted: dict | None = None):
    """A table row with `outputs.COLUMNS` (and `counted`: what the plant counted, `outputs.PLANT_COLUMNS`)
    and the trajectory arrays of one run, which keep the row and the spec, so a sweep resumes."""
    records, state = trace.records, trace.final_state
    statuses = trace.reports if coord is not None else []
    steps = len(records)
    tracking = tracking_errors(net, records, statuses) if coord is not None else np.full(steps, np.nan)
    cols = step_arrays(statuses, steps) if coord is not None else no_solves(steps)
    times = cols["solve_time_s"][cols["solved"]]
    demand_over = state.step * net.sampling_time_s / 60.0 >= scenario.end_min
    row = {
        "scenario": scenario.name,
        "strategy": spec.strategy,
        "replication": spec.replication or 0,
        "mode": mode,
        **spec.columns(),
        **trace.metrics.as_dict(),
        "all_exited": bool(demand_over and everyone_exited(state.vehicles_present(), state.requested)),
        "vehicles_remaining": float(state.vehicles_present()),
        **tracking_columns(tracking),
        "solves": int(cols["solved"].sum()),
        "solver_failures": int(sum(1 for s in statuses if s.source in FAILED_SOURCES)),
        **solve_time_columns(times, deadline_of(spec.config)),
        **guide_time_columns(cols["guide_time_s"]),
        "build_time_s": float(coord.build_time_s) if coord is not None else 0.0,
        "wall_time_s": wall,
        **(counted or {}),
        "error": "",
    }
    traj = {
        **trajectory_arrays(net, records),
        "tracking_error_veh": tracking,
        **cols,
        **extra,
        "scenario": scenario.name,
        "strategy": spec.strategy,
        "mode": mode,
        "horizon": row["horizon"],
        "control_period": row["control_period"],
        "solver": row["solver"],
        "seed": spec.seed,
        "sampling_time_s": float(net.sampling_time_s),
        "deadline_s": deadline_of(spec.config),
        "demand_end_min": float(scenario.end_min),
        "region_ids": np.array([str(r) for r in net.region_ids]),
        "build_time_s": row["build_time_s"],
        "wall_time_s": wall,
        "replication": spec.replication or 0,
        "spec": spec.as_json(),
        "row": json.dumps(row),
    }
    return row, traj
