"""One experiment run (scenario x strategy on the plant) and many of them in parallel.

`execute_run` runs one `RunSpec` in closed loop (rolling horizon, "mpc") or
open loop and returns its table row and per-step trajectory.  `run_all` runs
a list of specs, in worker processes when `jobs > 1`, and keeps the progress
bars (tqdm, in the main process: one overall, one per running run with the
solver time per step in the postfix); workers only send progress messages.
"""

from __future__ import annotations

import dataclasses
import json
import multiprocessing as mp
import os
import queue as queue_mod
import random
import time
import traceback
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from dataclasses import dataclass, field

import numpy as np
from tqdm import tqdm

from mfd_coordinator.coordinator import tracking_errors
from mfd_coordinator.lp.problem import DEFAULT_HORIZON, ProblemSettings
from mfd_coordinator.lp.solvers import SolverSettings
from mfd_experiments.closed_loop import run_closed_loop, run_open_loop
from mfd_experiments.lp_model import run_on_lp_model, run_open_loop_on_lp_model
from mfd_experiments.outputs import FAILED_SOURCES, run_key, tracking_columns
from mfd_model.metrics import trajectory_arrays
from mfd_model.network import Network
from mfd_model.runner import everyone_exited
from mfd_model.uncertainty import Uncertainty
from mfd_sim.world import Observation, UncertainPlant

# mpc-lp / open-loop-lp: the same runs on the LP's own model instead of the plant (lp_model.py)
MODES = ("mpc", "open-loop", "mpc-lp", "open-loop-lp")


@dataclass(frozen=True)
class RunSpec:
    scenario: str
    strategy: str
    mode: str = "mpc"
    horizon: int | None = DEFAULT_HORIZON  # None in open loop: the whole run
    control_period: int = 1
    solver: str = "highs"
    time_limit_s: float | None = None  # per solve; None: the solver's default
    max_steps: int | None = None  # cap on plant steps (None: the config's max_run_min)
    seed: int = 0
    execution: str = "predicted"  # mpc: the basis of a held plan's shares (plan.py)
    fine_steps: int | None = None  # mpc: the LP's stages (ProblemSettings); None: one step each
    coarse_step: int = 1
    warm_iteration_limit: int | None = None  # route highs; None: the solver's default
    # a sweep of several replications numbers them (0, 1, ...); None: the one run of its kind
    replication: int | None = None
    uncertainty: Uncertainty = field(default_factory=Uncertainty)  # mfd_sim.world; off by default
    crossover: str = "choose"  # SolverSettings.crossover
    terminal_clearance: tuple[str, ...] = ProblemSettings.terminal_clearance  # mpc: ProblemSettings

    @property
    def key(self) -> str:
        return run_key(self.scenario, self.strategy, self.replication)

    @property
    def label(self) -> str:
        rep = "" if self.replication is None else f"#{self.replication}"
        return f"{self.scenario}/{self.strategy}{rep}"

    def as_json(self) -> str:
        """The spec as text: a saved run whose spec equals this one need not run again."""
        d = dataclasses.asdict(self)
        d["uncertainty"] = self.uncertainty.as_dict()
        return json.dumps(d, sort_keys=True)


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


def solver_settings_of(spec: RunSpec) -> SolverSettings:
    kw = {"route": spec.solver, "crossover": spec.crossover}
    if spec.time_limit_s is not None:
        kw["time_limit_s"] = spec.time_limit_s
    if spec.warm_iteration_limit is not None:
        kw["warm_iteration_limit"] = spec.warm_iteration_limit
    return SolverSettings(**kw)


def step_arrays(statuses: list, steps: int) -> dict:
    """Per-step solver columns aligned with the plant records."""
    solved = np.zeros(steps, dtype=bool)
    times = np.zeros(steps)
    source = np.full(steps, "plan", dtype=object)
    status = np.full(steps, "", dtype=object)
    method = np.full(steps, "", dtype=object)
    for i, st in enumerate(statuses[:steps]):
        source[i], status[i], method[i] = st.source, st.solver_status, st.method
        if st.source not in ("plan", "after-plan"):
            solved[i] = True
            times[i] = st.solve_time_s + st.setup_time_s
    return {"solved": solved, "solve_time_s": times, "source": source.astype(str), "solver_status": status.astype(str),
            "solve_method": method.astype(str)}


