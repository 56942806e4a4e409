"""The coordinator-process faults beside ``coordinator-kill``: a frozen coordinator, and both faults with a standby.

* ``coordinator-freeze``: the only coordinator is stopped (SIGSTOP, a hung
  process: its endpoints stay, nothing answers) and continued (SIGCONT) a
  few steps later.
* ``standby-kill`` / ``standby-freeze``: a primary and a standby coordinator
  share the lease (`mfd_coordinator.lease`); the primary is killed or
  stopped.  The standby must take over within the step, so that the
  simulator, which waits for each step's command (lock-step), never steps on
  a held or the default command; a stopped primary that is continued must
  stand by, not answer again.

Every command on /mfd/command is counted per step, so a step answered by two
coordinators shows.  The simulator runs in this process, the coordinators
are child processes (`mfd_bringup.processes.Child`), as in
``coordinator-kill``.
"""

from __future__ import annotations

import signal
import time
from collections import Counter

from std_msgs.msg import String

from mfd_experiments.robustness.coordinator_kill import _coordinator_argv, expected_source
from mfd_experiments.robustness.lockstep import SPIN_STEP_S, _harness, _run_loop, _simulator, _sources
from mfd_experiments.robustness.network import Setup
from mfd_experiments.robustness.report import RunReport, finish_report
from mfd_msgs_py import COMMAND_TOPIC, decode_command, from_ros, qos_profile
from mfd_msgs_py.domains import ros_env

FAULTS = {"coordinator-freeze": ("stop", False), "standby-kill": ("kill", True), "standby-freeze": ("stop", True)}
STANDBY_NAME = "coordinator_standby"


def run_coordinator_fault(setup: Setup, scenario: str, at: int | None = None, down_steps: int = 7) -> RunReport:
    """Kill or stop the (primary) coordinator when the simulator waits at step `at`; a stopped one is continued
    `down_steps` steps later."""
    from mfd_bringup.processes import Child

    kind, standby = FAULTS[scenario]
    t0 = time.monotonic()
    at = at if at is not None else max(2, setup.baseline.metrics.steps // 3)
    fault_key = "kills" if kind == "kill" else "freezes"
    rep = RunReport(scenario, None, {fault_key: 0, "standby": int(standby)})
    ros = _harness(setup)
    env = ros_env(ros.domain_id)
    children: list = []
    records: list = []
    answers: Counter = Counter()
    state = {"phase": "up", "at": None, "continued": None, "last": None}
    try:
        lease = ("-p", "role:=primary") if standby else ()
        children.append(Child("coordinator", _coordinator_argv(setup.net_path, setup.horizon, *lease), env,
                              quiet=True))
        if standby:
            argv = _coordinator_argv(setup.net_path, setup.horizon, "-p", "role:=standby", "-r",
                                     f"__node:={STANDBY_NAME}")
            children.append(Child(STANDBY_NAME, argv, env, quiet=True))
        listener = ros.node("command_counter")
        listener.create_subscription(String, COMMAND_TOPIC, lambda m: answers.update(
            [decode_command(from_ros(m), None).valid_from_step]), qos_profile(COMMAND_TOPIC))
        sim, trace = _simulator(ros, setup.net_path, setup.horizon, min_state_subscribers=len(children))
        primary = children[0]

        def hook():
            if not sim.waiting_for_command:
                return
            k = sim.session.step
            if state["phase"] == "up" and k >= at:
                if not primary.running:
                    raise RuntimeError(f"coordinator died before the fault (exit code {primary.returncode})")
                primary.proc.send_signal(signal.SIGKILL if kind == "kill" else signal.SIGSTOP)
                rep.faults[fault_key] += 1
                ros.spin_for(0.3, SPIN_STEP_S)  # a command already on its way still arrives
                state.update(phase="down", at=k, last=sim.session.commands.latest_start())
            elif state["phase"] == "down":
                if kind == "stop" and k >= state["at"] + down_steps:
                    primary.proc.send_signal(signal.SIGCONT)
                    state.update(phase="continued", continued=k)
                elif not standby:
                    sim.expire_lockstep()  # nobody will answer this state

        _run_loop(ros, sim, hook)
        ros.spin_for(0.5, SPIN_STEP_S)  # the last commands reach the counter
        rep.completed = True
        records = sim.session.records
        if state["at"] is None:
            raise RuntimeError("the run ended before the fault")
        ks, last = state["at"], state["last"]
        fresh_from = ks if standby else (state["continued"] if state["continued"] is not None else ks + 10**9)
        steps_seen = {k for k, _, _ in trace.steps}
        rep.faults["steps_answered_twice"] = sum(1 for k, n in answers.items() if n > 1 and k in steps_seen)
        rep.faults["steps_without_coordinator"] = sum(1 for _, src, _ in trace.steps if src != "fresh")
        bad = [((k, src, applied), expected_source(k, ks, fresh_from, last)) for k, src, applied in trace.steps
               if (k, src, applied) != expected_source(k, ks, fresh_from, last)]
        rep.fallback_as_documented = not bad and rep.faults["steps_answered_twice"] == 0
        who = "the standby took over at once" if standby else "held while the last command was valid, then default"
        rep.fallback_detail = (f"{kind} at step {ks}: {who}; every step answered once" if rep.fallback_as_documented
                               else f"differs: {bad[:3]}, {rep.faults['steps_answered_twice']} steps answered twice")
        rep.sources = _sources(trace)
        rep.per_step = [list(t) for t in trace.steps]
        for c in children:
            if not c.running and not (c is primary and kind == "kill"):
                rep.crashes.append(f"{c.name} exited with {c.returncode}: {c.lines[-1:]}")
    except Exception as err:  # noqa: BLE001 -- a crash is a result here
        rep.crashes.append(f"{type(err).__name__}: {err}")
    finally:
        for c in children:
            if c.running:
                c.proc.send_signal(signal.SIGCONT)  # a stopped process cannot take the SIGINT
            code = c.stop(grace_s=10.0)
            if code not in (0, None) and rep.completed and not (c is children[0] and kind == "kill"):
                rep.crashes.append(f"{c.name} stopped with exit code {code}")
        ros.close()
    return finish_report(rep, setup.net, records, setup.baseline, t0)
