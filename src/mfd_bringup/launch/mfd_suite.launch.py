"""Simulator, coordinator and (optionally) the recorder, for a ROS 2 install.

    ros2 launch mfd_bringup mfd_suite.launch.py [params_file:=/abs/path.yaml] [record:=true]
        [bag_path:=/abs/bag_dir]

`params_file` defaults to the installed share/mfd_bringup/config/suite.params.yaml
(the default case), as nav2_bringup does with its parameters.

The run ends when the simulator does (its exit_on_done), which shuts the
launch down; launch then sends SIGINT to the others and the recorder
finalises its bag.  The pip install's `mfd-suite` does the same without launch.
"""

import os

from launch.actions import DeclareLaunchArgument, EmitEvent, OpaqueFunction, RegisterEventHandler
from launch.event_handlers import OnProcessExit
from launch.events import Shutdown
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node

from launch import LaunchDescription
from mfd_msgs_py import command_gate, start_gate


def _nodes(context):
    params_file = LaunchConfiguration("params_file").perform(context)
    record = LaunchConfiguration("record").perform(context).lower() in ("true", "1", "yes")
    bag_path = LaunchConfiguration("bag_path").perform(context)
    files = [params_file] if params_file else []
    # later entries win: the simulator must wait for the recorder too, or it misses step 0
    sim_overrides = start_gate(record)
    simulator = Node(package="mfd_sim", executable="simulator", name="simulator",
                     parameters=files + [sim_overrides], output="screen")
    actions = [
        Node(package="mfd_coordinator", executable="coordinator", name="coordinator",
             parameters=files + [command_gate(record)], output="screen"),
        simulator,
        RegisterEventHandler(OnProcessExit(target_action=simulator,
                                           on_exit=[EmitEvent(event=Shutdown(reason="simulation over"))])),
    ]
    if record:
        actions.insert(0, Node(package="mfd_bags", executable="recorder", name="recorder",
                               parameters=files + ([{"bag_path": bag_path}] if bag_path else []), output="screen"))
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
        OpaqueFunction(function=_nodes),
    ])
