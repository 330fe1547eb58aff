<?xml version="1.0"?>
<!-- Makes this folder a ROS 1 package (pnpgap_ros) for roslaunch without a catkin workspace:
     export ROS_PACKAGE_PATH=<this folder>:$ROS_PACKAGE_PATH -->
<package format="2">
  <name>pnpgap_ros</name>
  <version>0.1.0</version>
  <description>pnpgap loop-closure node: PointCloud2 and odometry in, loop closures out.</description>
  <maintainer email="pnpgap@example.invalid">pnpgap</maintainer>
  <license>MIT</license>
  <exec_depend>rospy</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>nav_msgs</exec_depend>
  <exec_depend>geometry_msgs</exec_depend>
  <exec_depend>visualization_msgs</exec_depend>
  <exec_depend>std_srvs</exec_depend>
</package>