def world(net: Network, spec: RunSpec):
    """The plant and the coordinator's view of it under the spec's uncertainty; (None, None): the model itself."""
    unc = spec.uncertainty
    if not unc.active:
        return None, None
    if spec.mode.endswith("-lp"):
        raise ValueError(f"uncertainty: the LP's own model (mode {spec.mode}) has none; use mpc or open-loop")
    if spec.seed < 0:
        raise ValueError(f"seed: must be >= 0 with uncertainty (it seeds the draws), got {spec.seed}")
    rep = spec.replication or 0
    scenario = net.scenario(spec.scenario)
    plant = UncertainPlant(net, scenario, unc, spec.seed, rep) if unc.changes_plant else None
    observe = Observation(net, unc, spec.seed, rep) if unc.changes_observation else None
    return plant, observe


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
    """Run one spec to the end on the plant; `report(event, **data)` gets progress."""
    report = report or (lambda *a, **k: None)
    seed_everything(spec.seed)
    if spec.mode not in MODES:
        raise ValueError(f"mode: {spec.mode!r} (one of {', '.join(MODES)})")
    scenario = net.scenario(spec.scenario)
    solver = solver_settings_of(spec)
    limit = step_limit(net, spec)
    report("start", total=limit)
    on_step = step_progress(report)

    t0 = time.perf_counter()
    if spec.mode in ("mpc", "mpc-lp"):
        horizon = int(spec.horizon or DEFAULT_HORIZON)
        problem = ProblemSettings(horizon=horizon, strategy=spec.strategy, fine_steps=spec.fine_steps,
                                  coarse_step=spec.coarse_step, terminal_clearance=spec.terminal_clearance)
        if spec.mode == "mpc":
            plant, observe = world(net, spec)
            res = run_closed_loop(net, scenario, problem, solver, spec.control_period, spec.execution, limit, on_step,
                                  plant=plant, observe=observe)
        else:  # on the LP's own model the measured state is the predicted one: no execution choice
            res = run_on_lp_model(net, scenario, problem, solver, spec.control_period, limit, on_step)
    else:
        run_net = net
        if limit < net.max_steps:  # open loop runs to max_run_min: shorten the run instead
            run_net = dataclasses.replace(net, max_run_min=limit * net.sampling_time_s / 60.0)
        horizon = int(spec.horizon or run_net.max_steps)
        report("solving", horizon=horizon)
        if spec.mode == "open-loop":
            plant, observe = world(run_net, spec)
            res = run_open_loop(run_net, scenario, spec.strategy, horizon, solver, on_step, plant, observe)
        else:
            res = run_open_loop_on_lp_model(run_net, scenario, spec.strategy, horizon, solver, on_step=on_step)
    wall = time.perf_counter() - t0

    m = res.metrics.as_dict()
    steps = len(res.records)
    tracking = tracking_errors(net, res.records, res.statuses)
    cols = step_arrays(res.statuses, steps)
    times = np.asarray(res.solve_times, dtype=float)
    state = res.final_state
    demand_over = state.step * net.sampling_time_s / 60.0 >= scenario.end_min
    row = {
        "scenario": spec.scenario,
        "strategy": spec.strategy,
        "replication": spec.replication or 0,
        "mode": spec.mode,
        "horizon": horizon,
        "control_period": spec.control_period if spec.mode.startswith("mpc") else horizon,
        "solver": spec.solver,
        **m,
        "all_exited": bool(demand_over and everyone_exited(state.vehicles_present(), state.requested)),
        "vehicles_remaining": float(state.vehicles_present()),
        **tracking_columns(tracking),
        "solves": int(len(times)),
        "solver_failures": int(sum(1 for s in res.statuses if s.source in FAILED_SOURCES)),
        "solve_time_median_s": float(np.median(times)) if times.size else 0.0,
        "solve_time_p99_s": float(np.percentile(times, 99)) if times.size else 0.0,
        "solve_time_max_s": float(times.max()) if times.size else 0.0,
        "solve_time_total_s": float(times.sum()),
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
        "horizon": horizon,
        "control_period": row["control_period"],
        "solver": spec.solver,
        "seed": spec.seed,
        "sampling_time_s": float(net.sampling_time_s),
        "demand_end_min": float(scenario.end_min),
        "region_ids": np.array([str(r) for r in net.region_ids]),
        "build_time_s": float(res.build_time_s),
        "wall_time_s": wall,
        "row": json.dumps(row),  # the table row as made, for a sweep that resumes
    }
    report("done")
    return RunOutput(spec, row, traj)


