"""The ehs_ros loop on an apt/colcon ROS 2 install: plant, controller and recorder.

    ros2 launch ehs_ros ehs_loop.launch.py law:=optimal_reaching
    ros2 launch ehs_ros ehs_loop.launch.py params_file:=/path/to/params.yaml

``law`` is passed to the controller as its ``law`` parameter. Each node first gets its own
share/ehs_ros/msgs_config/<node>.params.yaml (plant, controller) if installed; ``params_file``
is an extra ROS 2 parameters file (``<node>: {ros__parameters: {...}}``) given to all three
nodes after those. The plant waits for the controller and the recorder before sample 0.
The pip/venv path has no ``ros2 launch``: there run the nodes as ``lib/ehs_ros/<node>``.
"""

import os

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument, OpaqueFunction
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node

PACKAGE = "ehs_ros"


def _node_params_file(node: str) -> str:
    return os.path.join(get_package_share_directory(PACKAGE), "msgs_config", f"{node}.params.yaml")


def _nodes(context):
    law = LaunchConfiguration("law").perform(context)
    params_file = LaunchConfiguration("params_file").perform(context)
    if params_file and not os.path.isfile(params_file):
        raise FileNotFoundError(f"params_file {params_file!r} does not exist")
    extra_files = [params_file] if params_file else []

    def node(executable, extra=None):
        own = _node_params_file(executable)
        return Node(
            package=PACKAGE,
            executable=executable,
            output="screen",
            parameters=([own] if os.path.isfile(own) else []) + extra_files + ([extra] if extra else []),
        )

    return [node("recorder"), node("controller", {"law": law}), node("plant", {"wait_for_subscribers": 2})]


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
                default_value="",
                description="extra ROS 2 parameters YAML for all three nodes (after their own files)",
            ),
            OpaqueFunction(function=_nodes),
        ]
    )
