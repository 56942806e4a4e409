"""A standby coordinator beside the primary, in one process, through real topics: takeover, one publisher, no step
twice."""

import pytest
from std_msgs.msg import String

from mfd_coordinator.ros.coordinator_node import CoordinatorNode
from mfd_model.command import default_command
from mfd_model.messages import dims_of
from mfd_model.network import load_network
from mfd_msgs_py import (
    COMMAND_TOPIC,
    LEASE_TOPIC,
    decode_command,
    decode_lease,
    encode_command,
    from_ros,
    qos_profile,
    to_ros,
)
from mfd_sim.simulator_node import SimulatorNode

pytestmark = pytest.mark.ros

H, N = 5, 12
DIMS = dims_of(load_network())
LIMIT_S = 120.0
LEASE_S = 1.0


def _commanders(node) -> list[str]:
    return sorted(i.node_name for i in node.get_publishers_info_by_topic(COMMAND_TOPIC))


def _pair(ros):
    primary = ros.add(CoordinatorNode(context=ros.context, horizon=H, role="primary", lease_timeout_s=LEASE_S))
    standby = ros.add(CoordinatorNode(context=ros.context, node_name="coordinator_standby", horizon=H,
                                      role="standby", lease_timeout_s=LEASE_S))
    return primary, standby


def _listen(ros):
    # it counts every message, as the recorder does, so it keeps as many: with the command topic's depth 1 a
    # busy listener lost the taking-over standby's first command (flushed at once, the next one right after)
    steps, beats = [], []
    node = ros.node("listener")
    node.create_subscription(String, COMMAND_TOPIC, lambda m: steps.append(
        decode_command(from_ros(m), DIMS).valid_from_step), qos_profile(COMMAND_TOPIC, "recorder"))
    node.create_subscription(String, LEASE_TOPIC, lambda m: beats.append(decode_lease(from_ros(m), DIMS)),
                             qos_profile(LEASE_TOPIC, "recorder"))
    return node, steps, beats


def _simulator(ros):
    """The simulator, and the command source of each step it runs (fresh / held / default)."""
    # a long lock-step timeout: a step on a held or default command would mean the takeover was late
    sim = ros.add(SimulatorNode(context=ros.context, max_steps=N, forecast_steps=H, exit_on_done=False,
                                log_every=0, lockstep_timeout_s=LIMIT_S, min_state_subscribers=2))
    sources = []
    sim.session.observers.append(lambda out: sources.append(out.source))
    return sim, sources


def _run(ros, sim, node, fault_at, fault):
    """Spin to the end; inject `fault` once the simulator waits at step `fault_at`; the graph's commanders seen."""
    seen, done = set(), False

    def step():
        nonlocal done
        seen.add(tuple(_commanders(node)))
        if not done and sim.session.step >= fault_at and sim.waiting_for_command:
            fault()
            done = True
        return sim.session.done

    assert ros.spin_until(step, LIMIT_S)
    ros.spin_for(0.5)  # the last command reaches the listener too
    return seen


def test_the_standby_takes_over_a_crashed_primary_with_no_step_lost_or_answered_twice(ros):
    primary, standby = _pair(ros)
    node, steps, beats = _listen(ros)
    assert ros.spin_until(lambda: primary.keeper.lease.holding, LIMIT_S)
    assert _commanders(node) == [] or _commanders(node) == ["coordinator"]
    sim, sources = _simulator(ros)
    # the primary's node is destroyed without a transition, as a crash: no last heartbeat
    seen = _run(ros, sim, node, 5, lambda: ros.remove(primary))
    assert all(len(s) <= 1 for s in seen), seen  # never two commanding nodes in the graph
    assert ("coordinator",) in seen and _commanders(node) == ["coordinator_standby"]
    assert sources == ["fresh"] * N  # no step on a held or the default command
    assert sorted(steps) == list(range(len(steps))) and len(steps) >= N  # every step answered once, by one of them
    assert standby.keeper.lease.term == 2 and standby.keeper.lease.takeovers == 1
    assert standby.keeper.flushed == 1  # step 5, solved while standing by, sent at the takeover
    st = standby.status()
    assert (st.values["role"], st.values["takeovers"], st.values["lease_term"]) == ("active", "1", "2")
    assert st.message.startswith("active (lease term 2)")
    assert {b.node for b in beats if b.role == "active"} == {"coordinator", "coordinator_standby"}


def test_a_deactivated_primary_hands_over_at_once(ros):
    primary, standby = _pair(ros)
    node, steps, beats = _listen(ros)
    assert ros.spin_until(lambda: primary.keeper.lease.holding, LIMIT_S)
    sim, sources = _simulator(ros)
    seen = _run(ros, sim, node, 4, primary.trigger_deactivate)
    assert all(len(s) <= 1 for s in seen), seen
    assert sources == ["fresh"] * N
    assert sorted(steps) == list(range(len(steps))) and len(steps) >= N
    released = [b for b in beats if b.node == "coordinator" and b.role == "standby"]
    assert released[-1].term == 1  # it gave up the term-1 lease it held
    assert standby.keeper.lease.holding and standby.keeper.lease.term == 2
    assert primary.status().values["active"] == "false"


def test_a_command_only_the_standby_got_from_a_dying_primary_is_sent_again(ros):
    """A primary killed while publishing can reach the standby and not the simulator: the standby, which saw that
    step's command but no newer state, answers the step itself."""
    primary, standby = _pair(ros)
    node, steps, beats = _listen(ros)
    assert ros.spin_until(lambda: primary.keeper.lease.holding, LIMIT_S)
    sim, sources = _simulator(ros)
    net = load_network()

    def die_half_sent():
        k = sim.session.step
        text = encode_command(default_command(net), DIMS, valid_from_step=k, valid_until_step=k + H - 1,
                              strategy="proposed", horizon=H, status="optimal", objective=None, solve_time_s=0.0)
        standby.keeper._on_command(to_ros(text))  # delivered to the standby only
        ros.remove(primary)

    _run(ros, sim, node, 5, die_half_sent)
    assert sources == ["fresh"] * N  # step 5 was answered: no step on a held or the default command
    assert sorted(steps) == list(range(len(steps))) and len(steps) >= N
    assert standby.keeper.flushed == 1 and standby.keeper.lease.takeovers == 1
