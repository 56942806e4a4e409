"""The shipped launch file, against stand-ins for `launch` and `launch_ros` (not installable from PyPI).

The stand-ins record what the file builds, so the test checks the nodes it
starts (package, executable, name, parameters) and that the end of the
simulator ends the launch; it cannot check ROS's launch machinery itself.
"""

import importlib.util
import sys
import types
from pathlib import Path

import pytest

pytestmark = [pytest.mark.ros, pytest.mark.process]

LAUNCH_FILE = Path(__file__).resolve().parents[1] / "src/mfd_bringup/launch/mfd_suite.launch.py"


class _Recorded:
    def __init__(self, *args, **kwargs):
        self.args, self.kwargs = args, kwargs


def _stub_modules(values: dict) -> dict:
    class LaunchConfiguration(_Recorded):
        def perform(self, context):
            return context[self.args[0]]

    mods = {name: types.ModuleType(name) for name in (
        "launch", "launch.actions", "launch.event_handlers", "launch.events", "launch.substitutions",
        "launch_ros", "launch_ros.actions")}
    mods["launch"].LaunchDescription = _Recorded
    for name in ("DeclareLaunchArgument", "EmitEvent", "OpaqueFunction", "RegisterEventHandler"):
        setattr(mods["launch.actions"], name, type(name, (_Recorded,), {}))
    mods["launch.event_handlers"].OnProcessExit = type("OnProcessExit", (_Recorded,), {})
    mods["launch.events"].Shutdown = type("Shutdown", (_Recorded,), {})
    mods["launch.substitutions"].LaunchConfiguration = LaunchConfiguration
    mods["launch_ros.actions"].Node = type("Node", (_Recorded,), {})
    return mods


def _actions(monkeypatch, **context):
    for name, mod in _stub_modules(context).items():
        monkeypatch.setitem(sys.modules, name, mod)
    spec = importlib.util.spec_from_file_location("mfd_suite_launch", LAUNCH_FILE)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    desc = module.generate_launch_description()
    (entities,) = desc.args
    declared = {e.args[0]: e.kwargs["default_value"] for e in entities if type(e).__name__ == "DeclareLaunchArgument"}
    opaque = next(e for e in entities if type(e).__name__ == "OpaqueFunction")
    return declared, opaque.kwargs["function"]({**declared, **context})


def _nodes(actions):
    return {a.kwargs["name"]: a.kwargs for a in actions if type(a).__name__ == "Node"}


MANAGED = {"autostart": False}


def test_launch_starts_the_three_nodes_managed_and_ends_with_the_simulator(monkeypatch):
    declared, actions = _actions(monkeypatch, params_file="/p.yaml", bag_path="/bags/run1")
    assert declared == {"params_file": "", "record": "true", "bag_path": "", "foxglove": "false",
                        "foxglove_port": "8765", "standby": "false"}
    nodes = _nodes(actions)
    assert {n: (k["package"], k["executable"]) for n, k in nodes.items()} == {
        "recorder": ("mfd_bags", "recorder"),
        "coordinator": ("mfd_coordinator", "coordinator"),
        "simulator": ("mfd_sim", "simulator"),
        "lifecycle_manager": ("mfd_bringup", "lifecycle_manager"),
    }
    # the coordinator sends its first command only once the simulator and the recorder have matched it
    assert nodes["coordinator"]["parameters"] == ["/p.yaml", {"min_command_subscribers": 2}, MANAGED]
    assert nodes["simulator"]["parameters"] == ["/p.yaml", {"min_state_subscribers": 2, "min_forecast_subscribers": 2,
                                                            "min_metrics_subscribers": 1, "min_command_listeners": 1},
                                                MANAGED]
    assert nodes["recorder"]["parameters"] == ["/p.yaml", {"bag_path": "/bags/run1"}, MANAGED]
    # the manager brings them up recorder first, so that the bag has step 0
    assert nodes["lifecycle_manager"]["parameters"] == [{"node_names": ["recorder", "coordinator", "simulator"]}]
    (handler,) = [a for a in actions if type(a).__name__ == "RegisterEventHandler"]
    on_exit = handler.args[0].kwargs
    assert on_exit["target_action"].kwargs["name"] == "simulator"
    assert type(on_exit["on_exit"][0].kwargs["event"]).__name__ == "Shutdown"


