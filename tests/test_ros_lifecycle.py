"""The coordinator as a managed node: the standard lifecycle services, in one process, through real topics."""

import pytest
from lifecycle_msgs.msg import Transition
from lifecycle_msgs.srv import ChangeState, GetState
from std_msgs.msg import String

from mfd_coordinator.ros.coordinator_node import CoordinatorNode
from mfd_model.messages import dims_of
from mfd_model.network import load_network
from mfd_msgs_py import COMMAND_TOPIC, decode_command, from_ros, qos_profile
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
        decode_command(from_ros(m), DIMS).valid_from_step), qos_profile(COMMAND_TOPIC))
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
