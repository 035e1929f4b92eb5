// insmos_node: the InsMOS nodelet in a process of its own (no manager). Same parameters, topics
// and remappings as the nodelet: `rosrun insmos insmos_node points:=/velodyne_points _model:=...`.
// The class is linked in, not looked up through pluginlib, so this works without the plugin
// description on ROS_PACKAGE_PATH.
#include <cstdio>
#include <exception>

#include <boost/function.hpp>
#include <boost/make_shared.hpp>
#include <nodelet/loader.h>
#include <ros/ros.h>

#include "insmos_nodelet.hpp"

int main(int argc, char** argv) {
  ros::init(argc, argv, "insmos");
  const boost::function<boost::shared_ptr<nodelet::Nodelet>(const std::string&)> create =
      [](const std::string&) { return boost::make_shared<insmos::ros1::InsMOSNodelet>(); };
  nodelet::Loader loader(create);
  // The nodelet takes the node's name, so its ~parameters and ~topics are the node's own.
  const nodelet::M_string remappings = ros::names::getRemappings();
  const nodelet::V_string nodelet_argv(argv + 1, argv + argc);
  bool loaded = false;
  try {
    loaded = loader.load(ros::this_node::getName(), "insmos/InsMOSNodelet", remappings, nodelet_argv);
  } catch (const std::exception& e) {
    ROS_FATAL("insmos_node: %s", e.what());
  }
  if (!loaded) {
    std::fprintf(stderr, "insmos_node: the nodelet did not start (see the error above)\n");
    return 1;
  }
  ros::spin();
  return 0;
}
