// The one main() of insmos_core_tests (every test/core/*.cpp is linked into it) and of
// insmos_nn_tests (test/nn/*.cpp): the other files define tests only. (catkin_add_gtest links
// gtest without gtest_main.)
#include <gtest/gtest.h>

int main(int argc, char** argv) {
  ::testing::InitGoogleTest(&argc, argv);
  return RUN_ALL_TESTS();
}
