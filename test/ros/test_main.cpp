// The one main() of insmos_ros_tests (catkin_add_gtest links gtest without gtest_main). These
// tests use ROS message types and XmlRpc values only: no ros::init, no master.
#include <gtest/gtest.h>

int main(int argc, char** argv) {
  ::testing::InitGoogleTest(&argc, argv);
  return RUN_ALL_TESTS();
}