def failed_output(spec: RunSpec, err: BaseException, tb: str = "") -> RunOutput:
    row = {
        "scenario": spec.scenario,
        "strategy": spec.strategy,
        "replication": spec.replication or 0,
        "mode": spec.mode,
        "horizon": spec.horizon,
        "control_period": spec.control_period,
        "solver": spec.solver,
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


# -- progress -----------------------------------------------------------------------


class ProgressBoard:
    """tqdm bars: one overall (runs), one per running run (steps, solver time)."""

    def __init__(self, specs: list[RunSpec], disable: bool = False):
        self.disable = disable
        self.overall = tqdm(total=len(specs), desc="runs", unit="run", position=0, disable=disable, dynamic_ncols=True)
        self.bars: dict[str, tqdm] = {}
        self.solve_times: dict[str, list] = {}
        self.finished: set[str] = set()
        self._free = []  # bar positions to reuse
        self._next = 1
        self.steps = 0

    def _position(self) -> int:
        if self._free:
            return self._free.pop(0)
        self._next += 1
        return self._next - 1

    def handle(self, key: str, label: str, event: str, data: dict) -> None:
        if key in self.finished:
            return  # a late message from a run already reported done
        if event == "start":
            pos = self._position()
            self.bars[key] = tqdm(
                total=data["total"], desc=label, unit="step", position=pos, leave=False,
                disable=self.disable, dynamic_ncols=True,
            )
            self.bars[key].pos_ = pos
            self.solve_times[key] = []
        elif event == "done" and key in self.bars:
            self._release(key)
        elif event == "solving" and key in self.bars:
            self.bars[key].set_postfix_str(f"open loop: solving H={data['horizon']}", refresh=True)
        elif event == "step" and key in self.bars:
            bar, times = self.bars[key], self.solve_times[key]
            self.steps += 1
            if data.get("solved"):
                times.append(data["solve_time_s"])
            if times:
                bar.set_postfix_str(
                    f"solve {times[-1]:.3f}s (median {float(np.median(times)):.3f}s, max {max(times):.3f}s)"
                    + ("" if data.get("source") in ("solve", "plan") else f" [{data.get('source')}]"),
                    refresh=False,
                )
            bar.update(1)

    def _release(self, key: str) -> None:
        bar = self.bars.pop(key, None)
        if bar is not None:
            self._free.append(bar.pos_)
            self._free.sort()
            bar.close()

    def finish(self, out: RunOutput) -> None:
        key = out.spec.key
        self.finished.add(key)
        self._release(key)
        if out.error:
            msg = f"{out.spec.label}: FAILED: {out.error}"
        else:
            r = out.row
            msg = (
                f"{out.spec.label}: {r['steps']} steps, avg total {r['avg_total_min']:.2f} min "
                f"(travel {r['avg_travel_min']:.2f}, waiting {r['avg_waiting_min']:.2f}), "
                f"solve median {r['solve_time_median_s']:.3f}s max {r['solve_time_max_s']:.3f}s, "
                f"wall {r['wall_time_s']:.1f}s"
            )
        if not self.disable:
            tqdm.write(msg)
        self.overall.set_postfix_str(f"{self.steps} steps", refresh=False)
        self.overall.update(1)

    def close(self) -> None:
        for bar in self.bars.values():
            bar.close()
        self.overall.close()


# -- workers ------------------------------------------------------------------------

_QUEUE = None


def _init_worker(q, limit_threads: bool) -> None:
    global _QUEUE
    _QUEUE = q
    if limit_threads:
        for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
            os.environ.setdefault(var, "1")


def _worker(net: Network, spec: RunSpec, execute) -> RunOutput:
    def report(event, **data):
        try:
            _QUEUE.put_nowait((spec.key, spec.label, event, data))
        except Exception:  # noqa: BLE001 -- progress is best effort
            pass

    return execute(net, spec, report)


EXECUTORS = ("local", "dask")


def _run_in_processes(net: Network, specs: list[RunSpec], jobs: int, board: ProgressBoard, done,
                      execute) -> list[RunSpec]:
    """The specs in `jobs` spawned worker processes; returns those lost to a broken pool (a worker died)."""
    from concurrent.futures.process import BrokenProcessPool

    ctx = mp.get_context("spawn")  # no fork of a process with solver threads
    q = ctx.Queue()
    lost = []
    with ProcessPoolExecutor(
        max_workers=min(jobs, len(specs)), mp_context=ctx, initializer=_init_worker, initargs=(q, True)
    ) as ex:
        futures = {ex.submit(_worker, net, spec, execute): spec for spec in specs}
        pending = set(futures)

        def drain():
            while True:
                try:
                    key, label, ev, data = q.get_nowait()
                except queue_mod.Empty:
                    return
                board.handle(key, label, ev, data)

        while pending:
            finished, pending = wait(pending, timeout=0.1, return_when=FIRST_COMPLETED)
            drain()
            for f in finished:
                _collect(f, futures[f], BrokenProcessPool, lost, done)
    return lost


def _collect(future, spec: RunSpec, lost_with_worker, lost: list, done) -> None:
    """`done` with the future's output, or with its error as a failed row; `lost` if its worker died."""
    try:
        out = future.result()
    except lost_with_worker:
        lost.append(spec)
        return
    except Exception as err:  # noqa: BLE001 -- the run is reported in its row, the rest go on
        out = failed_output(spec, err, traceback.format_exc())
    done(out)


def _run_on_dask(net: Network, specs: list[RunSpec], jobs: int, scheduler: str | None, execute, done) -> list[RunSpec]:
    """Every spec as a task of a Dask cluster: `scheduler`'s, or a LocalCluster of `jobs` worker processes.

    Returns the specs lost with a worker that died (KilledWorker): a dying
    worker takes every task it held, not only the one that killed it.
    """
    import uuid

    import dask
    from distributed import Client, KilledWorker, LocalCluster, as_completed

    lost = []
    # allowed-failures 0: a run whose worker dies is not retried on another worker
    # that the same run would kill too; worker-saturation 1.0: a worker of the
    # cluster started here holds only the task it runs, so a death loses no other
    with dask.config.set({"distributed.scheduler.allowed-failures": 0,
                          "distributed.scheduler.worker-saturation": 1.0}):
        cluster = None
        if scheduler is None:
            cluster = LocalCluster(n_workers=jobs, threads_per_worker=1, processes=True, dashboard_address=None)
        client = Client(scheduler or cluster)
        try:
            batch = uuid.uuid4().hex[:8]  # task keys unique on a long-lived cluster
            # the network (a few kB) goes with each task, not scattered: scattered
            # data held by one worker dies with it and cancels every run needing it
            futures = {client.submit(execute, net, s, key=f"mfd-run-{batch}-{s.key}", pure=False): s for s in specs}
            for fut in as_completed(futures):
                _collect(fut, futures[fut], KilledWorker, lost, done)
        finally:
            client.close()
            if cluster is not None:
                cluster.close()
    return lost


def run_all(
    net: Network,
    specs: list[RunSpec],
    jobs: int = 1,
    progress: bool = True,
    on_done=None,
    executor: str = "local",
    scheduler: str | None = None,
    execute=None,
) -> list[RunOutput]:
    """Run every spec; returns outputs in the order of `specs`.

    `executor`: ``local`` (the specs in this process, or in `jobs` worker
    processes) or ``dask`` (a Dask cluster: the one at `scheduler`, e.g.
    ``tcp://host:8786``, else a LocalCluster of `jobs` workers started here).
    Every run is deterministic given its spec, so the rows are the same
    whichever executor ran them.  `on_done(output)` is called in the main
    process as each run finishes (to save its trajectory at once); a run
    that raised, or whose worker died, comes back as a failed output.
    `execute(net, spec, report=None) -> RunOutput` runs one spec (default:
    `safe_execute`; it must be importable by the workers).
    """
    if executor not in EXECUTORS:
        raise ValueError(f"executor: {executor!r} (one of {', '.join(EXECUTORS)})")
    board = ProgressBoard(specs, disable=not progress)
    outputs: dict[str, RunOutput] = {}

    def done(out: RunOutput):
        board.finish(out)
        outputs[out.spec.key] = out
        if on_done is not None:
            on_done(out)

    try:
        execute = execute or safe_execute
        if executor == "dask":
            def run_some(some, n):
                return _run_on_dask(net, some, n, scheduler, execute, done)
        elif jobs <= 1 or len(specs) <= 1:
            for spec in specs:
                report = lambda ev, _s=spec, **d: board.handle(_s.key, _s.label, ev, d)  # noqa: E731
                done(execute(net, spec, report))
            run_some = None
        else:
            def run_some(some, n):
                return _run_in_processes(net, some, n, board, done, execute)
        if run_some is not None:
            # a dying worker takes every run it still had (a broken process pool, a
            # Dask worker's tasks): each of those again alone, so only a run that
            # kills its worker when it runs alone is reported failed
            for spec in run_some(specs, jobs):
                if run_some([spec], 1):
                    done(failed_output(spec, RuntimeError(f"its {executor} worker died (run alone, it died again)")))
    finally:
        board.close()
    return [outputs[s.key] for s in specs]
