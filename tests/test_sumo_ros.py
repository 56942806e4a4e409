"""The coordinator node, unchanged, drives the simulator node in its SUMO mode (in one process, own Context)."""

import pytest
import yaml

pytest.importorskip("libsumo")

from mfd_coordinator.coordinator import Coordinator, controller  # noqa: E402
from mfd_coordinator.lp.settings import ProblemSettings  # noqa: E402
from mfd_coordinator.ros.coordinator_node import CoordinatorNode  # noqa: E402
from mfd_model.runner import run  # noqa: E402
from mfd_msgs_py import command_gate, start_gate  # noqa: E402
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


@pytest.mark.process
def test_mfd_suite_with_the_sumo_plant_runs_three_processes_and_records_the_sumo_run(tmp_path):
    """`mfd-suite --plant sumo` as a user starts it: SUMO behind the simulator process, recorded, as without ROS."""
    import json
    import subprocess
    import sys

    import numpy as np

    from mfd_bags.evaluate import decode_run
    from mfd_bags.storage import read_bag
    from mfd_model.messages import dims_of
    from ros_harness import fresh_domain_id, ros_env

    config, params, out = tmp_path / "small.yaml", tmp_path / "sumo.params.yaml", tmp_path / "out"
    config.write_text(yaml.safe_dump(small_net_dict()))
    params.write_text(yaml.safe_dump({"simulator": {"ros__parameters": {"sumo_block": 2, "sumo_spacing_m": 150.0,
                                                                        "seed": 5}}}))
    p = subprocess.run([sys.executable, "-m", "mfd_bringup.suite", "--params-file", str(params),
                        "--config", str(config), "--plant", "sumo", "--horizon", str(H), "--out", str(out),
                        "--json", "--timeout", "120", "--domain-id", str(fresh_domain_id())],
                       capture_output=True, text=True, timeout=240, env=ros_env(0))
    assert p.returncode == 0, p.stderr[-3000:]
    summary = json.loads(p.stdout)
    res = summary["results"]
    steps = res["steps"]
    assert res["command_sources"] == {"fresh": steps} and res["lockstep_timeouts"] == 0
    assert res["metrics"]["vehicles_exited"] == res["metrics"]["vehicles_requested"] == 80  # SUMO's vehicles
    assert summary["bag"]["topics"]["/mfd/metrics"] == steps and summary["bag"]["invalid"] == 0
    assert summary["metrics_from_bag"] == pytest.approx(res["metrics"], rel=1e-12, abs=1e-12)
    assert (out / "sumo" / "grid.net.xml").is_file()  # the generated network, in the suite's folder

    # the recorded run is the ROS-free closed loop on SUMO with the same network, layout and seed
    scn = build_scenario(small_net(), "short", tmp_path / "free", GridLayout(block=2, spacing_m=150.0), seed=5)
    with SumoPlant(scn, seed=5) as plant:
        trace = run(plant, controller(Coordinator(scn.net, ProblemSettings(horizon=H)), scn.scenario))
    recorded = decode_run(read_bag(out / "bag"), dims_of(scn.net))
    assert len(trace.records) == steps
    for k, rec in enumerate(trace.records):
        got = recorded.metrics[k]
        np.testing.assert_allclose(got.density, rec.density, rtol=0, atol=1e-9)
        np.testing.assert_allclose(got.queue, rec.queue, rtol=0, atol=1e-9)
        assert got.in_buffers == rec.in_buffers and got.exited == rec.exited
