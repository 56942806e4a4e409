"""The ROS fault runs in this process, in lock-step: ``fault-free``, ``drop``, ``delay`` and ``simulator-restart``.

ROS is used where the fault is about ROS.  The simulator, the coordinator
and a relay node run in this process (`mfd_msgs_py.harness.RosHarness`), on a
ROS domain of their own; commands really travel over /mfd/command.  For
``drop`` and ``delay`` the coordinator runs in a second ROS context whose
global remap sends its commands to ``/mfd/command_raw``, where the relay drops
or holds them before publishing on /mfd/command.  The simulator runs in
lock-step with a long timeout; when the tool knows that a step's command will
not come (dropped, delayed, no coordinator), it expires the simulator's
lock-step wait at once (`SimulatorNode.expire_lockstep`), so a run takes
seconds and the applied commands follow from the seed alone.  The helpers
that start the nodes and spin them are shared with ``coordinator-kill``
(`coordinator_kill`).
"""

from __future__ import annotations

import time
from collections import Counter
from pathlib import Path
from typing import Callable

from mfd_experiments.robustness.network import Setup
from mfd_experiments.robustness.relay import HOLD_STEPS, RAW_COMMAND_TOPIC, CommandRelay, StepTrace, expected_sources
from mfd_experiments.robustness.report import RunReport, finish_report
from mfd_model.messages import dims_of, state_from_msg
from mfd_model.state import trajectory_difference
from mfd_msgs_py import COMMAND_TOPIC, STATE_TOPIC, decode_state
from mfd_msgs_py.harness import RosHarness
from mfd_sim.plant import Plant

LOCKSTEP_TIMEOUT_S = 60.0  # never reached by a solve here; the tool expires it when a command will not come
SPIN_LIMIT_S = 120.0  # a run that takes longer than this is stuck
SPIN_STEP_S = 0.002  # the in-process nodes are all there is to wait for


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
