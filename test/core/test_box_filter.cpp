// The per-class publication filter of boxes (box_filter.hpp): at or above a class's minimum a
// box is answered, below it is not, each class on its own; the ranges name the ROS parameter.
#include "insmos/box_filter.hpp"

#include <cmath>
#include <stdexcept>
#include <string>

#include <gtest/gtest.h>

namespace insmos {
namespace {

Box box_of(ObjectClass cls, double score) {
  Box b;
  b.cls = cls;
  b.score = score;
  b.size = {1, 1, 1};
  return b;
}

TEST(BoxFilter, AtOrAboveTheClassMinimumIsPublishedBelowIsNot) {
  const MinBoxScore m = {0.3, 0.5, 0.7};
  EXPECT_TRUE(published(box_of(ObjectClass::kCar, 0.3), m));  // at: published
  EXPECT_TRUE(published(box_of(ObjectClass::kCar, 0.31), m));
  EXPECT_FALSE(published(box_of(ObjectClass::kCar, std::nextafter(0.3, 0.0)), m));
  // Each class its own threshold: 0.6 passes for a pedestrian, not for a cyclist.
  EXPECT_TRUE(published(box_of(ObjectClass::kPedestrian, 0.6), m));
  EXPECT_FALSE(published(box_of(ObjectClass::kCyclist, 0.6), m));
  EXPECT_TRUE(published(box_of(ObjectClass::kCyclist, 0.7), m));
  EXPECT_FALSE(published(box_of(ObjectClass::kPedestrian, 0.49), m));
  // 0 answers every box.
  EXPECT_TRUE(published(box_of(ObjectClass::kCyclist, 0.0), MinBoxScore{}));
}

TEST(BoxFilter, OverridesAndRanges) {
  MinBoxScoreOverrides o;
  o[1] = 0.45;
  const MinBoxScore m = apply_min_box_score(o, {0.2, 0.3, 0.4});
  EXPECT_DOUBLE_EQ(m[0], 0.2);
  EXPECT_DOUBLE_EQ(m[1], 0.45);
  EXPECT_DOUBLE_EQ(m[2], 0.4);
  EXPECT_EQ(min_box_score_parameter(ObjectClass::kPedestrian), "min_box_score_pedestrian");
  o[2] = 1.5;
  try {
    apply_min_box_score(o, {});
    FAIL() << "1.5 accepted";
  } catch (const std::invalid_argument& e) {
    EXPECT_EQ(std::string(e.what()).rfind("min_box_score_cyclist: expected a value in [0, 1], got 1.5", 0), 0u)
        << e.what();
  }
  EXPECT_THROW(validate_min_box_score({NAN, 0, 0}), std::invalid_argument);
  EXPECT_THROW(validate_min_box_score({0, -0.1, 0}), std::invalid_argument);
  EXPECT_NO_THROW(validate_min_box_score({0, 1, 0.5}));
}

}  // namespace
}  // namespace insmos
