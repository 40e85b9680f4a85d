<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<!-- ROS manifest for colcon / rosdep on an apt ROS 2 Jazzy install (build type ament_python).
     The pip path ignores it apart from installing it to share/ehs_ros/ (see setup.py).
     Keep <version> equal to pyproject.toml's (tests/test_packaging.py checks). -->
<package format="3">
  <name>ehs_ros</name>
  <version>0.1.0</version>
  <description>Hardware-in-the-loop ROS 2 (Jazzy) stack for electro-hydraulic servo control with third-order sliding-mode controllers: plant, controller and recorder nodes.</description>
  <maintainer email="maintainers@users.noreply.ehsros.example">ehs_ros maintainers</maintainer>
  <license>Apache-2.0</license>

  <!-- What the code, the launch file and the tests import (tests/test_packaging.py checks it
       against the imports), by rosdep key. -->
  <exec_depend>rclpy</exec_depend>
  <exec_depend>builtin_interfaces</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>lifecycle_msgs</exec_depend>
  <exec_depend>rcl_interfaces</exec_depend>
  <exec_depend>rosgraph_msgs</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>std_srvs</exec_depend>
  <exec_depend>rmw_fastrtps_cpp</exec_depend>
  <exec_depend>ament_index_python</exec_depend>
  <exec_depend>launch</exec_depend>
  <exec_depend>launch_ros</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-yaml</exec_depend>
  <exec_depend>python3-tqdm</exec_depend>
  <exec_depend>python3-scipy</exec_depend>
  <exec_depend>python3-rosbags-pip</exec_depend>
  <!-- pip-only (docker/Dockerfile pip-installs them with pyproject.toml's bounds):
       no rosdep key: mcap, dask (dask[distributed]), pyarrow, apsw, backports.zstd;
       with matplotlib from pip: pillow;
       keys whose Ubuntu 24.04 packages are older than pyproject.toml's bounds: numba
       (python3-numba), matplotlib (python3-matplotlib is 3.6.3, below >=3.8), pymodbus
       (python3-pymodbus; python3-pymodbus-pip takes no version bound, and pymodbus's minor
       versions change its API). -->

  <test_depend>python3-pytest</test_depend>
  <test_depend>python3-pytest-timeout</test_depend>
  <test_depend>python3-hypothesis</test_depend>
  <!-- pip-only for the tests: pytest-rerunfailures (no rosdep key); the lint's ruff and mypy
       are pinned in pyproject.toml's test extra. -->

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
