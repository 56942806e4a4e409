"""The fault scenarios of `mfd-robustness`, each run against the fault-free closed loop.

ROS is used where the fault is about ROS.  The simulator, the coordinator
(except in ``coordinator-kill``, where it is a child process) and a relay
node run in this process (`mfd_msgs_py.harness.RosHarness`), on a ROS domain
of their own; commands really travel over /mfd/command.  For ``drop`` and
``delay`` the coordinator runs in a second ROS context whose global remap
sends its commands to ``/mfd/command_raw``, where the relay drops or holds
them before publishing on /mfd/command.  The simulator runs in lock-step
with a long timeout; when the tool knows that a step's command will not come
(dropped, delayed, no coordinator), it expires the simulator's lock-step
wait at once (`SimulatorNode.expire_lockstep`), so a run takes seconds and
the applied commands follow from the seed alone.  ``solver-failure`` runs
without ROS: the coordinator gets a failing solver (`FailingSolver`).
"""

from __future__ import annotations

import dataclasses
import sys
import tempfile
import time
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np
import yaml

from mfd_coordinator.coordinator import Coordinator, controller
from mfd_coordinator.lp.problem import ProblemSettings
from mfd_coordinator.lp.solvers import LPSolver, SolveResult
from mfd_experiments.closed_loop import run_closed_loop
from mfd_experiments.robustness.relay import (
    HOLD_STEPS,
    RAW_COMMAND_TOPIC,
    CommandRelay,
    StepTrace,
    delay_fate,
    drop_fate,
    expected_sources,
)
from mfd_experiments.robustness.report import FAULT_KEYS, METRIC_KEYS, RunReport, finish_report, pct, row_text
from mfd_model.command import default_command
from mfd_model.messages import dims_of, state_from_msg
from mfd_model.network import Network, grid_network_dict, load_network
from mfd_model.runner import run
from mfd_model.state import trajectory_difference
from mfd_msgs_py import COMMAND_TOPIC, STATE_TOPIC, decode_state
from mfd_msgs_py.domains import ros_env
from mfd_msgs_py.harness import RosHarness
from mfd_sim.plant import Plant, run_plant

LOCKSTEP_TIMEOUT_S = 60.0  # never reached by a solve here; the tool expires it when a command will not come
SPIN_LIMIT_S = 120.0  # a run that takes longer than this is stuck
SPIN_STEP_S = 0.002  # the in-process nodes are all there is to wait for
SCENARIOS = ("fault-free", "drop", "delay", "coordinator-kill", "solver-failure", "simulator-restart")


# -- the network ----------------------------------------------------------------------
def small_network_dict(grid: int = 3, mean_veh_per_h: float = 3300.0) -> dict:
    """A grid x grid network with the default case's regions and a 20-minute demand peak.

    Origins at the corners, destinations mid-edge (`grid_network_dict`); EVs
    charge for 4 or 8 steps (instead of 20 and 40), so a run lasts about 35
    steps of 60 s and every vehicle exits.  At the default 3300 veh/h the 3 x 3
    grid is near its capacity: the rolling-horizon coordinator clears it in 33
    steps, the plant's default command alone (no control) gridlocks it.
    """
    d = grid_network_dict(grid, grid)
    d["groups"] = [
        {"name": "no_charging", "charging_steps": 0, "share": 0.8},
        {"name": "short_charge", "charging_steps": 4, "share": 0.1},
        {"name": "long_charge", "charging_steps": 8, "share": 0.1},
    ]
    d["max_run_min"] = 180
    d["scenarios"] = {
        "peak": {"ramp_up_end_min": 5, "plateau_end_min": 15, "end_min": 20, "mean_veh_per_h": float(mean_veh_per_h)}
    }
    d["default_scenario"] = "peak"
    d["name"] = f"grid{grid}x{grid}-robustness"
    return d


def write_network(d: dict, directory: Path) -> Path:
    path = Path(directory) / f"{d['name']}.yaml"
    path.write_text(yaml.safe_dump(d, sort_keys=False))
    return path


