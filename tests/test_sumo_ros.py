"""The coordinator node, unchanged, drives the simulator node in its SUMO mode (in one process, own Context)."""

import pytest
import yaml

pytest.importorskip("libsumo")

from mfd_coordinator.coordinator import Coordinator, controller  # noqa: E402
from mfd_coordinator.lp.problem import ProblemSettings  # noqa: E402
from mfd_coordinator.ros.coordinator_node import CoordinatorNode  # noqa: E402
from mfd_msgs_py import command_gate, start_gate  # noqa: E402
from mfd_sim.runner import run  # noqa: E402
from mfd_sim.simulator_node import SimulatorNode  # noqa: E402
from mfd_sim.sumo.bridge import SumoPlant  # noqa: E402
from mfd_sim.sumo.scenario import GridLayout, build_scenario  # noqa: E402
from ros_harness import assert_records_equal  # noqa: E402
from sumo_cases import small_net, small_net_dict  # noqa: E402

pytestmark = pytest.mark.ros
H = 5


def test_lockstep_on_sumo_equals_the_ros_free_closed_loop_on_sumo(ros, tmp_path):
    config = tmp_path / "small.yaml"
    config.write_text(yaml.safe_dump(small_net_dict()))
    ros.add(CoordinatorNode(context=ros.context, network_config=str(config), horizon=H, **command_gate(False)))
    sim = ros.add(SimulatorNode(
        context=ros.context, network_config=str(config), plant="sumo", sumo_dir=str(tmp_path / "ros"),
        sumo_block=2, sumo_spacing_m=150.0, seed=5, forecast_steps=H, exit_on_done=False, log_every=0,
        lockstep_timeout_s=30.0, **start_gate(False)))
    assert ros.spin_until(lambda: sim.session.done, 60.0), f"stuck at step {sim.session.step}"
    s = sim.session
    assert dict(s.sources) == {"fresh": s.step}  # every step ran on the coordinator's command for it
    assert s.plant.state.exited == s.plant.state.requested == len(s.plant.scn.trips)

    # the same on SUMO without ROS: same network, seed and commands give the same run
    scn = build_scenario(small_net(), "short", tmp_path / "free", GridLayout(block=2, spacing_m=150.0), seed=5)
    with SumoPlant(scn, seed=5) as plant:
        trace = run(plant, controller(Coordinator(scn.net, ProblemSettings(horizon=H)), scn.scenario))
    assert_records_equal(s.records, trace.records)
