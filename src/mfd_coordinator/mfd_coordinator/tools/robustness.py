"""`mfd-robustness`: closed-loop faults on a small network, measured against the fault-free run.

    mfd-robustness [--grid N] [--mean VEH_PER_H] [--horizon H] [--seeds S]
                   [--scenarios LIST] [--out PATH] [--json] [--domain-id D]

Scenarios (docs/robustness.md explains each and the expected fallback):

* ``fault-free``: the ROS lock-step run without faults (it must equal the
  ROS-free closed loop, the reference of every degradation figure);
* ``drop``: 10 % of the commands are lost between coordinator and simulator;
* ``delay``: every command arrives 0 to 3 steps late;
* ``coordinator-kill``: the coordinator *process* is killed (SIGKILL) mid-run
  and a new one is started a few plant steps later;
* ``solver-failure``: the LP fails for several consecutive steps, by a real
  HiGHS time limit, by infeasible data, and by an exception in the solver
  (library only: the fault is not about ROS);
* ``simulator-restart``: the simulator node is destroyed mid-run and a new one
  continues from the last state the old one published.

ROS is used where the fault is about ROS.  The simulator, the coordinator
(except in ``coordinator-kill``, where it is a child process) and a relay
node run in this process, on a ROS domain of their own; commands really
travel over /mfd/command.  For ``drop`` and ``delay`` the coordinator runs in
a second ROS context whose global remap sends its commands to
``/mfd/command_raw``, where the relay drops or holds them before publishing
on /mfd/command.  The simulator runs in lock-step with a long timeout; when
the tool knows that a step's command will not come (dropped, delayed, no
coordinator), it lets the simulator's lock-step timeout expire at once
instead of waiting for it, so a run takes seconds and the applied commands
follow from the seed alone.

Every run reports: faults injected, whether it completed (every vehicle
exited), the largest gap in vehicle conservation over all steps, crashes,
where each step's command came from and whether that is the documented
fallback, and the metrics against the fault-free run (relative change, %).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import tempfile
import time
from collections import Counter, deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np
import yaml

from mfd_coordinator.coordinator import Coordinator, run_closed_loop
from mfd_msgs_py import COMMAND_TOPIC, STATE_TOPIC, decode_command, decode_state
from mfd_msgs_py.domains import DomainReservation, reserve_domain_id
from mfd_sim.command import default_command
from mfd_sim.messages import dims_of, state_from_msg
from mfd_sim.metrics import summarise
from mfd_sim.model import demand_series
from mfd_sim.network import Network, grid_network_dict, load_network
from mfd_sim.plant import Plant, StepRecord
from mfd_sim.runner import everyone_exited, run_is_over, run_plant

PROG = "mfd-robustness"
RAW_COMMAND_TOPIC = "/mfd/command_raw"
HOLD_STEPS = 5  # the coordinator node's default: a command is valid for 5 steps
LOCKSTEP_TIMEOUT_S = 60.0  # never reached by a solve here; the tool expires it when a command will not come
SPIN_LIMIT_S = 120.0  # a run that takes longer than this is stuck
SCENARIOS = ("fault-free", "drop", "delay", "coordinator-kill", "solver-failure", "simulator-restart")
FAULT_KEYS = ("dropped", "delayed", "kills", "failed_solves", "restarts")  # what counts as an injected fault
METRIC_KEYS = ("avg_total_min", "avg_travel_min", "avg_waiting_min", "total_time_spent_veh_h", "max_buffer_veh")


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


# -- bookkeeping ----------------------------------------------------------------------
def conservation_gap(records: list[StepRecord]) -> float:
    """Largest |requested - (present + exited)| over the steps, in vehicles, from the step records."""
    requested = exited = 0.0
    worst = 0.0
    for r in records:
        requested += r.demand
        exited += r.exited
        present = r.in_network + r.in_buffers + r.in_queues + r.on_chargers
        worst = max(worst, abs(requested - present - exited))
    return worst


def _pct(value: float, ref: float) -> float:
    return 0.0 if value == ref else (100.0 * (value - ref) / ref if ref else float("inf"))


@dataclass
class RunReport:
    scenario: str
    seed: int | None
    faults: dict  # kind -> count
    steps: int = 0
    completed: bool = False  # the run reached its end (every vehicle exited, or max_run_min)
    all_exited: bool = False
    vehicles_lost: float = float("nan")  # largest conservation gap over the steps, vehicles
    conservation_max_rel_error: float = float("nan")
    steps_consecutive: bool = False  # the records cover steps 0..n-1, each once
    crashes: list = field(default_factory=list)
    # fresh / held / default (ROS) or solve / plan / fallback-plan / default
    sources: dict = field(default_factory=dict)
    fallback_as_documented: bool = False
    fallback_detail: str = ""
    per_step: list = field(default_factory=list)  # [step, source, valid_from_step of the applied command or None]
    trajectory_equals_fault_free: bool = False  # every step record equals the fault-free run's (to 1e-9)
    metrics: dict = field(default_factory=dict)
    degradation_pct: dict = field(default_factory=dict)
    wall_time_s: float = 0.0

    def as_dict(self) -> dict:
        return dataclasses.asdict(self)


def _finish_report(rep: RunReport, net: Network, records: list[StepRecord], baseline, t0: float) -> RunReport:
    m = summarise(net, records)
    rep.steps = len(records)
    rep.metrics = m.as_dict()
    rep.vehicles_lost = conservation_gap(records)
    rep.conservation_max_rel_error = m.conservation_max_rel_error
    rep.steps_consecutive = [r.step for r in records] == list(range(len(records)))
    rep.trajectory_equals_fault_free = len(records) == len(baseline.records) and all(
        _records_equal(a, b) for a, b in zip(records, baseline.records))
    rep.all_exited = bool(records) and everyone_exited(m.vehicles_requested - m.vehicles_exited, m.vehicles_requested)
    bm = baseline.metrics.as_dict()
    rep.degradation_pct = {k: _pct(rep.metrics[k], bm[k]) for k in METRIC_KEYS}
    rep.degradation_pct["steps"] = _pct(rep.steps, bm["steps"])
    rep.wall_time_s = time.monotonic() - t0
    return rep


# -- ROS plumbing ---------------------------------------------------------------------
_domain: list[DomainReservation] = []  # the reservation of the run in progress


def pick_domain_id() -> int:
    """A domain id no other process on this machine uses, reserved for this process's next run.

    The runs of this tool follow one another, so reserving the next id gives
    back the previous one.
    """
    while _domain:
        _domain.pop().release()
    _domain.append(reserve_domain_id())
    return _domain[-1].domain_id


class _Ros:
    """A ROS context (plus, with `remap`, a second one for the coordinator) driven by bounded spins."""

    def __init__(self, domain_id: int, remap_commands: bool = False):
        import rclpy
        from rclpy.context import Context
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.signals import SignalHandlerOptions

        os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
        self.domain_id = domain_id
        self.contexts, self.executors, self.nodes = [], [], []
        for remap in (False, True) if remap_commands else (False,):
            ctx = Context()
            args = ["mfd-robustness", "--ros-args", "-r", f"{COMMAND_TOPIC}:={RAW_COMMAND_TOPIC}"] if remap else None
            rclpy.init(args=args, context=ctx, domain_id=domain_id, signal_handler_options=SignalHandlerOptions.NO)
            self.contexts.append(ctx)
            self.executors.append(SingleThreadedExecutor(context=ctx))
        self.context = self.contexts[0]
        self.coordinator_context = self.contexts[-1]

    def add(self, node):
        ex = self.executors[self.contexts.index(node.context)]
        ex.add_node(node)
        self.nodes.append(node)
        return node

    def node(self, name: str):
        import rclpy

        return self.add(rclpy.create_node(name, context=self.context))

    def remove(self, node) -> None:
        """Destroy `node` without closing it (a crash, as far as the other nodes can tell)."""
        self.executors[self.contexts.index(node.context)].remove_node(node)
        self.nodes.remove(node)
        node.destroy_node()

    def spin_once(self, timeout_s: float = 0.002) -> None:
        for i, ex in enumerate(self.executors):
            ex.spin_once(timeout_sec=timeout_s if i == 0 else 0.0)

    def spin_until(self, done: Callable[[], bool], timeout_s: float) -> bool:
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            if done():
                return True
            self.spin_once()
        return done()

    def close(self) -> None:
        import rclpy

        for n in reversed(self.nodes):
            close = getattr(n, "close", None)
            if close is not None:
                close()
            self.executors[self.contexts.index(n.context)].remove_node(n)
            n.destroy_node()
        self.nodes.clear()
        for ex, ctx in zip(self.executors, self.contexts):
            ex.shutdown()
            rclpy.try_shutdown(context=ctx)


class _Trace:
    """Per step of a simulator session: (step, source, valid_from_step of the applied command or None)."""

    def __init__(self):
        self.steps: list[tuple[int, str, int | None]] = []
        self.accepted = 0

    def attach(self, session) -> None:
        advance, offer = session.advance, session.offer_command

        def traced_advance():
            k = session.step
            held = session.commands.command_for(k)
            out = advance()
            self.steps.append((k, out.source, None if out.source == "default" else held.msg.valid_from_step))
            return out

        def traced_offer(text):
            msg = offer(text)
            self.accepted += 1
            return msg

        session.advance = traced_advance
        session.offer_command = traced_offer


def _simulator(ros: _Ros, net_path: Path, horizon: int, trace: _Trace, **params):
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
    trace.attach(sim.session)
    return ros.add(sim)


def _waiting(sim) -> bool:
    return sim._phase == "waiting"


def _expire_lockstep_timeout(sim) -> None:
    """The step's command will not come: let the lock-step timeout fire now (it counts and logs as one)."""
    sim._deadline = 0.0