# -- ROS plumbing ---------------------------------------------------------------------
def _harness(setup: "Setup") -> RosHarness:
    return RosHarness(setup.domain_id)


def _simulator(ros: RosHarness, net_path: Path, horizon: int, **params):
    from mfd_sim.simulator_node import SimulatorNode

    sim = SimulatorNode(
        context=ros.context,
        network_config=str(net_path),
        forecast_steps=max(horizon, 1),
        exit_on_done=False,
        log_every=0,
        lockstep_timeout_s=LOCKSTEP_TIMEOUT_S,
        startup_timeout_s=SPIN_LIMIT_S,
        **params,
    )
    return ros.add(sim), StepTrace(sim.session)


def _coordinator_node(ros: RosHarness, context, net_path: Path, horizon: int):
    from mfd_coordinator.ros.coordinator_node import CoordinatorNode

    return ros.add(CoordinatorNode(context=context, network_config=str(net_path), horizon=horizon,
                                   hold_steps=HOLD_STEPS))


def _run_loop(ros: RosHarness, sim, step_hook: Callable[[], None] | None = None,
              limit_s: float = SPIN_LIMIT_S) -> None:
    end = time.monotonic() + limit_s
    while not sim.session.done:
        if time.monotonic() > end:
            raise TimeoutError(f"run stuck at step {sim.session.step}")
        ros.spin_once(SPIN_STEP_S)
        if step_hook is not None:
            step_hook()
    ros.spin_for(0.05, SPIN_STEP_S)  # the final state reaches the coordinator


def _sources(trace: StepTrace) -> dict:
    return dict(Counter(s for _, s, _ in trace.steps))


# -- scenarios ---------------------------------------------------------------------------
@dataclass
class Setup:
    net: Network
    net_path: Path
    horizon: int
    baseline: object  # ClosedLoopResult of the ROS-free closed loop
    domain_id: int | None = None  # None: each run reserves a free one


def run_relay_scenario(setup: Setup, name: str, fate: Callable[[int], int | None], seed: int | None) -> RunReport:
    """A lock-step run with the relay between coordinator and simulator (drop / delay / fault-free)."""
    t0 = time.monotonic()
    rep = RunReport(name, seed, {})
    ros = _harness(setup)
    try:
        remapped = ros.add_context({COMMAND_TOPIC: RAW_COMMAND_TOPIC})
        _coordinator_node(ros, remapped, setup.net_path, setup.horizon)
        relay = CommandRelay(ros.node("relay"), fate)
        sim, trace = _simulator(ros, setup.net_path, setup.horizon)
        _run_loop(ros, sim, lambda: relay.pump(ros, sim, trace))
        rep.completed = True
        if sim.exit_code != 0:
            rep.crashes.append(f"simulator exit code {sim.exit_code}")
        fates = relay.fates
        rep.faults = {"dropped": sum(d is None for d in fates.values()),
                      "delayed": sum(1 for d in fates.values() if d), "commands": len(fates)}
        if any(d for d in fates.values()):
            rep.faults["delay_steps"] = dict(sorted(Counter(d for d in fates.values() if d).items()))
        want = expected_sources(fates, len(trace.steps))
        rep.fallback_as_documented = trace.steps == want
        if not rep.fallback_as_documented:
            diff = [(got, exp) for got, exp in zip(trace.steps, want) if got != exp]
            rep.fallback_detail = f"{len(diff)} steps differ, first (got, expected): {diff[:3]}"
        else:
            rep.fallback_detail = (
                "fresh when the step's command arrived, else the latest command still valid, else default"
            )
        rep.sources = _sources(trace)
        rep.per_step = [list(t) for t in trace.steps]
        records = sim.session.records
    except Exception as err:  # noqa: BLE001 -- a crash is a result here
        rep.crashes.append(f"{type(err).__name__}: {err}")
        records = []
    finally:
        ros.close()
    return finish_report(rep, setup.net, records, setup.baseline, t0)


