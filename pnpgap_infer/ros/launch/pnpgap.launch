<!-- pnpgap loop-closure node (ROS 1). The node is a Python module of the pnpgap package, so it
     runs without a catkin workspace:
       roslaunch pnpgap_infer/ros/launch/pnpgap.launch db:=/maps/farm points:=/os_cloud_node/points odom:=/odom
     python: the interpreter that has pnpgap installed (e.g. the venv's bin/python). -->
<launch>
  <arg name="db" />
  <arg name="model" default="" />
  <arg name="points" default="/points" />
  <arg name="odom" default="/odom" />
  <arg name="exclude_recent" default="30" />
  <arg name="map_frame" default="odom" />
  <arg name="python" default="python3" />
  <node name="pnpgap" pkg="rosbash" type="rosrun" output="screen"
        launch-prefix="$(arg python) -m pnpgap_infer.ros.ros1_node" args="">
    <param name="db" value="$(arg db)" />
    <param name="model" value="$(arg model)" />
    <param name="exclude_recent" value="$(arg exclude_recent)" />
    <param name="map_frame" value="$(arg map_frame)" />
    <remap from="points" to="$(arg points)" />
    <remap from="odom" to="$(arg odom)" />
  </node>
</launch>
