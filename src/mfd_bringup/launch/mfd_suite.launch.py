"""Simulator, coordinator and (optionally) the recorder, for a ROS 2 install.

    ros2 launch mfd_bringup mfd_suite.launch.py [params_file:=/abs/path.yaml] [record:=true]
        [bag_path:=/abs/bag_dir] [foxglove:=false] [foxglove_port:=8765] [standby:=false]

`params_file` defaults to the installed share/mfd_bringup/config/suite.params.yaml
(the default case), as nav2_bringup does with its parameters.

The simulator, the coordinator and the recorder are managed nodes started
with autostart:=false; `lifecycle_manager` configures and activates them in
order, the recorder first, and ends.  The run ends when the simulator does (its exit_on_done), which shuts the
launch down; launch then sends SIGINT to the others and the recorder
finalises its bag.  With foxglove:=true the live view (`foxglove_view`)
serves the run to Foxglove on foxglove_port, and the simulator and the
coordinator wait for it as for the recorder.  With standby:=true a second
coordinator, `coordinator_standby`, runs beside the first (roles primary and
standby, sharing the lease; the params file's coordinator section is passed
to it too, so both plan alike).  The pip install's `mfd-suite` does the
same without launch.
"""

import os

import yaml
from launch.actions import DeclareLaunchArgument, EmitEvent, OpaqueFunction, RegisterEventHandler
from launch.event_handlers import OnProcessExit
from launch.events import Shutdown
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node

from launch import LaunchDescription
from mfd_msgs_py import command_gate, start_gate


def _flag(context, name: str) -> bool:
    return LaunchConfiguration(name).perform(context).lower() in ("true", "1", "yes")


def _coordinator_section(params_file: str) -> dict:
    """The params file's coordinator parameters, for a coordinator of another name (the standby)."""
    if not params_file:
        return {}
    with open(params_file) as f:
        data = yaml.safe_load(f) or {}
    for key in ("coordinator", "/coordinator"):
        if key in data:
            return dict((data[key] or {}).get("ros__parameters") or {})
    return {}


def _nodes(context):
    params_file = LaunchConfiguration("params_file").perform(context)
    record = _flag(context, "record")
    foxglove = _flag(context, "foxglove")
    standby = _flag(context, "standby")
    bag_path = LaunchConfiguration("bag_path").perform(context)
    files = [params_file] if params_file else []
    monitors = 1 if foxglove else 0
    # later entries win: the simulator must wait for the recorder (and the view) too, or they miss step 0
    managed = {"autostart": False}  # the lifecycle manager brings them up, in order
    simulator = Node(package="mfd_sim", executable="simulator", name="simulator",
                     parameters=files + [start_gate(record, monitors, 2 if standby else 1), managed],
                     output="screen")
    coordinators = ["coordinator", "coordinator_standby"] if standby else ["coordinator"]
    order = (["recorder"] if record else []) + coordinators + ["simulator"]
    # with a standby: the roles, and the file's coordinator section for the node of the other name
    lease = {"coordinator": [{"role": "primary"}],
             "coordinator_standby": [_coordinator_section(params_file), {"role": "standby"}]} if standby else {}
    actions = [
        *(Node(package="mfd_coordinator", executable="coordinator", name=name,
               parameters=files + [command_gate(record, monitors), managed] + lease.get(name, []),
               output="screen")
          for name in coordinators),
        simulator,
        Node(package="mfd_bringup", executable="lifecycle_manager", name="lifecycle_manager",
             parameters=[{"node_names": order}], output="screen"),
        RegisterEventHandler(OnProcessExit(target_action=simulator,
                                           on_exit=[EmitEvent(event=Shutdown(reason="simulation over"))])),
    ]
    if foxglove:
        port = int(LaunchConfiguration("foxglove_port").perform(context))
        actions.insert(0, Node(package="mfd_foxglove", executable="foxglove_view", name="foxglove_view",
                               parameters=files + [{"port": port}], output="screen"))
    if record:
        actions.insert(0, Node(package="mfd_bags", executable="recorder", name="recorder",
                               parameters=files + ([{"bag_path": bag_path}] if bag_path else []) + [managed],
                               output="screen"))
    return actions


def _installed_params() -> str:
    try:
        from ament_index_python.packages import get_package_share_directory

        return os.path.join(get_package_share_directory("mfd_bringup"), "config", "suite.params.yaml")
    except (ImportError, LookupError, OSError):  # no ament index (a pip install): the nodes' own defaults
        return ""


def generate_launch_description():
    return LaunchDescription([
        DeclareLaunchArgument("params_file", default_value=_installed_params(),
                              description="ROS params YAML for all nodes ('' for the nodes' own defaults)"),
        DeclareLaunchArgument("record", default_value="true", description="record a bag"),
        DeclareLaunchArgument("bag_path", default_value="", description="bag directory; empty: ./mfd_bag_<time>"),
        DeclareLaunchArgument("foxglove", default_value="false",
                              description="serve the run live to Foxglove (foxglove_view)"),
        DeclareLaunchArgument("foxglove_port", default_value="8765",
                              description="port of the live view's WebSocket server"),
        DeclareLaunchArgument("standby", default_value="false",
                              description="a standby coordinator beside the primary, taking over if it fails"),
        OpaqueFunction(function=_nodes),
    ])
