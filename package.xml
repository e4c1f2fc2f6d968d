<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>redpar_ros</name>
  <version>0.1.0</version>
  <description>
    Control of a redundantly actuated planar parallel robot (4-RRR): kinematic and
    dynamic model, plant simulator, computed-torque, sliding-mode and generalized
    predictive controllers with redundancy resolution, and ROS 2 nodes around them.
  </description>
  <maintainer email="redpar@example.org">redpar_ros maintainers</maintainer>
  <license>Apache-2.0</license>

  <!-- ROS 2 client library and interfaces used by redpar_ros/nodes/ only;
       the numerical core (redpar_ros/*.py) is plain numpy/scipy. -->
  <exec_depend>rclpy</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>trajectory_msgs</exec_depend>
  <exec_depend>geometry_msgs</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>rosgraph_msgs</exec_depend>
  <exec_depend>builtin_interfaces</exec_depend>
  <exec_depend>rcl_interfaces</exec_depend>
  <exec_depend>ament_index_python</exec_depend>
  <exec_depend>launch_ros</exec_depend>
  <exec_depend>ros2launch</exec_depend>

  <!-- Python libraries with a system package on Ubuntu 24.04 / Debian. -->
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-scipy</exec_depend>
  <exec_depend>python3-yaml</exec_depend>
  <exec_depend>python3-matplotlib</exec_depend>

  <!-- osqp and mcap have no Debian/Ubuntu package (apt-cache finds neither
       python3-osqp nor python3-mcap on Debian 12), so they can only come from PyPI.
       rosdistro's convention for such dependencies is a "python3-<name>-pip" key
       (rosdep/python.yaml, e.g. python3-qpsolvers-pip); these two keys follow it.
       They could not be checked against the live rosdep database from this machine:
       if rosdep reports them as unresolvable on your system, let rosdep skip them
       (its "skip-keys" option, or "-r" to continue past errors) and install the
       Python packages with pip instead: osqp, mcap, mcap-ros2-support (the pinned
       versions are in requirements.txt). -->
  <exec_depend>python3-osqp-pip</exec_depend>
  <exec_depend>python3-mcap-pip</exec_depend>

  <test_depend>ament_flake8</test_depend>
  <test_depend>ament_pep257</test_depend>
  <test_depend>python3-pytest</test_depend>
  <!-- reruns a failed test of the loop's timing once (test/conftest.py, realtime) -->
  <test_depend>python3-pytest-rerunfailures</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
