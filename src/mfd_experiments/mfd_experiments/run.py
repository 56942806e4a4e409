"""One experiment run: a scenario under a coordinator configuration on the plant, as a table row and trajectory.

`execute_run` runs one `RunSpec` in closed loop (rolling horizon, "mpc") or
open loop, on the plant or on the LP's own model, and returns its row and
per-step trajectory; `run_safely` turns a run that raised into a failed row.
Running many is `executors.run_all`'s job, showing their progress
`progress.ProgressBoard`'s.
"""

from __future__ import annotations

import dataclasses
import json
import random
import time
import traceback
from dataclasses import dataclass, field

import numpy as np

from mfd_coordinator.config import CoordinatorConfig
from mfd_coordinator.coordinator import ClosedLoopResult, tracking_errors
from mfd_experiments.closed_loop import run_closed_loop
from mfd_experiments.lp_model import run_coordinator_on_lp_model
from mfd_experiments.outputs import (
    FAILED_SOURCES,
    guide_time_columns,
    run_key,
    solve_time_columns,
    tracking_columns,
)
from mfd_model.metrics import trajectory_arrays
from mfd_model.network import Network
from mfd_model.runner import everyone_exited, run
from mfd_model.uncertainty import Uncertainty
from mfd_sim.world import make_world

# mpc-lp / open-loop-lp: the same runs on the LP's own model instead of the plant (lp_model.py)
MODES = ("mpc", "open-loop", "mpc-lp", "open-loop-lp")
NO_CONTROL = "none"  # the strategy name of a run without a coordinator (the plant's default command)


@dataclass(frozen=True)
class RunSpec:
    scenario: str
    # the coordinator of the run (its strategy among its settings); None: no control
    config: CoordinatorConfig | None = field(default_factory=CoordinatorConfig)
    mode: str = "mpc"
    max_steps: int | None = None  # cap on plant steps (None: the network file's max_run_min)
    seed: int = 0
    # a sweep of several replications numbers them (0, 1, ...); None: the one run of its kind
    replication: int | None = None
    uncertainty: Uncertainty = field(default_factory=Uncertainty)  # mfd_sim.world; off by default

    def __post_init__(self):
        # a run steps its plant itself: its solves stop at their iteration budgets, the
        # clock only guards, so its metrics do not depend on the machine's load
        if self.config is not None:
            object.__setattr__(self, "config", self.config.offline())

    @property
    def strategy(self) -> str:
        return NO_CONTROL if self.config is None else self.config.strategy

    @property
    def key(self) -> str:
        return run_key(self.scenario, self.strategy, self.replication)

    @property
    def label(self) -> str:
        rep = "" if self.replication is None else f"#{self.replication}"
        return f"{self.scenario}/{self.strategy}{rep}"

    def as_dict(self) -> dict:
        return {"scenario": self.scenario, "strategy": self.strategy,
                "config": None if self.config is None else self.config.as_dict(), "mode": self.mode,
                "max_steps": self.max_steps, "seed": self.seed, "replication": self.replication,
                "uncertainty": self.uncertainty.as_dict()}

    def as_json(self) -> str:
        """The spec as text: a saved run whose spec equals this one need not run again."""
        return json.dumps(self.as_dict(), sort_keys=True)

    def columns(self) -> dict:
        """The table's columns that say how the run was coordinated."""
        c = self.config
        if c is None:
            return {"horizon": 0, "control_period": 0, "solver": ""}
        return {"horizon": c.horizon, "control_period": c.horizon if c.open_loop else c.control_period,
                "solver": c.solver.route}


@dataclass
class RunOutput:
    spec: RunSpec
    row: dict
    trajectory: dict | None = None
    error: str = ""
    traceback: str = ""
    extra: dict = field(default_factory=dict)


def seed_everything(seed: int) -> None:
    """The model and solvers are deterministic; this seeds anything that is not."""
    random.seed(seed)
    np.random.seed(seed % 2**32)