@pytest.mark.parametrize("record", ["true", "false"])
def test_launch_with_the_live_view_waits_for_it_too(monkeypatch, record):
    _, actions = _actions(monkeypatch, params_file="/p.yaml", record=record, foxglove="true", foxglove_port="9001")
    nodes = _nodes(actions)
    r = 1 if record == "true" else 0
    assert set(nodes) == {"coordinator", "simulator", "foxglove_view", "lifecycle_manager"} | (
        {"recorder"} if r else set())
    assert (nodes["foxglove_view"]["package"], nodes["foxglove_view"]["executable"]) == ("mfd_foxglove",
                                                                                         "foxglove_view")
    assert nodes["foxglove_view"]["parameters"] == ["/p.yaml", {"port": 9001}]
    # the view is one more subscriber on every topic, as the recorder is: nothing goes out before it listens
    assert nodes["coordinator"]["parameters"] == ["/p.yaml", {"min_command_subscribers": 2 + r}, MANAGED]
    assert nodes["simulator"]["parameters"] == ["/p.yaml", {"min_state_subscribers": 2 + r,
                                                            "min_forecast_subscribers": 2 + r,
                                                            "min_metrics_subscribers": 1 + r,
                                                            "min_command_listeners": 1 + r}, MANAGED]


def test_launch_with_a_standby_starts_two_coordinators_sharing_the_lease(monkeypatch, tmp_path):
    params = tmp_path / "p.yaml"
    params.write_text("coordinator:\n  ros__parameters:\n    horizon: 7\nsimulator:\n  ros__parameters:\n"
                      "    scenario: light\n")
    _, actions = _actions(monkeypatch, params_file=str(params), standby="true")
    nodes = _nodes(actions)
    assert (nodes["coordinator_standby"]["package"], nodes["coordinator_standby"]["executable"]) == (
        "mfd_coordinator", "coordinator")
    gate = {"min_command_subscribers": 2}
    assert nodes["coordinator"]["parameters"] == [str(params), gate, MANAGED, {"role": "primary"}]
    # the file's coordinator section does not reach a node of another name: it is passed on, so both plan alike
    assert nodes["coordinator_standby"]["parameters"] == [str(params), gate, MANAGED, {"horizon": 7},
                                                          {"role": "standby"}]
    # the simulator waits for both coordinators (and the recorder) on the state and forecast topics
    sim = nodes["simulator"]["parameters"][1]
    assert (sim["min_state_subscribers"], sim["min_forecast_subscribers"]) == (3, 3)
    assert nodes["lifecycle_manager"]["parameters"] == [
        {"node_names": ["recorder", "coordinator", "coordinator_standby", "simulator"]}]


def test_the_params_file_defaults_to_the_installed_one(monkeypatch):
    # in a ROS install (an ament index), as nav2_bringup does; without one (pip), the nodes' defaults
    index = types.ModuleType("ament_index_python.packages")
    index.get_package_share_directory = lambda pkg: f"/opt/ws/install/{pkg}/share/{pkg}"
    monkeypatch.setitem(sys.modules, "ament_index_python.packages", index)
    declared, _ = _actions(monkeypatch)
    assert declared["params_file"] == "/opt/ws/install/mfd_bringup/share/mfd_bringup/config/suite.params.yaml"


@pytest.mark.parametrize("record", ["false", "False", "0"])
def test_launch_without_recorder_or_params_file(monkeypatch, record):
    _, actions = _actions(monkeypatch, record=record)
    nodes = _nodes(actions)
    assert set(nodes) == {"coordinator", "simulator", "lifecycle_manager"}
    assert nodes["coordinator"]["parameters"] == [{"min_command_subscribers": 1}, MANAGED]
    assert nodes["simulator"]["parameters"] == [{"min_state_subscribers": 1, "min_forecast_subscribers": 1,
                                                  "min_metrics_subscribers": 0, "min_command_listeners": 0}, MANAGED]
    assert nodes["lifecycle_manager"]["parameters"] == [{"node_names": ["coordinator", "simulator"]}]


def test_installed_as_data():
    setup = (LAUNCH_FILE.parents[1] / "setup.py").read_text()
    assert '"/launch", glob("launch/*.launch.py")' in setup
