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

  <exec_depend>rclpy</exec_depend>
  <exec_depend>builtin_interfaces</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>rosgraph_msgs</exec_depend>
  <exec_depend>rmw_fastrtps_cpp</exec_depend>
  <exec_depend>ament_index_python</exec_depend>
  <exec_depend>launch</exec_depend>
  <exec_depend>launch_ros</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-yaml</exec_depend>
  <exec_depend>python3-matplotlib</exec_depend>
  <exec_depend>python3-tqdm</exec_depend>
  <!-- numba and mcap have no apt packages on Ubuntu 24.04, and its python3-pymodbus is too old:
       docker/Dockerfile pip-installs them. -->

  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