def step_limit(net: Network, spec: RunSpec) -> int:
    return min(net.max_steps, spec.max_steps) if spec.max_steps else net.max_steps


def step_arrays(statuses: list, steps: int) -> dict:
    """Per-step solver columns aligned with the plant records."""
    solved = np.zeros(steps, dtype=bool)
    times = np.zeros(steps)
    guide = np.array([st.guide_time_s for st in statuses[:steps]] + [0.0] * max(0, steps - len(statuses)))
    source = np.full(steps, "plan", dtype=object)
    status = np.full(steps, "", dtype=object)
    method = np.full(steps, "", dtype=object)
    for i, st in enumerate(statuses[:steps]):
        source[i], status[i], method[i] = st.source, st.solver_status, st.method
        if st.source not in ("plan", "after-plan"):
            solved[i] = True
            times[i] = st.solve_time_s + st.setup_time_s
    cols = {"solved": solved, "solve_time_s": times, "guide_time_s": guide, "source": source.astype(str),
            "solver_status": status.astype(str), "solve_method": method.astype(str)}
    drops = [st.capacity_drop for st in statuses[:steps]]
    learned = [d for d in drops if d is not None]
    if learned:  # capacity adaptation on: what each solve lowered the congested branches by (NaN: no solve)
        cols["capacity_drop"] = np.full((steps, len(learned[0])), np.nan)
        for i, d in enumerate(drops):
            if d is not None:
                cols["capacity_drop"][i] = d
    return cols


def no_solves(steps: int) -> dict:
    """The per-step solver columns of a run without a coordinator."""
    return {"solved": np.zeros(steps, dtype=bool), "solve_time_s": np.zeros(steps), "guide_time_s": np.zeros(steps),
            "source": np.full(steps, "default"), "solver_status": np.full(steps, ""),
            "solve_method": np.full(steps, "")}


def world(net: Network, spec: RunSpec, plant=None):
    """The plant and the coordinator's view of it under the spec's uncertainty (`mfd_sim.world.make_world`)."""
    if spec.uncertainty.active and spec.mode.endswith("-lp"):
        raise ValueError(f"uncertainty: the LP's own model (mode {spec.mode}) has none; use mpc or open-loop")
    return make_world(net, net.scenario(spec.scenario), spec.uncertainty, spec.seed, spec.replication or 0, plant)


def step_progress(report):
    """`run`'s `on_step` that sends each step's progress (and its solve time, if it solved) to `report`."""

    def on_step(rec, st):
        solved = st is not None and st.source not in ("plan", "after-plan")
        report(
            "step",
            step=rec.step,
            solved=solved,
            solve_time_s=(st.solve_time_s + st.setup_time_s) if solved else None,
            source=st.source if st is not None else "default",
        )

    return on_step


