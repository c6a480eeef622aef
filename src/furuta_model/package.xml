<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>furuta_model</name>
  <version>0.1.0</version>
  <description>Pure-Python core of furuta: fractional-order hybrid Furuta pendulum model, FOGWO identification, bag I/O. Never imports rclpy.</description>
  <maintainer email="furuta@example.org">furuta developers</maintainer>
  <license>Apache-2.0</license>
  <!-- every third-party import of furuta_model, by its rosdep key (rosbags is on PyPI only: the -pip key);
       dask/distributed are optional (only for a dask scheduler) and not declared -->
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-scipy</exec_depend>
  <exec_depend>python3-yaml</exec_depend>
  <exec_depend>python3-numba</exec_depend>
  <exec_depend>python3-rosbags-pip</exec_depend>
  <exec_depend>python3-threadpoolctl</exec_depend>
  <test_depend>python3-pytest</test_depend>
  <test_depend>python3-hypothesis</test_depend>
  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
