<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>insmos</name>
  <version>0.1.0</version>
  <description>
    Online LiDAR moving-object segmentation and 3D detection of cars, pedestrians and cyclists
    (the InsMOS method). A ROS-free C++17 inference core (Eigen, nlohmann_json, no libtorch),
    a nodelet and node wrapping it, offline tools, and a PyTorch training sidecar in training/.
  </description>
  <maintainer email="maintainers@users.noreply.insmos.example">insmos maintainers</maintainer>
  <!-- The project has not chosen a licence yet; replace before any release. -->
  <license>TODO</license>

  <buildtool_depend>catkin</buildtool_depend>

  <!-- ROS wrapper (src/ros) -->
  <depend>roscpp</depend>
  <depend>roslib</depend>
  <depend>nodelet</depend>
  <depend>pluginlib</depend>
  <depend>tf2</depend>
  <depend>tf2_ros</depend>
  <depend>tf2_eigen</depend>
  <depend>tf2_sensor_msgs</depend>
  <depend>sensor_msgs</depend>
  <depend>geometry_msgs</depend>
  <depend>std_msgs</depend>
  <depend>visualization_msgs</depend>
  <depend>diagnostic_updater</depend>
  <depend>dynamic_reconfigure</depend>
  <depend>message_filters</depend>

  <!-- insmos/BoundingBox, insmos/BoundingBoxArray (jsk_recognition_msgs' definitions) -->
  <build_depend>message_generation</build_depend>
  <build_export_depend>message_runtime</build_export_depend>
  <exec_depend>message_runtime</exec_depend>

  <!-- C++ core (src/core): header-only libraries -->
  <depend>eigen</depend>
  <!-- rosdep key of nlohmann/json (Debian/Ubuntu package nlohmann-json3-dev) -->
  <depend>nlohmann-json-dev</depend>

  <!-- Python scripts (bag conversion, end-to-end tests) -->
  <exec_depend>rosbag</exec_depend>
  <exec_depend>rospy</exec_depend>
  <exec_depend>python3-numpy</exec_depend>

  <test_depend>gtest</test_depend>
  <test_depend>rosbag</test_depend>
  <test_depend>rospy</test_depend>
  <test_depend>python3-numpy</test_depend>

  <export>
    <nodelet plugin="${prefix}/nodelet_plugins.xml"/>
  </export>
</package>
