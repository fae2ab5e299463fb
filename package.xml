<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>ntrl_ros</name>
  <version>0.1.0</version>
  <description>
    NTRL: physics-informed temporal-difference metric learning for robot motion planning.
    Ships the ROS-free core library ntrl_core and the ROS 2 nodes ntrl_ros.
    PyTorch is not a rosdep key on every platform: install it with pip (CPU or CUDA build),
    e.g. `pip install torch`, before running the nodes, with trimesh, python-fcl, scikit-fmm
    and threadpoolctl.
  </description>
  <maintainer email="maintainers@ntrl.dev">ntrl maintainers</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>rclpy</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>trajectory_msgs</exec_depend>
  <exec_depend>nav_msgs</exec_depend>
  <exec_depend>visualization_msgs</exec_depend>
  <exec_depend>builtin_interfaces</exec_depend>
  <exec_depend>ntrl_msgs</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-scipy</exec_depend>
  <exec_depend>python3-yaml</exec_depend>
  <exec_depend>python3-matplotlib</exec_depend>
  <exec_depend>python3-tqdm</exec_depend>

  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
