<?xml version="1.0"?>
<!-- Plays a bag (e.g. from `rosrun insmos kitti_to_bag`) through InsMOS on simulated time.

    roslaunch insmos demo.launch bag:=/path/to/seq.bag [rviz:=true] [rate:=0.5] [loop:=true]

  rosbag play publishes /clock itself (its clock option) and plays only the cloud and /tf
  topics, so a bag's own /clock messages do not compete with it. It waits until InsMOS has
  subscribed (the model is loaded) before the first message.
-->
<launch>
  <arg name="bag" doc="bag with sensor_msgs/PointCloud2 (on the points topic) and /tf"/>
  <arg name="points" default="/points" doc="cloud topic in the bag"/>
  <arg name="rate" default="1.0" doc="playback rate (lower it where the machine is slower than the sensor)"/>
  <arg name="loop" default="false" doc="replay the bag forever (each restart resets InsMOS' history)"/>
  <arg name="quit_at_end" default="false" doc="stop everything when the bag ends"/>
  <arg name="rviz" default="false" doc="start rviz with config/insmos.rviz"/>
  <arg name="model" default="" doc="model .json (empty: the package's models/default.json)"/>
  <arg name="params" default="$(find insmos)/config/insmos.yaml"/>
  <arg name="odom_frame" default="odom"/>
  <arg name="standalone" default="false"/>

  <param name="use_sim_time" value="true"/>

  <include file="$(find insmos)/launch/insmos.launch">
    <arg name="points" value="$(arg points)"/>
    <arg name="model" value="$(arg model)"/>
    <arg name="params" value="$(arg params)"/>
    <arg name="odom_frame" value="$(arg odom_frame)"/>
    <arg name="standalone" value="$(arg standalone)"/>
  </include>

  <node pkg="rosbag" type="play" name="player" output="screen" required="$(arg quit_at_end)"
        args="$(eval '--clock --wait-for-subscribers -r %s %s %s --topics %s /tf' % (rate, '-l' if loop else '', bag, points))"/>

  <node if="$(arg rviz)" pkg="rviz" type="rviz" name="rviz" args="-d $(find insmos)/config/insmos.rviz"/>
</launch>
