// IntensityRange: the sensor's intensity range decided once, values brought into [0, 1].
#include "insmos/intensity.hpp"

#include <cmath>
#include <limits>

#include <gtest/gtest.h>

namespace insmos {
namespace {

PointsXYZI ramp(int n, float top) {
  PointsXYZI p = PointsXYZI::Zero(n, 4);
  for (int i = 0; i < n; ++i) p(i, 3) = top * static_cast<float>(i) / static_cast<float>(n - 1);
  return p;
}

TEST(Intensity, TheSmallestKnownRangeHoldingThe99thPercentile) {
  EXPECT_EQ(intensity_divisor_for(0.0f), 1.0f);
  EXPECT_EQ(intensity_divisor_for(1.0f), 1.0f);
  EXPECT_EQ(intensity_divisor_for(1.01f), 255.0f);
  EXPECT_EQ(intensity_divisor_for(255.0f), 255.0f);
  EXPECT_EQ(intensity_divisor_for(4000.0f), 65535.0f);
  EXPECT_EQ(intensity_divisor_for(3e38f), 65535.0f);
  PointsXYZI p = ramp(101, 100.0f);
  p(5, 3) = std::numeric_limits<float>::quiet_NaN();  // not counted
  ASSERT_TRUE(intensity_p99(p));
  EXPECT_EQ(*intensity_p99(p), 99.0f);  // k = floor(0.99 * 99) = 98 of the 100 finite values
  EXPECT_FALSE(intensity_p99(PointsXYZI(0, 4)));
}

TEST(Intensity, VelodyneValuesAreDividedBy255FromTheFirstScanOn) {
  IntensityRange range;
  PointsXYZI empty(0, 4);
  EXPECT_FALSE(range.normalise(empty));  // nothing to decide on
  EXPECT_FALSE(range.divisor());
  PointsXYZI p = ramp(1000, 255.0f);
  EXPECT_TRUE(range.normalise(p));
  ASSERT_TRUE(range.divisor());
  EXPECT_EQ(*range.divisor(), 255.0f);
  EXPECT_EQ(p(999, 3), 1.0f);
  EXPECT_FLOAT_EQ(p(500, 3), 255.0f * 500.0f / 999.0f / 255.0f);
  PointsXYZI later = ramp(10, 1.0f);  // decided once: a dark scan later is still divided
  EXPECT_FALSE(range.normalise(later));
  EXPECT_FLOAT_EQ(later(9, 3), 1.0f / 255.0f);
}

TEST(Intensity, HostileOutliersNeitherDecideNorEscapeTheRange) {
  IntensityRange range;
  PointsXYZI p = ramp(1000, 1.0f);
  for (int i = 0; i < 5; ++i) p(i, 3) = 3e38f;  // 0.5 % of the points
  p(10, 3) = -5.0f;
  p(11, 3) = std::numeric_limits<float>::infinity();
  EXPECT_TRUE(range.normalise(p));
  EXPECT_EQ(*range.divisor(), 1.0f);
  EXPECT_EQ(p(0, 3), 1.0f);
  EXPECT_EQ(p(10, 3), 0.0f);
  EXPECT_TRUE(std::isinf(p(11, 3)));  // the point is invalid anyway (ScanWindow)
}

TEST(Intensity, WithoutAutoRangeValuesAreOnlyClamped) {
  IntensityRange range(IntensityConfig{false});
  ASSERT_TRUE(range.divisor());
  PointsXYZI p = ramp(11, 255.0f);
  EXPECT_FALSE(range.normalise(p));
  EXPECT_EQ(p(10, 3), 1.0f);
  EXPECT_EQ(p(0, 3), 0.0f);
}

}  // namespace
}  // namespace insmos
