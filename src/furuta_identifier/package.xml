<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>furuta_identifier</name>
  <version>0.1.0</version>
  <description>ROS 2 recorder, identifier node and offline FOGWO identification tools for furuta.</description>
  <maintainer email="furuta@example.org">furuta developers</maintainer>
  <license>Apache-2.0</license>
  <!-- furuta-graph and launch/experiment.launch.py start furuta_sim_node's executables -->
  <exec_depend>furuta_model</exec_depend>
  <exec_depend>furuta_sim_node</exec_depend>
  <exec_depend>rclpy</exec_depend>
  <exec_depend>rcl_interfaces</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>std_srvs</exec_depend>
  <exec_depend>rosgraph_msgs</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-yaml</exec_depend>
  <exec_depend>python3-matplotlib</exec_depend>
  <exec_depend>launch</exec_depend>
  <exec_depend>launch_ros</exec_depend>
  <exec_depend>ament_index_python</exec_depend>
  <test_depend>python3-pytest</test_depend>
  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
