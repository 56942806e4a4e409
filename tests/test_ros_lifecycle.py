"""The managed nodes and their lifecycle manager: the standard lifecycle services, in one process, through real
topics."""

import pytest
from lifecycle_msgs.msg import Transition
from lifecycle_msgs.srv import ChangeState, GetState
from std_msgs.msg import String

from mfd_bags.recorder_node import RecorderNode
from mfd_bags.storage import read_bag
from mfd_bringup.lifecycle_manager import LifecycleManager
from mfd_coordinator.ros.coordinator_node import CoordinatorNode
from mfd_model.messages import dims_of
from mfd_model.network import load_network
from mfd_msgs_py import COMMAND_TOPIC, STATE_TOPIC, command_gate, decode_command, from_ros, qos_profile, start_gate
from mfd_sim.simulator_node import SimulatorNode

pytestmark = pytest.mark.ros

H, N = 5, 12
DIMS = dims_of(load_network())
LIMIT_S = 60.0


class Manager:
    """What a lifecycle manager does: the coordinator's change_state and get_state services."""

    def __init__(self, ros, target="coordinator"):
        self.ros = ros
        node = ros.node("manager")
        self.change = node.create_client(ChangeState, f"/{target}/change_state")
        self.get = node.create_client(GetState, f"/{target}/get_state")
        assert ros.spin_until(lambda: self.change.service_is_ready() and self.get.service_is_ready(), LIMIT_S)

    def _call(self, client, request):
        future = client.call_async(request)
        assert self.ros.spin_until(future.done, LIMIT_S)
        return future.result()

    def state(self) -> str:
        return self._call(self.get, GetState.Request()).current_state.label

    def transition(self, transition_id: int) -> bool:
        return self._call(self.change, ChangeState.Request(transition=Transition(id=transition_id))).success


def test_the_coordinator_answers_only_while_active(ros):
    coord = ros.add(CoordinatorNode(context=ros.context, horizon=H, autostart=False))
    manager = Manager(ros)
    assert manager.state() == "unconfigured" and coord.service is None
    # a transition that does not apply is refused, and nothing changes
    assert not manager.transition(Transition.TRANSITION_ACTIVATE)
    assert manager.state() == "unconfigured"

    assert manager.transition(Transition.TRANSITION_CONFIGURE)
    assert manager.state() == "inactive" and coord.service is not None
    steps = []
    listener = ros.node("listener")
    listener.create_subscription(String, COMMAND_TOPIC, lambda m: steps.append(
        decode_command(from_ros(m), DIMS).valid_from_step), qos_profile(COMMAND_TOPIC, "recorder"))  # counts all
    # the simulator goes on with its default command when no command comes within the lock-step timeout
    sim = ros.add(SimulatorNode(context=ros.context, max_steps=N, forecast_steps=H, exit_on_done=False, log_every=0,
                                lockstep_timeout_s=0.3))
    assert ros.spin_until(lambda: sim.session.step >= 3, LIMIT_S)
    assert steps == [] and coord.ignored_inactive >= 3 and coord.service.diagnostics()["steps_answered"] == 0
    assert coord.status().message.startswith("inactive")

    assert manager.transition(Transition.TRANSITION_ACTIVATE)
    first_active = sim.session.step
    assert ros.spin_until(lambda: len(steps) >= 3, LIMIT_S)
    assert min(steps) >= first_active - 1  # the state it was sent last before activation may be answered

    assert manager.transition(Transition.TRANSITION_DEACTIVATE)
    ros.spin_for(0.2)  # a command solved before the transition may still arrive
    answered = len(steps)
    assert ros.spin_until(lambda: sim.session.done, LIMIT_S)
    assert len(steps) == answered  # an inactive coordinator publishes nothing
    assert manager.state() == "inactive"

    assert manager.transition(Transition.TRANSITION_CLEANUP)
    assert manager.state() == "unconfigured" and coord.service is None
    assert manager.transition(Transition.TRANSITION_CONFIGURE)  # and it can be configured again
    assert manager.state() == "inactive"