def _coordinator_argv(net_path: Path, horizon: int) -> list[str]:
    return [sys.executable, "-m", "mfd_coordinator.ros.coordinator_node", "--ros-args",
            "-p", f"network_config:={net_path}", "-p", f"horizon:={horizon}", "-p", f"hold_steps:={HOLD_STEPS}"]


def _endpoints(sim) -> tuple[set, set]:
    """Endpoint ids of the state subscribers and the command publishers the simulator knows."""
    subs = {bytes(i.endpoint_gid) for i in sim.get_subscriptions_info_by_topic(STATE_TOPIC)}
    pubs = {bytes(i.endpoint_gid) for i in sim.get_publishers_info_by_topic(COMMAND_TOPIC)}
    return subs, pubs


def run_coordinator_kill(setup: Setup, kill_at: int | None = None, down_steps: int = 7) -> RunReport:
    """SIGKILL the coordinator process when the simulator reaches `kill_at`; start a new one `down_steps` later.

    While it is down the simulator steps on its lock-step timeout: with the
    last command it received while that command's window lasts, then with its
    default command.  The new coordinator joins with a fresh `Coordinator`
    (cold solver) and answers the next state.
    """
    from mfd_bringup.processes import Child

    t0 = time.monotonic()
    kill_at = kill_at if kill_at is not None else max(2, setup.baseline.metrics.steps // 3)
    rep = RunReport("coordinator-kill", None, {"kills": 0, "coordinator_restarts": 0, "steps_without_coordinator": 0})
    ros = _harness(setup)
    env = ros_env(ros.domain_id)
    children = []
    records = []
    state = {"phase": "up", "killed_step": None, "restart_step": None, "old": set(), "last_from": None}
    try:
        children.append(Child("coordinator", _coordinator_argv(setup.net_path, setup.horizon), env, quiet=True))
        sim, trace = _simulator(ros, setup.net_path, setup.horizon)

        def hook():
            if not sim.waiting_for_command:
                return
            k = sim.session.step
            if state["phase"] == "up" and k >= kill_at:
                child = children[-1]
                if not child.running:
                    raise RuntimeError(f"coordinator died before the kill (exit code {child.returncode})")
                state["old"] = _endpoints(sim)
                child.proc.kill()  # SIGKILL: no clean-up, no last message
                child.proc.wait(10)
                rep.faults["kills"] += 1
                # a command already on its way still arrives (the simulator may step on it)
                ros.spin_for(0.3, SPIN_STEP_S)
                state["last_from"] = sim.session.commands.latest_start()
                state.update(phase="down", killed_step=k)
            elif state["phase"] == "down":
                if k >= state["killed_step"] + down_steps:
                    argv = _coordinator_argv(setup.net_path, setup.horizon)
                    children.append(Child("coordinator", argv, env, quiet=True))
                    rep.faults["coordinator_restarts"] += 1
                    state["phase"] = "joining"
                else:
                    sim.expire_lockstep()  # nobody will answer this state
            elif state["phase"] == "joining":
                new_subs, new_pubs = (a - b for a, b in zip(_endpoints(sim), state["old"]))
                if new_subs and new_pubs:
                    # it missed state k (volatile, sent before it joined): the next one is its first
                    state.update(phase="rejoined", restart_step=k)
                    sim.expire_lockstep()
                elif not children[-1].running:
                    raise RuntimeError(f"restarted coordinator exited (code {children[-1].returncode})")

        _run_loop(ros, sim, hook)
        rep.completed = True
        records = sim.session.records
        if children[-1].running is False:
            rep.crashes.append(f"restarted coordinator exited with {children[-1].returncode}")
        ks, kr, last = state["killed_step"], state["restart_step"], state["last_from"]
        if ks is None or kr is None:
            raise RuntimeError(f"the run ended before the kill/restart (kill at {ks}, restart at {kr})")
        rep.faults["steps_without_coordinator"] = kr + 1 - ks
        # expected: fresh before the kill (and at ks if its command got out), held within the last
        # command's window, then default, and fresh again from the step after the new one joined
        ok, bad = True, []
        for k, src, applied in trace.steps:
            if k < ks or k > kr:
                exp = (k, "fresh", k)
            elif last is not None and last == k:
                exp = (k, "fresh", k)
            elif last is not None and k <= last + HOLD_STEPS - 1:
                exp = (k, "held", last)
            else:
                exp = (k, "default", None)
            if (k, src, applied) != exp:
                ok = False
                bad.append(((k, src, applied), exp))
        rep.fallback_as_documented = ok
        rep.fallback_detail = (
            f"killed at step {ks}, new coordinator from step {kr + 1}; held while the last command "
            f"(from step {last}) was valid, then default" if ok else f"differs: {bad[:3]}")
        rep.sources = _sources(trace)
        rep.per_step = [list(t) for t in trace.steps]
    except Exception as err:  # noqa: BLE001
        rep.crashes.append(f"{type(err).__name__}: {err}")
    finally:
        for c in children:
            code = c.stop(grace_s=10.0)
            if c is children[-1] and code not in (0, None) and rep.completed:
                rep.crashes.append(f"coordinator stopped with exit code {code}")
        ros.close()
    return finish_report(rep, setup.net, records, setup.baseline, t0)


def run_simulator_restart(setup: Setup, restart_at: int | None = None) -> RunReport:
    """Destroy the simulator node while it waits at `restart_at`; a new one continues from the last published state.

    The coordinator sees the same step again (a repeat) and answers with the
    same command, so the trajectory must equal the fault-free run exactly.
    """
    from std_msgs.msg import String

    from mfd_msgs_py import qos_profile

    t0 = time.monotonic()
    restart_at = restart_at if restart_at is not None else max(2, setup.baseline.metrics.steps // 2)
    rep = RunReport("simulator-restart", None, {"restarts": 0})
    ros = _harness(setup)
    traces = []
    records = []
    try:
        _coordinator_node(ros, ros.context, setup.net_path, setup.horizon)
        seen = []
        ros.node("observer").create_subscription(String, STATE_TOPIC, lambda m: seen.append(m.data),
                                                 qos_profile(STATE_TOPIC))
        sim, trace = _simulator(ros, setup.net_path, setup.horizon, min_state_subscribers=2)
        traces.append(trace)
        dims = dims_of(setup.net)

        def last_state_step():
            return decode_state(seen[-1], dims).step if seen else -1

        if not ros.spin_until(lambda: sim.session.step >= restart_at and sim.waiting_for_command
                              and last_state_step() == sim.session.step, SPIN_LIMIT_S, SPIN_STEP_S):
            raise TimeoutError(f"simulator did not reach step {restart_at}")
        first = sim.session.records
        ros.remove(sim)
        state = state_from_msg(decode_state(seen[-1], dims))
        sim, trace = _simulator(ros, setup.net_path, setup.horizon, min_state_subscribers=2)
        traces.append(trace)
        sim.session.plant = Plant(setup.net, sim.session.scenario, state)  # resume before its first spin
        rep.faults["restarts"] = 1
        _run_loop(ros, sim)
        rep.completed = True
        records = first + sim.session.records
        want = [(r.step, "fresh", r.step) for r in setup.baseline.records]
        got = traces[0].steps + traces[1].steps
        same = trajectory_difference(records, setup.baseline.records) is None
        rep.fallback_as_documented = got == want and same
        rep.per_step = [list(t) for t in got]
        rep.fallback_detail = (f"restarted at step {state.step} from its last published state; "
                               + ("trajectory identical to the fault-free run" if same else "trajectory differs"))
        rep.sources = dict(Counter(s for _, s, _ in got))
    except Exception as err:  # noqa: BLE001
        rep.crashes.append(f"{type(err).__name__}: {err}")
    finally:
        ros.close()
    return finish_report(rep, setup.net, records, setup.baseline, t0)


# -- solver failure (no ROS) ---------------------------------------------------------------
FAILURE_MODES = ("time-limit", "infeasible", "exception")


class FailingSolver:
    """`LPSolver`'s interface; its solves number `fail` (0-based, one per step at M = 1) fail as `mode` says.

    * ``time-limit``: a real HiGHS time limit (a cold start with a 1 ns limit:
      a warm re-solve that needs no iteration would finish within any limit);
    * ``infeasible``: real infeasible data (a million EVs on every charger);
    * ``exception``: the solver raises, reported as `LPSolver` reports it.
    """

    def __init__(self, inner: LPSolver, fail: set, mode: str):
        if mode not in FAILURE_MODES:
            raise ValueError(f"mode: one of {', '.join(FAILURE_MODES)}")
        self.inner, self.fail, self.mode = inner, fail, mode
        self.calls = self.failed = 0

    def __getattr__(self, name):  # sizes, settings, ...: the real solver's
        return getattr(self.inner, name)

    def solve(self, values, time_limit_s=None) -> SolveResult:
        call, self.calls = self.calls, self.calls + 1
        if call not in self.fail:
            return self.inner.solve(values, time_limit_s)
        self.failed += 1
        if self.mode == "time-limit":
            self.inner.forget_warm_start()
            return self.inner.solve(values, time_limit_s=1e-9)
        if self.mode == "infeasible":
            return self.inner.solve(dataclasses.replace(values, chargers0=np.full_like(values.chargers0, 1e6)),
                                    time_limit_s)
        return SolveResult.from_error(RuntimeError("injected solver failure"), 0.0)


def run_solver_failure(setup: Setup, mode: str, start: int | None = None, count: int | None = None) -> RunReport:
    """The closed loop (no ROS) with the LP failing for `count` consecutive steps from `start`.

    Documented fallback (coordinator.py, docs/ros.md): the previous plan shifted
    one step while it lasts ("fallback-plan"), then the plant's default command.
    """
    t0 = time.monotonic()
    net, H = setup.net, setup.horizon
    start = start if start is not None else max(2, setup.baseline.metrics.steps // 4)
    count = count if count is not None else H + 2  # longer than a plan: both fallbacks show
    rep = RunReport(f"solver-failure ({mode})", None, {"failed_solves": 0})
    records = []
    failing = []

    def make_solver(cpb, settings):
        failing.append(FailingSolver(LPSolver(cpb, settings), set(range(start, start + count)), mode))
        return failing[-1]

    try:
        coord = Coordinator(net, ProblemSettings(horizon=H), make_solver=make_solver)
        decide = controller(coord, net.scenario())
        default = default_command(net)
        bad = []

        def checked(state):
            k = state.step
            plan_before = coord.plan
            decision = decide(state)
            st = decision.report
            rep.per_step.append([k, st.source, None])
            if start <= k < start + count:
                held = plan_before.command_at(k) if plan_before is not None else None
                want_source, want_cmd = ("fallback-plan", held) if held is not None else ("default", default)
                same = all(np.array_equal(a, b) for a, b in zip(decision.command.arrays(), want_cmd.arrays()))
                reason_ok = (mode != "infeasible" or "infeasible" in st.solver_status) and (
                    mode != "time-limit" or "time limit" in st.solver_status) and (
                    mode != "exception" or "injected" in st.solver_status)
                if st.source != want_source or not same or not reason_ok:
                    bad.append((k, st.source, st.solver_status, want_source))
            elif st.source != "solve" or st.solver_status != "optimal":
                bad.append((k, st.source, st.solver_status, "solve"))
            return decision

        trace = run(Plant(net, net.scenario()), checked)
        records = trace.records
        rep.completed = True
        failed = failing[0].failed
        rep.faults["failed_solves"] = failed
        rep.sources = dict(Counter(st.source for st in trace.reports))
        rep.fallback_as_documented = not bad and failed == count
        rep.fallback_detail = (
            f"steps {start}..{start + count - 1} failed: previous plan shifted one step for "
            f"{rep.sources.get('fallback-plan', 0)} steps, "
            f"then the default command for {rep.sources.get('default', 0)}; "
            "solves optimal again after" if not bad else f"differs: {bad[:3]}")
    except Exception as err:  # noqa: BLE001
        rep.crashes.append(f"{type(err).__name__}: {err}")
    return finish_report(rep, net, records, setup.baseline, t0)


# -- all of it ------------------------------------------------------------------------------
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
