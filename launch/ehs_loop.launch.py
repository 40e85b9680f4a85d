"""The ehs_ros loop on an apt/colcon ROS 2 install: plant, controller and recorder.

    ros2 launch ehs_ros ehs_loop.launch.py law:=optimal_reaching
    ros2 launch ehs_ros ehs_loop.launch.py params_file:=/path/to/params.yaml

``law`` is passed to the controller as its ``law`` parameter. ``params_file`` is a ROS 2
parameters file (``<node>: {ros__parameters: {...}}``) given to all three nodes; by default
share/ehs_ros/msgs_config/ros_params.yaml, used only if the package installs one.
The pip/venv path has no ``ros2 launch``: there run the nodes as ``lib/ehs_ros/<node>``.
"""

import os

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument, OpaqueFunction
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node

PACKAGE = "ehs_ros"


def _default_params_file() -> str:
    return os.path.join(get_package_share_directory(PACKAGE), "msgs_config", "ros_params.yaml")


def _nodes(context):
    law = LaunchConfiguration("law").perform(context)
    params_file = LaunchConfiguration("params_file").perform(context)
    files = [params_file] if params_file and os.path.isfile(params_file) else []
    if params_file and not files and params_file != _default_params_file():
        raise FileNotFoundError(f"params_file {params_file!r} does not exist")

    def node(executable, extra=None):
        return Node(
            package=PACKAGE,
            executable=executable,
            output="screen",
            parameters=files + ([extra] if extra else []),
        )

    return [node("plant"), node("controller", {"law": law}), node("recorder")]


def generate_launch_description():
    return LaunchDescription(
        [
            DeclareLaunchArgument(
                "law",
                default_value="optimal_reaching",
                description="Control law for the controller node (a module of ehs_ros/laws/)",
            ),
            DeclareLaunchArgument(
                "params_file",
                default_value=_default_params_file(),
                description="ROS 2 parameters YAML for all three nodes (skipped if absent)",
            ),
            OpaqueFunction(function=_nodes),
        ]
    )