def test_a_bad_network_file_fails_configure_and_the_node_stays_unconfigured(ros, tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("regions: 3\n")
    ros.add(CoordinatorNode(context=ros.context, network_config=str(bad), autostart=False))
    manager = Manager(ros)
    assert not manager.transition(Transition.TRANSITION_CONFIGURE)
    assert manager.state() == "unconfigured"
    # with autostart the same file ends the node at once, as a plain node's bad file does
    with pytest.raises(ValueError, match="regions"):
        CoordinatorNode(context=ros.context, network_config=str(bad))


def test_an_inactive_simulator_holds_its_state_and_goes_on_when_activated(ros):
    sim = ros.add(SimulatorNode(context=ros.context, max_steps=N, forecast_steps=H, exit_on_done=False, log_every=0,
                                autostart=False))
    manager = Manager(ros, "simulator")
    assert manager.state() == "unconfigured" and sim.session is None
    states = []
    listener = ros.node("listener")
    listener.create_subscription(String, STATE_TOPIC, lambda m: states.append(m.data), qos_profile(STATE_TOPIC))
    ros.add(CoordinatorNode(context=ros.context, horizon=H))
    assert manager.transition(Transition.TRANSITION_CONFIGURE)
    assert manager.state() == "inactive" and sim.session.step == 0
    ros.spin_for(0.5)
    assert states == [] and sim.session.step == 0  # configured, not started: nothing published, nothing stepped

    assert manager.transition(Transition.TRANSITION_ACTIVATE)
    assert ros.spin_until(lambda: sim.session.step >= 3, LIMIT_S)
    assert manager.transition(Transition.TRANSITION_DEACTIVATE)
    held, published = sim.session.step, len(states)
    ros.spin_for(1.0)  # the coordinator's answer to the last state arrives, and is kept for later
    assert sim.session.step == held and len(states) == published
    assert sim.status().message.startswith("inactive, holding its state")

    assert manager.transition(Transition.TRANSITION_ACTIVATE)
    assert ros.spin_until(lambda: sim.session.done, LIMIT_S)
    # every step ran on a fresh command: the pause cost the run nothing
    assert sim.session.step == N and dict(sim.session.sources) == {"fresh": N}
    assert sim.session.records[-1].conservation_rel_error < 1e-9


def test_the_recorder_writes_only_while_active_and_cleanup_finalises_its_bag(ros, tmp_path):
    rec = ros.add(RecorderNode(context=ros.context, bag_path=str(tmp_path / "bag"), foxglove=False,
                               autostart=False))
    manager = Manager(ros, "recorder")
    assert not (tmp_path / "bag").exists()
    assert manager.transition(Transition.TRANSITION_CONFIGURE)
    assert (tmp_path / "bag").is_dir()  # configure opened the bag
    talker = ros.node("talker")
    pub = talker.create_publisher(String, COMMAND_TOPIC, qos_profile(COMMAND_TOPIC, "publisher"))
    assert ros.spin_until(lambda: pub.get_subscription_count() >= 1, LIMIT_S)
    pub.publish(String(data="while inactive"))
    assert ros.spin_until(lambda: rec.ignored_inactive == 1, LIMIT_S)
    assert manager.transition(Transition.TRANSITION_ACTIVATE)
    for i in range(3):
        pub.publish(String(data=f"active {i}"))
    assert ros.spin_until(lambda: rec.written.get(COMMAND_TOPIC, 0) == 3, LIMIT_S)
    assert rec.status().values["ignored_inactive"] == "1"

    assert manager.transition(Transition.TRANSITION_DEACTIVATE)
    pub.publish(String(data="inactive again"))
    assert ros.spin_until(lambda: rec.ignored_inactive == 2, LIMIT_S)
    assert manager.transition(Transition.TRANSITION_CLEANUP)
    assert manager.state() == "unconfigured" and rec.bag is None
    recorded = [m.text for m in read_bag(tmp_path / "bag", {COMMAND_TOPIC}).messages]
    assert recorded == ["active 0", "active 1", "active 2"]
    # configured again it opens a new bag; the old path is refused, with the reason
    assert not manager.transition(Transition.TRANSITION_CONFIGURE)
    assert manager.state() == "unconfigured"


def test_the_lifecycle_manager_brings_the_suite_up_in_order_and_the_run_is_complete(ros, tmp_path):
    rec = ros.add(RecorderNode(context=ros.context, bag_path=str(tmp_path / "bag"), foxglove=False,
                               autostart=False))
    coord = ros.add(CoordinatorNode(context=ros.context, horizon=H, autostart=False, **command_gate(True)))
    sim = ros.add(SimulatorNode(context=ros.context, max_steps=N, forecast_steps=H, exit_on_done=False, log_every=0,
                                autostart=False, **start_gate(True)))
    manager = ros.add(LifecycleManager(context=ros.context))
    order = []  # the order in which the nodes became active, seen between any two callbacks

    def watch() -> bool:
        order.extend(n.get_name() for n in (rec, coord, sim) if n.active and n.get_name() not in order)
        return manager.finished

    assert ros.spin_until(watch, LIMIT_S, step_s=0.005)
    assert manager.exit_code == 0 and manager.brought_up == order == ["recorder", "coordinator", "simulator"]
    assert all(n.lifecycle_state == "active" for n in (rec, coord, sim))
    assert ros.spin_until(lambda: sim.session.done, LIMIT_S)
    assert dict(sim.session.sources) == {"fresh": N}
    ros.spin_for(0.3)
    rec.close()
    assert rec.complete  # every step's state, forecast and metrics is in the bag


def test_the_lifecycle_manager_names_the_node_it_cannot_bring_up(ros, tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("regions: 3\n")
    ros.add(CoordinatorNode(context=ros.context, network_config=str(bad), autostart=False))
    manager = ros.add(LifecycleManager(context=ros.context, node_names=["coordinator", "simulator"]))
    assert ros.spin_until(lambda: manager.finished, LIMIT_S)
    assert manager.exit_code == 1 and manager.brought_up == []
    assert manager.failure == "coordinator: configure failed (the node's log says why)"
    # a node that never comes: its name and the wait
    missing = ros.add(LifecycleManager(context=ros.context, node_names=["nobody"], service_timeout_s=0.5))
    assert ros.spin_until(lambda: missing.finished, LIMIT_S)
    assert missing.exit_code == 1 and missing.failure.startswith("nobody: no lifecycle services after 0.5 s")


def test_the_lifecycle_manager_asks_again_when_a_transition_is_never_answered(ros, monkeypatch):
    """A lost service response: configure happens but its answer never comes; the manager asks the state again."""
    import threading

    from lifecycle_msgs.msg import State
    from rclpy.callback_groups import ReentrantCallbackGroup
    from rclpy.executors import MultiThreadedExecutor
    from rclpy.node import Node

    import mfd_bringup.lifecycle_manager as lm

    monkeypatch.setattr(lm, "RESEND_S", 0.3)
    release, label = threading.Event(), {"now": "unconfigured"}
    node = Node("lossy", context=ros.context)
    group = ReentrantCallbackGroup()

    def change(request, response):
        if request.transition.id == Transition.TRANSITION_CONFIGURE:
            label["now"] = "inactive"
            release.wait(LIMIT_S)  # the transition happened; its answer is held back until the test ends
        else:
            label["now"] = "active"
        response.success = True
        return response

    def get(request, response):
        response.current_state = State(label=label["now"])
        return response

    node.create_service(ChangeState, "/lossy/change_state", change, callback_group=group)
    node.create_service(GetState, "/lossy/get_state", get, callback_group=group)
    executor = MultiThreadedExecutor(num_threads=3, context=ros.context)
    executor.add_node(node)
    spinner = threading.Thread(target=executor.spin, daemon=True)
    spinner.start()
    try:
        manager = ros.add(lm.LifecycleManager(context=ros.context, node_names=["lossy"]))
        assert ros.spin_until(lambda: manager.finished, LIMIT_S)
        assert manager.exit_code == 0 and manager.brought_up == ["lossy"] and label["now"] == "active"
    finally:
        release.set()
        executor.shutdown(timeout_sec=5)
        node.destroy_node()


def test_a_managed_node_that_cannot_undo_its_configure_is_refused():
    from mfd_msgs_py.managed import ManagedNode

    class Forgetful(ManagedNode):  # no `release`: cleanup and shutdown would leave what configure opened
        pass

    with pytest.raises(TypeError, match="release"):
        Forgetful("forgetful", ())
