#include "cloud_conversion.hpp"
#include "cloud_fixtures.hpp"

#include <cmath>
#include <cstring>
#include <limits>
#include <string>
#include <vector>

#include <gtest/gtest.h>
#include <sensor_msgs/PointField.h>

namespace insmos::ros1 {
namespace {

using sensor_msgs::PointField;
using test::FieldSpec;
using test::make_cloud;

const std::vector<FieldSpec> kXYZI = {{"x", 0, PointField::FLOAT32}, {"y", 4, PointField::FLOAT32},
                                      {"z", 8, PointField::FLOAT32}, {"intensity", 12, PointField::FLOAT32}};

void expect_points(const PointsXYZI& points, std::size_t n, bool with_intensity, float scale = 1) {
  ASSERT_EQ(points.rows(), static_cast<Eigen::Index>(n));
  for (std::size_t k = 0; k < n; ++k) {
    const auto r = static_cast<Eigen::Index>(k);
    EXPECT_FLOAT_EQ(points(r, 0), float(k)) << k;
    EXPECT_FLOAT_EQ(points(r, 1), float(10 + k)) << k;
    EXPECT_FLOAT_EQ(points(r, 2), -float(k)) << k;
    EXPECT_FLOAT_EQ(points(r, 3), with_intensity ? float(100 + k) * scale : 0.0f) << k;
  }
}

TEST(CloudConversion, PackedXYZIIsCopied) {
  const auto cloud = make_cloud(kXYZI, 16, 7);
  const ConvertedCloud out = to_points(cloud, {"intensity", 1.0f});
  EXPECT_TRUE(out.has_intensity);
  expect_points(out.points, 7, true);
}

TEST(CloudConversion, IntensityScaleAppliesOnEveryPath) {
  expect_points(to_points(make_cloud(kXYZI, 16, 5), {"intensity", 0.5f}).points, 5, true, 0.5f);
  expect_points(to_points(make_cloud(kXYZI, 20, 5), {"intensity", 0.5f}).points, 5, true, 0.5f);
}

TEST(CloudConversion, Float64PaddedOrganisedCloud) {
  // Ouster-like: float64 coordinates, uint16 reflectivity, padding between points and rows.
  const std::vector<FieldSpec> fields = {{"t", 0, PointField::UINT32},
                                         {"x", 8, PointField::FLOAT64},
                                         {"y", 16, PointField::FLOAT64},
                                         {"z", 24, PointField::FLOAT64},
                                         {"reflectivity", 34, PointField::UINT16}};
  const auto cloud = make_cloud(fields, 48, 4, 3, 8);
  const ConvertedCloud out = to_points(cloud, {"reflectivity", 1.0f});
  EXPECT_TRUE(out.has_intensity);
  expect_points(out.points, 12, true);
}

TEST(CloudConversion, EveryNumericIntensityType) {
  for (std::uint8_t type : {PointField::INT8, PointField::UINT8, PointField::INT16, PointField::UINT16,
                            PointField::INT32, PointField::UINT32, PointField::FLOAT32, PointField::FLOAT64}) {
    const std::vector<FieldSpec> fields = {{"x", 0, PointField::FLOAT32}, {"y", 4, PointField::FLOAT32},
                                           {"z", 8, PointField::FLOAT32}, {"remission", 16, type}};
    const ConvertedCloud out = to_points(make_cloud(fields, 24, 20), {"remission", 1.0f});
    expect_points(out.points, 20, true);
  }
}

TEST(CloudConversion, MissingIntensityIsZero) {
  const std::vector<FieldSpec> xyz = {{"x", 0, PointField::FLOAT32}, {"y", 4, PointField::FLOAT32},
                                      {"z", 8, PointField::FLOAT32}};
  ConvertedCloud out = to_points(make_cloud(xyz, 16, 6), {"intensity", 1.0f});
  EXPECT_FALSE(out.has_intensity);
  expect_points(out.points, 6, false);
  // An empty field name reads no intensity even where there is one.
  out = to_points(make_cloud(kXYZI, 16, 6), {"", 1.0f});
  EXPECT_FALSE(out.has_intensity);
  expect_points(out.points, 6, false);
}

TEST(CloudConversion, NonFinitePointsArePassedOn) {
  auto cloud = make_cloud(kXYZI, 16, 3);
  const float nan = std::numeric_limits<float>::quiet_NaN(), inf = std::numeric_limits<float>::infinity();
  std::memcpy(cloud.data.data() + 16 + 0, &nan, 4);
  std::memcpy(cloud.data.data() + 32 + 8, &inf, 4);
  const PointsXYZI points = to_points(cloud, {}).points;
  ASSERT_EQ(points.rows(), 3);
  EXPECT_TRUE(std::isnan(points(1, 0)));
  EXPECT_TRUE(std::isinf(points(2, 2)));
}

TEST(CloudConversion, EmptyCloudIsAnswered) {
  sensor_msgs::PointCloud2 cloud;  // no fields at all
  EXPECT_EQ(to_points(cloud, {}).points.rows(), 0);
  EXPECT_EQ(to_points(make_cloud(kXYZI, 16, 0), {}).points.rows(), 0);
}

void expect_malformed(const sensor_msgs::PointCloud2& cloud, const std::string& words) {
  try {
    to_points(cloud, {});
    ADD_FAILURE() << "accepted a malformed cloud (" << words << ")";
  } catch (const MalformedCloud& e) {
    EXPECT_NE(std::string(e.what()).find(words), std::string::npos) << e.what();
  }
}

TEST(CloudConversion, MalformedCloudsAreRejectedWithTheReason) {
  auto big_endian = make_cloud(kXYZI, 16, 3);
  big_endian.is_bigendian = true;
  expect_malformed(big_endian, "big-endian");

  expect_malformed(make_cloud({{"x", 0, PointField::FLOAT32}, {"y", 4, PointField::FLOAT32}}, 12, 3),
                   "no field 'z'");
  expect_malformed(make_cloud({{"x", 0, PointField::INT16}, {"y", 4, PointField::FLOAT32},
                               {"z", 8, PointField::FLOAT32}}, 12, 3),
                   "float32 or float64");
  expect_malformed(make_cloud({{"x", 0, PointField::FLOAT32}, {"y", 4, PointField::FLOAT32},
                               {"z", 10, PointField::FLOAT32}}, 12, 3),
                   "beyond point_step");

  auto short_data = make_cloud(kXYZI, 16, 3);
  short_data.data.resize(40);
  expect_malformed(short_data, "data has 40 bytes");

  auto bad_row_step = make_cloud(kXYZI, 16, 3);
  bad_row_step.row_step = 20;
  expect_malformed(bad_row_step, "row_step");

  auto bad_type = make_cloud(kXYZI, 16, 3);
  bad_type.fields[3].datatype = 42;
  try {
    to_points(bad_type, {"intensity", 1.0f});
    ADD_FAILURE() << "accepted an unknown datatype";
  } catch (const MalformedCloud& e) {
    EXPECT_NE(std::string(e.what()).find("unknown datatype"), std::string::npos) << e.what();
  }
}

// Issue 18: a header claiming 2^40 points over 16 bytes of data was a std::bad_alloc (to_points
// allocated the points before checking the data), which took the whole nodelet manager down.
TEST(CloudConversion, HeaderClaimingFarMorePointsThanItsDataIsMalformed) {
  auto huge = make_cloud(kXYZI, 16, 1);
  huge.width = 1u << 20;
  huge.height = 1u << 20;
  huge.row_step = huge.width * 16u;
  expect_malformed(huge, "data has 16 bytes");
  // The largest claims a header can make, on both layouts (packed and generic).
  huge.width = huge.height = huge.row_step = 0xFFFFFFFFu;
  huge.point_step = 1;
  expect_malformed(huge, "data has 16 bytes");
  huge.point_step = 0xFFFFFFFFu;
  expect_malformed(huge, "row_step");
}

TEST(CloudConversion, Float64BeyondFloatBecomesInfinite) {
  const std::vector<FieldSpec> fields = {{"x", 0, PointField::FLOAT64}, {"y", 8, PointField::FLOAT64},
                                         {"z", 16, PointField::FLOAT64}, {"intensity", 24, PointField::FLOAT64}};
  auto cloud = make_cloud(fields, 32, 2);
  const double big = 1e300;
  std::memcpy(cloud.data.data(), &big, 8);           // x of point 0
  const double small = -1e300;
  std::memcpy(cloud.data.data() + 32 + 24, &small, 8);  // intensity of point 1
  const ConvertedCloud c = to_points(cloud, {"intensity", 1.0f});
  EXPECT_EQ(c.points(0, 0), std::numeric_limits<float>::infinity());
  EXPECT_EQ(c.points(1, 3), -std::numeric_limits<float>::infinity());
  EXPECT_FLOAT_EQ(c.points(1, 0), 1.0f);
}

TEST(CloudConversion, IntensitiesOutsideTheRangeAreClampedAndCounted) {
  PointsXYZI points(6, 4);
  points.setZero();
  const float nan = std::numeric_limits<float>::quiet_NaN();
  const float values[] = {0.5f, 1e6f, 3e38f, -2.0f, nan, 1.0f};
  for (int k = 0; k < 6; ++k) points(k, 3) = values[k];
  EXPECT_EQ(clamp_intensities(points, IntensityLimits{}), 4u);  // [0, 65535]: 1e6, 3e38, -2, NaN
  EXPECT_EQ(points(1, 3), 65535.0f);
  EXPECT_EQ(points(2, 3), 65535.0f);
  EXPECT_EQ(points(4, 3), 0.0f);
  EXPECT_EQ(points(3, 3), 0.0f);
  EXPECT_EQ(clamp_intensities(points, IntensityLimits{0.0f, 1.0f}), 2u);  // the two 65535s
  const float expected[] = {0.5f, 1.0f, 1.0f, 0.0f, 0.0f, 1.0f};
  for (int k = 0; k < 6; ++k) EXPECT_EQ(points(k, 3), expected[k]) << k;
  EXPECT_EQ(clamp_intensities(points, IntensityLimits{0.0f, 1.0f}), 0u);  // nothing left to clamp
  EXPECT_EQ(clamp_intensities(points, IntensityLimits{0.75f, 2.0f}), 3u);
  EXPECT_EQ(points(0, 3), 0.75f);
}

TEST(CloudConversion, SelectPointsKeepsTheInputLayout) {
  const std::vector<FieldSpec> fields = {{"x", 0, PointField::FLOAT64}, {"y", 8, PointField::FLOAT64},
                                         {"z", 16, PointField::FLOAT64}, {"ring", 24, PointField::UINT16}};
  const auto cloud = make_cloud(fields, 32, 3, 2, 4);  // organised, padded rows
  const std::vector<std::uint8_t> moving = {0, 1, 0, 0, 1, 1};
  const auto moved = select_points(cloud, moving, true);
  const auto stayed = select_points(cloud, moving, false);
  EXPECT_EQ(moved.header.frame_id, "lidar");
  EXPECT_EQ(moved.header.stamp, cloud.header.stamp);
  EXPECT_EQ(moved.fields, cloud.fields);
  EXPECT_EQ(moved.height, 1u);
  EXPECT_EQ(moved.width, 3u);
  EXPECT_EQ(stayed.width, 3u);
  EXPECT_EQ(moved.row_step, 3u * 32u);
  EXPECT_EQ(moved.data.size(), 3u * 32u);
  const PointsXYZI m = to_points(moved, {}).points, s = to_points(stayed, {}).points;
  EXPECT_FLOAT_EQ(m(0, 0), 1);
  EXPECT_FLOAT_EQ(m(1, 0), 4);
  EXPECT_FLOAT_EQ(m(2, 0), 5);
  EXPECT_FLOAT_EQ(s(0, 0), 0);
  EXPECT_FLOAT_EQ(s(1, 0), 2);
  EXPECT_FLOAT_EQ(s(2, 1), 13);
}

TEST(CloudConversion, LabeledCloudFields) {
  const auto cloud = make_cloud(kXYZI, 16, 2, 2);
  const PointsXYZI points = to_points(cloud, {}).points;
  SegmentationResult result;
  result.moving = {0, 1, 1, 0};
  result.probability = {0.1f, 0.9f, 0.8f, 0.2f};
  result.instance = {0, 2, 1, 0};
  const auto out = labeled_cloud(cloud.header, cloud.width, cloud.height, points, result);
  EXPECT_EQ(out.header.frame_id, "lidar");
  EXPECT_EQ(out.width, 2u);
  EXPECT_EQ(out.height, 2u);
  EXPECT_EQ(out.row_step, 2 * out.point_step);
  EXPECT_TRUE(out.is_dense);
  std::vector<std::string> names;
  for (const auto& f : out.fields) names.push_back(f.name);
  EXPECT_EQ(names, (std::vector<std::string>{"x", "y", "z", "intensity", "moving_prob", "instance", "label"}));
  // Readable by the input conversion, and every field at its place.
  expect_points(to_points(out, {"intensity", 1.0f}).points, 4, true);
  for (std::size_t k = 0; k < 4; ++k) {
    const std::uint8_t* p = out.data.data() + k * out.point_step;
    float prob;
    std::int32_t instance;
    std::memcpy(&prob, p + out.fields[4].offset, 4);
    std::memcpy(&instance, p + out.fields[5].offset, 4);
    EXPECT_FLOAT_EQ(prob, result.probability[k]);
    EXPECT_EQ(instance, result.instance[k]);
    EXPECT_EQ(p[out.fields[6].offset], result.moving[k] ? kLabelMoving : kLabelStatic);
  }
  EXPECT_EQ(out.fields[4].datatype, PointField::FLOAT32);
  EXPECT_EQ(out.fields[5].datatype, PointField::INT32);
  EXPECT_EQ(out.fields[6].datatype, PointField::UINT8);
}

}  // namespace
}  // namespace insmos::ros1
