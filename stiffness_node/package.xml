<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>stiffness_node</name>
  <version>0.1.0</version>
  <description>Perturbation signal, bag recorder and frequency-domain endpoint impedance of the human arm.</description>
  <maintainer email="maintainers@iiwa-stiffness.invalid">iiwa stiffness maintainers</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>rclpy</exec_depend>
  <exec_depend>geometry_msgs</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>iiwa_common</exec_depend>
  <!-- stiffness_experiment starts the iiwa_ik and sim_bridge executables (no import of either) -->
  <exec_depend>iiwa_ik_node</exec_depend>
  <exec_depend>sim_bridge</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-scipy</exec_depend>
  <exec_depend>python3-matplotlib</exec_depend>

  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