def execute_run(net: Network, spec: RunSpec, report=None) -> RunOutput:
    """Run one spec to the end on the plant (or the LP's model); `report(event, **data)` gets progress."""
    report = report or (lambda *a, **k: None)
    seed_everything(spec.seed)
    if spec.mode not in MODES:
        raise ValueError(f"mode: {spec.mode!r} (one of {', '.join(MODES)})")
    config = spec.config
    if config is not None and config.open_loop != spec.mode.startswith("open-loop"):
        raise ValueError(f"config.control_period: {config.control_period!r} does not fit mode {spec.mode} "
                         "(None is the open loop's)")
    scenario = net.scenario(spec.scenario)
    limit = step_limit(net, spec)
    run_net = net
    if config is not None and config.open_loop and limit < net.max_steps:
        # open loop runs to max_run_min: shorten the run instead
        run_net = dataclasses.replace(net, max_run_min=limit * net.sampling_time_s / 60.0)
    report("start", total=limit)
    on_step = step_progress(report)

    t0 = time.perf_counter()
    coord = None if config is None else config.coordinator(run_net)
    if config is not None and config.open_loop:
        report("solving", horizon=config.horizon)
    if spec.mode.endswith("-lp"):
        if coord is None:
            raise ValueError("config: a run on the LP's own model needs a coordinator")
        steps = min(limit, config.horizon) if config.open_loop else limit  # an open-loop plan ends
        res = run_coordinator_on_lp_model(run_net, scenario, coord, steps, on_step)
    else:
        w = world(run_net, spec)
        if coord is None:
            trace = run(w.plant, None, limit, on_step)
            res = ClosedLoopResult(trace.records, trace.metrics, [], trace.final_state, 0.0, [])
        else:
            res = run_closed_loop(run_net, scenario, coordinator=coord, max_steps=limit, on_step=on_step,
                                  plant=w.plant, observe=w.observe)
    wall = time.perf_counter() - t0

    m = res.metrics.as_dict()
    steps = len(res.records)
    tracking = tracking_errors(net, res.records, res.statuses) if coord is not None else np.full(steps, np.nan)
    cols = step_arrays(res.statuses, steps) if coord is not None else no_solves(steps)
    times = np.asarray(res.solve_times, dtype=float)
    state = res.final_state
    demand_over = state.step * net.sampling_time_s / 60.0 >= scenario.end_min
    row = {
        "scenario": spec.scenario,
        "strategy": spec.strategy,
        "replication": spec.replication or 0,
        "mode": spec.mode,
        **spec.columns(),
        **m,
        "all_exited": bool(demand_over and everyone_exited(state.vehicles_present(), state.requested)),
        "vehicles_remaining": float(state.vehicles_present()),
        **tracking_columns(tracking),
        "solves": int(len(times)),
        "solver_failures": int(sum(1 for s in res.statuses if s.source in FAILED_SOURCES)),
        **solve_time_columns(times, deadline_of(spec.config)),
        **guide_time_columns(cols["guide_time_s"]),
        "build_time_s": float(res.build_time_s),
        "wall_time_s": wall,
        "error": "",
    }
    traj = {
        **trajectory_arrays(net, res.records),
        "tracking_error_veh": tracking,
        **cols,
        # run metadata (0-d arrays)
        "scenario": spec.scenario,
        "strategy": spec.strategy,
        "replication": spec.replication or 0,
        "spec": spec.as_json(),
        "mode": spec.mode,
        **spec.columns(),
        "seed": spec.seed,
        "sampling_time_s": float(net.sampling_time_s),
        "deadline_s": deadline_of(spec.config),
        "demand_end_min": float(scenario.end_min),
        "region_ids": np.array([str(r) for r in net.region_ids]),
        "build_time_s": float(res.build_time_s),
        "wall_time_s": wall,
        "row": json.dumps(row),  # the table row as made, for a sweep that resumes
    }
    report("done")
    return RunOutput(spec, row, traj)


def deadline_of(config: CoordinatorConfig | None) -> float:
    """The node's deadline a run's solves are counted against [s]; 0 without a coordinator."""
    return 0.0 if config is None else float(config.solver.time_limit_s)


def failed_output(spec: RunSpec, err: BaseException, tb: str = "") -> RunOutput:
    row = {
        "scenario": spec.scenario,
        "strategy": spec.strategy,
        "replication": spec.replication or 0,
        "mode": spec.mode,
        **spec.columns(),
        "error": f"{type(err).__name__}: {err}",
    }
    return RunOutput(spec, row, None, row["error"], tb)


def run_safely(execute, net, spec: RunSpec, report=None) -> RunOutput:
    """`execute(net, spec, report)`, or the failed row of what it raised: one failed run must not stop the others."""
    try:
        return execute(net, spec, report)
    except Exception as err:  # noqa: BLE001 -- the run is reported in its row
        return failed_output(spec, err, traceback.format_exc())


def safe_execute(net: Network, spec: RunSpec, report=None) -> RunOutput:
    """`run_all`'s default `execute`: `execute_run`, a failure as its row."""
    return run_safely(execute_run, net, spec, report)
