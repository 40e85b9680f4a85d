#!/bin/bash
# Source ROS 2 and the colcon install of ehs_ros, then run the command (default: the CMD).
set -e
source "/opt/ros/${ROS_DISTRO:-jazzy}/setup.bash"
source /ws/install/setup.bash
exec "$@"
