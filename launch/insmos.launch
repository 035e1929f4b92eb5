<?xml version="1.0"?>
<!-- InsMOS moving-object segmentation (docs/ROS.md).

  In a nodelet manager (started here, or an existing one with external_manager:=true):
    roslaunch insmos insmos.launch points:=/velodyne_points
  As a process of its own (insmos_node):
    roslaunch insmos insmos.launch points:=/velodyne_points standalone:=true

  Outputs are private topics of the nodelet: /<name>/moving_points, static_points,
  labeled_points, boxes, moving_boxes, static_boxes, markers; and /diagnostics.
-->
<launch>
  <arg name="points" default="points" doc="input sensor_msgs/PointCloud2 topic"/>
  <arg name="odom_frame" default="odom" doc="fixed frame; tf odom_frame -> cloud frame is waited for"/>
  <arg name="model" default="" doc="model .json (empty: the package's models/default.json)"/>
  <arg name="params" default="$(find insmos)/config/insmos.yaml" doc="parameter file (config/insmos.yaml)"/>
  <arg name="name" default="insmos" doc="nodelet (or node) name: the namespace of its ~parameters and ~topics"/>
  <arg name="manager" default="insmos_manager" doc="nodelet manager to load into"/>
  <arg name="external_manager" default="false" doc="true: load into an already running manager named $(arg manager)"/>
  <arg name="standalone" default="false" doc="true: run insmos_node instead of a manager and the nodelet"/>
  <arg name="manager_threads" default="4" doc="worker threads of the manager started here"/>

  <node if="$(eval not standalone and not external_manager)" pkg="nodelet" type="nodelet"
        name="$(arg manager)" args="manager" output="screen">
    <param name="num_worker_threads" value="$(arg manager_threads)"/>
  </node>

  <!-- One node element for both ways, so the parameters and remappings are written once. -->
  <node pkg="$(eval 'insmos' if standalone else 'nodelet')"
        type="$(eval 'insmos_node' if standalone else 'nodelet')"
        args="$(eval '' if standalone else 'load insmos/InsMOSNodelet ' + manager)"
        name="$(arg name)" output="screen" required="true">
    <rosparam command="load" file="$(arg params)"/>
    <param if="$(eval model != '')" name="model" value="$(arg model)"/>
    <param name="odom_frame" value="$(arg odom_frame)"/>
    <remap from="points" to="$(arg points)"/>
  </node>
</launch>