def _coordinator_node(ros: _Ros, net_path: Path, horizon: int):
    from mfd_coordinator.ros.coordinator_node import CoordinatorNode

    return ros.add(CoordinatorNode(context=ros.coordinator_context, network_config=str(net_path), horizon=horizon,
                                   hold_steps=HOLD_STEPS))


def expected_sources(fates: dict, steps: int, hold: int = HOLD_STEPS) -> list[tuple[int, str, int | None]]:
    """What the simulator applies at each step when the command for step i arrives `fates[i]` steps late (None: never).

    The documented rule (MODEL.md section 6, SCHEMAS.md): the command computed
    for this step if it is there ("fresh"), else the latest earlier command
    whose window (hold steps) still covers the step ("held"), else the
    plant's default command.
    """
    out = []
    for j in range(steps):
        if fates.get(j, 0) == 0:
            out.append((j, "fresh", j))
            continue
        live = [i for i in range(max(0, j - hold + 1), j) if fates.get(i, 0) is not None and i + fates.get(i, 0) <= j]
        out.append((j, "held", max(live)) if live else (j, "default", None))
    return out


class CommandRelay:
    """/mfd/command_raw -> /mfd/command, dropping or delaying each command as `fate(step)` says.

    `fate(k)` is the delay in plant steps of the command computed for step k,
    or None to drop it.  Delayed commands are published once the simulator
    waits at step k + delay, one at a time, each taken by the simulator before
    the next (the command topic keeps only the last message).
    """

    def __init__(self, node, fate: Callable[[int], int | None]):
        from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
        from std_msgs.msg import String

        from mfd_msgs_py import qos_profile

        self._String = String
        self.fate = fate
        self.inbox: deque = deque()
        qos = QoSProfile(depth=50, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)
        node.create_subscription(String, RAW_COMMAND_TOPIC, lambda m: self.inbox.append(m.data), qos)
        self.pub = node.create_publisher(String, COMMAND_TOPIC, qos_profile(COMMAND_TOPIC))
        self.pending: list[tuple[int, int, str]] = []  # (due step, valid_from, text)
        self.fates: dict[int, int | None] = {}

    def pump(self, ros: _Ros, sim, trace: _Trace) -> None:
        if not _waiting(sim):
            return
        k = sim.session.step
        for item in sorted(p for p in self.pending if p[0] <= k):
            self.pending.remove(item)
            before = (trace.accepted, sim.rejected)
            self.pub.publish(self._String(data=item[2]))
            if not ros.spin_until(lambda before=before: (trace.accepted, sim.rejected) != before, 10.0):
                raise RuntimeError(f"delayed command for step {item[1]} was not delivered")
        while self.inbox:
            text = self.inbox.popleft()
            i = decode_command(text, None).valid_from_step
            if i in self.fates:
                continue  # a repeated answer (the same state again): its fate is decided
            d = self.fates[i] = self.fate(i)
            if d == 0:
                self.pub.publish(self._String(data=text))
            elif d is not None:
                self.pending.append((i + d, i, text))
        if k in self.fates and self.fates[k] != 0 and not any(p[0] <= k for p in self.pending):
            _expire_lockstep_timeout(sim)


