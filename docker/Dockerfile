# syntax=docker/dockerfile:1
# ehs_ros on an apt ROS 2 Jazzy (Ubuntu 24.04) image, built with colcon (ament_python).
# Build from the repository root:  docker build -f docker/Dockerfile -t ehs_ros .
# Run the reproduction:            docker run --rm -v "$PWD/out:/ws/out" ehs_ros
# See docker/README.md.
FROM ros:jazzy

SHELL ["/bin/bash", "-o", "pipefail", "-c"]
ENV DEBIAN_FRONTEND=noninteractive \
    PIP_BREAK_SYSTEM_PACKAGES=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1

# package.xml's exec_depends, from apt (ros-base already has most of the ROS ones): every
# ROS key as ros-jazzy-<key>, every python3-* key but the -pip ones (pip, below);
# tests/test_packaging.py holds this list equal to package.xml's.
RUN apt-get update && apt-get install -y --no-install-recommends \
        python3-pip \
        python3-colcon-common-extensions \
        python3-numpy \
        python3-yaml \
        python3-tqdm \
        python3-scipy \
        ros-jazzy-rclpy \
        ros-jazzy-builtin-interfaces \
        ros-jazzy-diagnostic-msgs \
        ros-jazzy-lifecycle-msgs \
        ros-jazzy-rcl-interfaces \
        ros-jazzy-rosgraph-msgs \
        ros-jazzy-sensor-msgs \
        ros-jazzy-std-msgs \
        ros-jazzy-std-srvs \
        ros-jazzy-rmw-fastrtps-cpp \
        ros-jazzy-ament-index-python \
        ros-jazzy-launch \
        ros-jazzy-launch-ros \
    && rm -rf /var/lib/apt/lists/*

# What Ubuntu does not package, with the version bounds of pyproject.toml (the one place they
# are written): every [project] dependency that is neither a ros-jazzy-* wheel (apt provides
# ROS) nor one of the apt Python packages above. The constraint keeps apt's numpy: pip fails
# rather than shadow it with a second numpy in /usr/local.
COPY pyproject.toml /tmp/ehs_pyproject.toml
RUN python3 - <<'PY' > /tmp/pip-deps.txt
import re, tomllib
apt = {"numpy", "pyyaml", "tqdm", "scipy"}
for dep in tomllib.load(open("/tmp/ehs_pyproject.toml", "rb"))["project"]["dependencies"]:
    name = re.split(r"[<>=!~;\[ ]", dep, maxsplit=1)[0].lower()
    if not name.startswith("ros-") and name not in apt:
        print(dep)
PY
RUN python3 -c 'import numpy; print("numpy==" + numpy.__version__)' > /tmp/apt-numpy.txt \
    && cat /tmp/pip-deps.txt \
    && pip3 install --constraint /tmp/apt-numpy.txt --requirement /tmp/pip-deps.txt \
    && rm /tmp/apt-numpy.txt /tmp/pip-deps.txt /tmp/ehs_pyproject.toml

WORKDIR /ws
COPY . /ws/src/ehs_ros
# --symlink-install: the package is imported from src/, where ehs_ros/config.py finds
# msgs_config/ next to it (a plain install would leave only share/ehs_ros/msgs_config).
RUN source /opt/ros/jazzy/setup.bash \
    && colcon build --symlink-install --packages-select ehs_ros --event-handlers console_cohesion+ \
    && test -x install/ehs_ros/lib/ehs_ros/controller \
    && test -f install/ehs_ros/share/ehs_ros/package.xml

# Nodes talk inside the container unless told otherwise (-e ROS_AUTOMATIC_DISCOVERY_RANGE=SUBNET).
ENV ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST
ENTRYPOINT ["/ws/src/ehs_ros/docker/entrypoint.sh"]
CMD ["ros2", "run", "ehs_ros", "ehs-ros", "reproduce"]
