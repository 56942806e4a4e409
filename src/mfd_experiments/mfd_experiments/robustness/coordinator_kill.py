"""The ``coordinator-kill`` fault: the coordinator as a child process, killed (SIGKILL) mid-run and started again.

The simulator runs in this process, in lock-step, as in the other ROS fault
runs (`lockstep`); the coordinator is a child process on the same ROS domain
(`mfd_bringup.processes.Child`), so that the kill ends it as a crash would:
no clean-up, no last message.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

from mfd_experiments.robustness.lockstep import SPIN_STEP_S, _harness, _run_loop, _simulator, _sources
from mfd_experiments.robustness.network import Setup
from mfd_experiments.robustness.relay import HOLD_STEPS
from mfd_experiments.robustness.report import RunReport, finish_report
from mfd_msgs_py import COMMAND_TOPIC, STATE_TOPIC
from mfd_msgs_py.domains import ros_env


def _coordinator_argv(net_path: Path, horizon: int, *ros_args: str) -> list[str]:
    return [sys.executable, "-m", "mfd_coordinator.ros.coordinator_node", "--ros-args",
            "-p", f"network_config:={net_path}", "-p", f"horizon:={horizon}", "-p", f"hold_steps:={HOLD_STEPS}",
            *ros_args]


def expected_source(k: int, down_from: int, fresh_from: int, last: int | None) -> tuple:
    """(step, source, applied) the simulator must show at step `k` when no coordinator answers steps
    `down_from` .. `fresh_from - 1`: fresh, or held while the last command (from step `last`) is valid, then
    default."""
    if k < down_from or k >= fresh_from or (last is not None and last == k):
        return (k, "fresh", k)
    if last is not None and k <= last + HOLD_STEPS - 1:
        return (k, "held", last)
    return (k, "default", None)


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
            exp = expected_source(k, ks, kr + 1, last)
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