def _run_loop(ros: _Ros, sim, step_hook: Callable[[], None] | None = None, limit_s: float = SPIN_LIMIT_S) -> None:
    end = time.monotonic() + limit_s
    while not sim.session.done:
        if time.monotonic() > end:
            raise TimeoutError(f"run stuck at step {sim.session.step}")
        ros.spin_once()
        if step_hook is not None:
            step_hook()
    ros.spin_until(lambda: False, 0.05)  # the final state reaches the coordinator


def _sources(trace: _Trace) -> dict:
    return dict(Counter(s for _, s, _ in trace.steps))


# -- scenarios ---------------------------------------------------------------------------
@dataclass
class Setup:
    net: Network
    net_path: Path
    horizon: int
    baseline: object  # ClosedLoopResult of the ROS-free closed loop
    domain_id: int | None = None

    def domain(self) -> int:
        return self.domain_id if self.domain_id is not None else pick_domain_id()


def run_relay_scenario(setup: Setup, name: str, fate: Callable[[int], int | None], seed: int | None) -> RunReport:
    """A lock-step run with the relay between coordinator and simulator (drop / delay / fault-free)."""
    t0 = time.monotonic()
    rep = RunReport(name, seed, {})
    ros = _Ros(setup.domain(), remap_commands=True)
    trace = _Trace()
    try:
        _coordinator_node(ros, setup.net_path, setup.horizon)
        relay = CommandRelay(ros.node("relay"), fate)
        sim = _simulator(ros, setup.net_path, setup.horizon, trace)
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
    return _finish_report(rep, setup.net, records, setup.baseline, t0)


def drop_fate(seed: int, rate: float = 0.1) -> Callable[[int], int | None]:
    return lambda k: None if np.random.default_rng([seed, k]).random() < rate else 0


def delay_fate(seed: int, max_delay: int = 3) -> Callable[[int], int | None]:
    return lambda k: int(np.random.default_rng([seed, k, 1]).integers(0, max_delay + 1))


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
    from mfd_coordinator.bringup.processes import Child

    t0 = time.monotonic()
    kill_at = kill_at if kill_at is not None else max(2, setup.baseline.metrics.steps // 3)
    rep = RunReport("coordinator-kill", None, {"kills": 0, "coordinator_restarts": 0, "steps_without_coordinator": 0})
    domain = setup.domain()
    ros = _Ros(domain)
    trace = _Trace()
    from mfd_coordinator.bringup.suite import _env

    env = _env(domain)
    children = []
    records = []
    state = {"phase": "up", "killed_step": None, "restart_step": None, "old": set(), "last_from": None}
    try:
        children.append(Child("coordinator", _coordinator_argv(setup.net_path, setup.horizon), env, quiet=True))
        sim = _simulator(ros, setup.net_path, setup.horizon, trace)

        def hook():
            if not _waiting(sim):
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
                ros.spin_until(lambda: False, 0.3)
                state["last_from"] = max((h.msg.valid_from_step for h in sim.session.commands._held), default=None)
                state.update(phase="down", killed_step=k)
            elif state["phase"] == "down":
                if k >= state["killed_step"] + down_steps:
                    argv = _coordinator_argv(setup.net_path, setup.horizon)
                    children.append(Child("coordinator", argv, env, quiet=True))
                    rep.faults["coordinator_restarts"] += 1
                    state["phase"] = "joining"
                elif sim._deadline > 0:
                    _expire_lockstep_timeout(sim)  # nobody will answer this state
            elif state["phase"] == "joining":
                new_subs, new_pubs = (a - b for a, b in zip(_endpoints(sim), state["old"]))
                if new_subs and new_pubs:
                    # it missed state k (volatile, sent before it joined): the next one is its first
                    state.update(phase="rejoined", restart_step=k)
                    _expire_lockstep_timeout(sim)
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
    return _finish_report(rep, setup.net, records, setup.baseline, t0)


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
    ros = _Ros(setup.domain())
    traces = [_Trace()]
    records = []
    try:
        _coordinator_node(ros, setup.net_path, setup.horizon)
        seen = []
        ros.node("observer").create_subscription(String, STATE_TOPIC, lambda m: seen.append(m.data),
                                                 qos_profile(STATE_TOPIC))
        sim = _simulator(ros, setup.net_path, setup.horizon, traces[0], min_state_subscribers=2)
        dims = dims_of(setup.net)

        def last_state_step():
            return decode_state(seen[-1], dims).step if seen else -1

        if not ros.spin_until(lambda: sim.session.step >= restart_at and _waiting(sim)
                              and last_state_step() == sim.session.step, SPIN_LIMIT_S):
            raise TimeoutError(f"simulator did not reach step {restart_at}")
        first = sim.session.records
        ros.remove(sim)
        state = state_from_msg(decode_state(seen[-1], dims))
        traces.append(_Trace())
        sim = _simulator(ros, setup.net_path, setup.horizon, traces[1], min_state_subscribers=2)
        sim.session.plant = Plant(setup.net, sim.session.scenario, state)  # resume before its first spin
        rep.faults["restarts"] = 1
        _run_loop(ros, sim)
        rep.completed = True
        records = first + sim.session.records
        want = [(r.step, "fresh", r.step) for r in setup.baseline.records]
        got = traces[0].steps + traces[1].steps
        same = len(records) == len(setup.baseline.records) and all(
            _records_equal(a, b) for a, b in zip(records, setup.baseline.records))
        rep.fallback_as_documented = got == want and same
        rep.per_step = [list(t) for t in got]
        rep.fallback_detail = (f"restarted at step {state.step} from its last published state; "
                               + ("trajectory identical to the fault-free run" if same else "trajectory differs"))
        rep.sources = dict(Counter(s for _, s, _ in got))
    except Exception as err:  # noqa: BLE001
        rep.crashes.append(f"{type(err).__name__}: {err}")
    finally:
        ros.close()
    return _finish_report(rep, setup.net, records, setup.baseline, t0)


def _records_equal(a: StepRecord, b: StepRecord, atol: float = 1e-9) -> bool:
    scalars = ("demand", "admitted", "exited", "transferred", "connected", "released", "in_network",
               "in_buffers", "in_queues", "on_chargers")
    return a.step == b.step and all(abs(getattr(a, n) - getattr(b, n)) <= atol for n in scalars) and all(
        np.allclose(getattr(a, n), getattr(b, n), rtol=0, atol=atol) for n in ("density", "queue", "charging"))


# -- solver failure (no ROS) ---------------------------------------------------------------
FAILURE_MODES = ("time-limit", "infeasible", "exception")


class _FailingSolves:
    """Makes `coord`'s LP fail at the given steps: a real time limit, infeasible data, or an exception."""

    def __init__(self, coord: Coordinator, steps: set, mode: str):
        if mode not in FAILURE_MODES:
            raise ValueError(f"mode: one of {', '.join(FAILURE_MODES)}")
        self.coord, self.steps, self.mode = coord, steps, mode
        self.failed = 0
        self._solve = coord.solve
        self._lp_solve = coord.lp.solve
        self._step = None
        coord.solve = self.solve
        coord.lp.solve = self.lp_solve

    def solve(self, state, forecast):
        self._step = state.step
        return self._solve(state, forecast)

    def lp_solve(self, values, *args, **kwargs):
        if self._step not in self.steps:
            return self._lp_solve(values, *args, **kwargs)
        self.failed += 1
        lp = self.coord.lp
        if self.mode == "time-limit":
            # a warm re-solve that needs no iteration may finish within any limit: start cold
            lp._highs = None
            return self._lp_solve(values, time_limit_s=1e-9)
        if self.mode == "infeasible":
            # a million EVs on every charger: more than any station holds, whatever the plan
            bad = dataclasses.replace(values, chargers0=np.full_like(values.chargers0, 1e6))
            return self._lp_solve(bad, *args, **kwargs)
        original = lp._solve_highs

        def broken(*args, **kwargs):
            raise RuntimeError("injected solver failure")

        lp._solve_highs = broken
        try:
            return self._lp_solve(values, *args, **kwargs)
        finally:
            lp._solve_highs = original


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
    try:
        coord = Coordinator(net, horizon=H)
        fail = _FailingSolves(coord, set(range(start, start + count)), mode)
        plant = Plant(net, net.scenario())
        default = default_command(net)
        statuses, ok, bad = [], True, []
        while plant.state.step < net.max_steps and not run_is_over(net, net.scenario(), plant.state):
            k = plant.state.step
            plan_before = coord.plan
            cmd = coord.command(plant.state, demand_series(net, net.scenario(), k, H))
            st = coord.last_status
            statuses.append(st.source)
            rep.per_step.append([k, st.source, None])
            if start <= k < start + count:
                held = plan_before.command_at(k) if plan_before is not None else None
                want_source, want_cmd = ("fallback-plan", held) if held is not None else ("default", default)
                same = all(np.array_equal(a, b) for a, b in zip(cmd.arrays(), want_cmd.arrays()))
                reason_ok = (mode != "infeasible" or "infeasible" in st.solver_status) and (
                    mode != "time-limit" or "time limit" in st.solver_status) and (
                    mode != "exception" or "injected" in st.solver_status)
                if st.source != want_source or not same or not reason_ok:
                    ok = False
                    bad.append((k, st.source, st.solver_status, want_source))
            elif st.source != "solve" or st.solver_status != "optimal":
                ok = False
                bad.append((k, st.source, st.solver_status, "solve"))
            records.append(plant.step(cmd))
        rep.completed = True
        rep.faults["failed_solves"] = fail.failed
        rep.sources = dict(Counter(statuses))
        rep.fallback_as_documented = ok and fail.failed == count
        rep.fallback_detail = (
            f"steps {start}..{start + count - 1} failed: previous plan shifted one step for "
            f"{rep.sources.get('fallback-plan', 0)} steps, "
            f"then the default command for {rep.sources.get('default', 0)}; "
            "solves optimal again after" if ok else f"differs: {bad[:3]}")
    except Exception as err:  # noqa: BLE001
        rep.crashes.append(f"{type(err).__name__}: {err}")
    return _finish_report(rep, net, records, setup.baseline, t0)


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
        baseline = run_closed_loop(net, net.scenario(), horizon=horizon)
        _, no_control, _ = run_plant(net, net.scenario())
        setup = Setup(net, net_path, horizon, baseline, domain_id)

        def add(rep: RunReport):
            reports.append(rep)
            if progress is not None:
                progress(_row_text(rep))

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
        "no_control": {**no_control.as_dict(), "degradation_pct": {k: _pct(no_control.as_dict()[k], bm[k])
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


def _faults_text(rep: RunReport) -> str:
    f = {k: v for k, v in rep.faults.items() if k not in ("commands", "delay_steps")}
    return ", ".join(f"{v} {k.replace('_', ' ')}" for k, v in f.items())


def _row_text(rep: RunReport) -> str:
    return (f"{rep.scenario:27s} {'' if rep.seed is None else rep.seed!s:>4s}  {_faults_text(rep)}: "
            f"{rep.steps} steps, all exited {rep.all_exited}, lost {rep.vehicles_lost:.2g} veh, "
            f"crashes {len(rep.crashes)}, fallback ok {rep.fallback_as_documented}, "
            f"avg total {rep.degradation_pct.get('avg_total_min', float('nan')):+.2f} %, {rep.wall_time_s:.1f} s")


def _lost_text(gap: float) -> str:
    """Vehicles lost: 0 when the conservation gap is float rounding (below 1e-9 veh), else the gap."""
    return "0" if gap < 1e-9 else f"{gap:.3g}"


def markdown(report: dict) -> str:
    """The report as a Markdown table (the one in docs/robustness.md)."""
    lines = [
        "| scenario | seed | faults injected | steps | all exited | vehicles lost | crashes | fallback as documented "
        "| Δ avg total time | Δ total time spent |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for r in report["runs"]:
        rep = RunReport(**r)
        lines.append(
            f"| {rep.scenario} | {'' if rep.seed is None else rep.seed} | {_faults_text(rep) or '–'} | {rep.steps} | "
            f"{'yes' if rep.all_exited else 'NO'} | {_lost_text(rep.vehicles_lost)} | {len(rep.crashes)} | "
            f"{'yes' if rep.fallback_as_documented else 'NO'} | {rep.degradation_pct['avg_total_min']:+.2f} % | "
            f"{rep.degradation_pct['total_time_spent_veh_h']:+.2f} % |")
    nc = report["no_control"]
    nc_served = everyone_exited(nc["vehicles_requested"] - nc["vehicles_exited"], nc["vehicles_requested"])
    lines.append(f"| *no control (default command every step)* | | | {nc['steps']} | "
                 f"{'yes' if nc_served else 'NO'}"
                 f" | | | | {nc['degradation_pct']['avg_total_min']:+.2f} % | "
                 f"{nc['degradation_pct']['total_time_spent_veh_h']:+.2f} % |")
    return "\n".join(lines)


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog=PROG, description="Closed-loop fault scenarios on a small network "
                                 "(docs/robustness.md); prints the table and writes the figures as JSON.")
    ap.add_argument("--grid", type=int, default=3, help="grid size N: an N x N network (default 3)")
    ap.add_argument("--mean", type=float, default=3300.0,
                    help="mean demand over the 20-minute peak, veh/h (default 3300)")
    ap.add_argument("--horizon", type=int, default=5, help="prediction horizon in steps (default 5)")
    ap.add_argument("--seeds", type=int, default=1, help="seeds of the random drop / delay runs (default 1)")
    ap.add_argument("--scenarios", default=",".join(SCENARIOS), help=f"comma-separated subset of {','.join(SCENARIOS)}")
    ap.add_argument("--out", default="results/robustness.json",
                    help="JSON file to write (default results/robustness.json)")
    ap.add_argument("--domain-id", type=int, help="ROS_DOMAIN_ID (default: one derived from the process id)")
    ap.add_argument("--json", action="store_true", help="print the JSON report instead of the table")
    return ap


def main(argv: list[str] | None = None) -> int:
    ap = _parser()
    args = ap.parse_args(argv)
    scenarios = tuple(s.strip() for s in args.scenarios.split(",") if s.strip())
    for name, value, lo in (("--grid", args.grid, 2), ("--horizon", args.horizon, 1), ("--seeds", args.seeds, 1)):
        if value < lo:
            ap.error(f"{name}: must be >= {lo}, got {value}")
    if not args.mean > 0:
        ap.error(f"--mean: must be > 0, got {args.mean}")
    if args.domain_id is not None and not 0 <= args.domain_id <= 232:
        ap.error(f"--domain-id: must be in 0..232, got {args.domain_id}")
    bad = [s for s in scenarios if s not in SCENARIOS]
    if bad or not scenarios:
        ap.error(f"--scenarios: unknown scenario {bad[0] if bad else ''!r} (one of {', '.join(SCENARIOS)})")
    report = run_all(args.grid, args.mean, args.horizon, args.seeds, scenarios, args.domain_id,
                     progress=None if args.json else lambda line: print(line, file=sys.stderr, flush=True))
    report["command"] = [PROG, *(sys.argv[1:] if argv is None else argv)]
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(report, indent=2) + "\n")
    if args.json:
        print(json.dumps(report, indent=2))
    else:
        t = report["totals"]
        print(markdown(report))
        print(f"\n{t['runs']} runs, {t['faults_injected']} faults injected, {t['crashes']} crashes, "
              f"largest conservation gap {t['vehicles_lost_max']:.2g} veh, {t['incomplete_runs']} incomplete, "
              f"{t['fallback_not_as_documented']} with an undocumented fallback; {report['wall_time_s']:.0f} s; "
              f"written to {out}")
    t = report["totals"]
    return 0 if t["crashes"] == 0 and t["incomplete_runs"] == 0 and t["fallback_not_as_documented"] == 0 else 1


if __name__ == "__main__":
    sys.exit(main())
