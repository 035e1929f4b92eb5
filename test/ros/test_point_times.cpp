// read_point_times: the Velodyne, Ouster and Hesai conventions, relative and absolute seconds,
// unsupported datatypes, non-finite values, a missing field.
#include "point_times.hpp"

#include <cmath>
#include <limits>
#include <string>
#include <vector>

#include <gtest/gtest.h>

#include "cloud_conversion.hpp"
#include "cloud_fixtures.hpp"

namespace insmos::ros1 {
namespace {

using sensor_msgs::PointField;
using test::FieldSpec;
using test::make_cloud;
using test::put_field;

constexpr double kNaN = std::numeric_limits<double>::quiet_NaN();
constexpr std::uint32_t kN = 50;

// x, y, z, intensity (float32) and a time field `name` of `datatype` at offset 16.
sensor_msgs::PointCloud2 cloud_with_time(const std::string& name, std::uint8_t datatype, double stamp = 1000.25,
                                         std::uint32_t width = kN, std::uint32_t height = 1) {
  auto cloud = make_cloud({{"x", 0, PointField::FLOAT32}, {"y", 4, PointField::FLOAT32}, {"z", 8, PointField::FLOAT32},
                           {"intensity", 12, PointField::FLOAT32}, {name, 16, datatype}},
                          24, width, height, 4);
  cloud.header.stamp.fromSec(stamp);
  return cloud;
}

// The sweep of a 10 Hz sensor: point k at start + k * 0.1 / (n - 1) s (relative to the stamp).
double sweep_time(std::size_t k, std::size_t n, double start) { return start + 0.1 * double(k) / double(n - 1); }

DeskewSkip reason_of(const sensor_msgs::PointCloud2& cloud, std::string* message = nullptr) {
  try {
    read_point_times(cloud);
  } catch (const TimeFieldError& e) {
    if (message) *message = e.what();
    return e.reason;
  }
  ADD_FAILURE() << "no TimeFieldError";
  return DeskewSkip::kCount;
}

TEST(PointTimes, VelodyneFloatSecondsRelativeToTheStamp) {
  for (std::uint8_t datatype : {PointField::FLOAT32, PointField::FLOAT64}) {
    auto cloud = cloud_with_time("time", datatype);
    for (std::size_t k = 0; k < kN; ++k) put_field(cloud, k, "time", sweep_time(k, kN, -0.1));  // stamped at the end
    const PointTimes times = read_point_times(cloud);
    EXPECT_EQ(times.field, "time");
    EXPECT_STREQ(times.sensor, "Velodyne");
    EXPECT_FALSE(times.absolute);
    ASSERT_EQ(times.seconds.size(), kN);
    for (std::size_t k = 0; k < kN; ++k) EXPECT_NEAR(times.seconds[k], sweep_time(k, kN, -0.1), 1e-8) << k;
  }
}

TEST(PointTimes, OusterNanosecondsRelativeToTheStamp) {
  auto cloud = cloud_with_time("t", PointField::UINT32);
  for (std::size_t k = 0; k < kN; ++k) put_field(cloud, k, "t", 2'000'000.0 * double(k));  // 2 ms apart
  const PointTimes times = read_point_times(cloud);
  EXPECT_EQ(times.field, "t");
  EXPECT_STREQ(times.sensor, "Ouster");
  EXPECT_FALSE(times.absolute);
  for (std::size_t k = 0; k < kN; ++k) EXPECT_DOUBLE_EQ(times.seconds[k], 0.002 * double(k)) << k;
}

TEST(PointTimes, HesaiAbsoluteSecondsHaveTheStampSubtracted) {
  const double stamp = 1734443000.125;  // epoch seconds, as a live driver stamps them
  auto cloud = cloud_with_time("timestamp", PointField::FLOAT64, stamp);
  for (std::size_t k = 0; k < kN; ++k) put_field(cloud, k, "timestamp", stamp + sweep_time(k, kN, -0.05));
  const PointTimes times = read_point_times(cloud);
  EXPECT_EQ(times.field, "timestamp");
  EXPECT_STREQ(times.sensor, "Hesai");
  EXPECT_TRUE(times.absolute);
  // double resolves 1.7e9 s to 2.4e-7 s.
  for (std::size_t k = 0; k < kN; ++k) EXPECT_NEAR(times.seconds[k], sweep_time(k, kN, -0.05), 1e-6) << k;

  // Under sim time a bag's stamps may be small (kitti_to_bag starts at 1000 s): still absolute.
  auto sim = cloud_with_time("timestamp", PointField::FLOAT64, 1000.25);
  for (std::size_t k = 0; k < kN; ++k) put_field(sim, k, "timestamp", 1000.25 + sweep_time(k, kN, 0.0));
  EXPECT_TRUE(read_point_times(sim).absolute);
  EXPECT_NEAR(read_point_times(sim).seconds.back(), 0.1, 1e-9);
}

TEST(PointTimes, RelativeTimesInAnAbsoluteConventionAreTakenAsRelative) {
  auto cloud = cloud_with_time("timestamp", PointField::FLOAT64);
  for (std::size_t k = 0; k < kN; ++k) put_field(cloud, k, "timestamp", sweep_time(k, kN, 0.0));
  const PointTimes times = read_point_times(cloud);
  EXPECT_FALSE(times.absolute);
  EXPECT_DOUBLE_EQ(times.seconds.back(), 0.1);
}

TEST(PointTimes, AbsoluteTimesInFloat32AreRejected) {
  auto cloud = cloud_with_time("time", PointField::FLOAT32, 1734443000.125);
  for (std::size_t k = 0; k < kN; ++k) put_field(cloud, k, "time", 1734443000.125);
  std::string message;
  EXPECT_EQ(reason_of(cloud, &message), DeskewSkip::kBadTimeField);
  EXPECT_NE(message.find("float32"), std::string::npos) << message;
}

TEST(PointTimes, UnsupportedDatatypesNameTheFieldAndTheConvention) {
  struct Case {
    const char* field;
    std::uint8_t datatype;
    const char* words;
  };
  const Case cases[] = {
      {"time", PointField::UINT8, "'time' is uint8"},
      {"time", PointField::INT16, "Velodyne convention is float32 or float64"},
      {"time", PointField::UINT32, "'time' is uint32"},
      {"t", PointField::FLOAT32, "Ouster convention is uint32"},
      {"t", PointField::INT32, "'t' is int32"},
      {"timestamp", PointField::INT32, "Hesai convention is float64 or float32"},
      {"time", 0, "datatype 0"},
      {"t", 9, "unknown (datatype 9)"},
  };
  for (const Case& c : cases) {
    std::string message;
    EXPECT_EQ(reason_of(cloud_with_time(c.field, c.datatype), &message), DeskewSkip::kBadTimeField) << c.field;
    EXPECT_NE(message.find(c.words), std::string::npos) << message;
  }
}

TEST(PointTimes, AFieldBeyondPointStepIsBad) {
  auto cloud = make_cloud({{"x", 0, PointField::FLOAT32}, {"y", 4, PointField::FLOAT32}, {"z", 8, PointField::FLOAT32},
                           {"time", 14, PointField::FLOAT32}},
                          16, 4);
  std::string message;
  EXPECT_EQ(reason_of(cloud, &message), DeskewSkip::kBadTimeField);
  EXPECT_NE(message.find("beyond point_step 16"), std::string::npos) << message;
}

TEST(PointTimes, AMissingFieldNamesTheFieldsThereAre) {
  auto cloud = make_cloud({{"x", 0, PointField::FLOAT32}, {"y", 4, PointField::FLOAT32}, {"z", 8, PointField::FLOAT32},
                           {"ring", 12, PointField::UINT16}},
                          16, 4);
  std::string message;
  EXPECT_EQ(reason_of(cloud, &message), DeskewSkip::kNoTimeField);
  EXPECT_NE(message.find("fields: x, y, z, ring"), std::string::npos) << message;
  EXPECT_STREQ(skip_name(DeskewSkip::kNoTimeField), "no_time_field");
  EXPECT_STREQ(skip_name(DeskewSkip::kBadTimeField), "bad_time_field");
  EXPECT_STREQ(skip_name(DeskewSkip::kNoValidTimes), "no_valid_times");
  EXPECT_STREQ(skip_name(DeskewSkip::kTfUnavailable), "tf_unavailable");
}

TEST(PointTimes, NonFiniteValuesBecomeNaNAndDoNotDecideAbsoluteness) {
  const double stamp = 1734443000.125;
  auto cloud = cloud_with_time("timestamp", PointField::FLOAT64, stamp);
  for (std::size_t k = 0; k < kN; ++k) {
    const double bad[] = {kNaN, std::numeric_limits<double>::infinity(), -std::numeric_limits<double>::infinity()};
    put_field(cloud, k, "timestamp", k % 2 ? bad[k % 3] : stamp - 0.01 * double(k) / double(kN));
  }
  const PointTimes times = read_point_times(cloud);
  EXPECT_TRUE(times.absolute);
  for (std::size_t k = 0; k < kN; ++k) {
    if (k % 2) {
      EXPECT_TRUE(std::isnan(times.seconds[k])) << k;
    } else {
      EXPECT_NEAR(times.seconds[k], -0.01 * double(k) / double(kN), 1e-6) << k;
    }
  }
  // Only non-finite values: NaN times, no error (the de-skew then counts no_valid_times).
  auto none = cloud_with_time("time", PointField::FLOAT32);
  for (std::size_t k = 0; k < kN; ++k) put_field(none, k, "time", kNaN);
  const PointTimes nan_times = read_point_times(none);
  EXPECT_FALSE(nan_times.absolute);
  for (double t : nan_times.seconds) EXPECT_TRUE(std::isnan(t));
}

TEST(PointTimes, OrganisedCloudsWithPaddingAndTheFirstConventionFound) {
  // 5 x 4 points, 4 bytes after each row; both `time` and `t`: `time` is read.
  auto cloud = make_cloud({{"x", 0, PointField::FLOAT32}, {"y", 4, PointField::FLOAT32}, {"z", 8, PointField::FLOAT32},
                           {"t", 12, PointField::UINT32}, {"time", 16, PointField::FLOAT32}},
                          20, 5, 4, 4);
  for (std::size_t k = 0; k < 20; ++k) put_field(cloud, k, "time", 0.005 * double(k));
  const PointTimes times = read_point_times(cloud);
  EXPECT_EQ(times.field, "time");
  ASSERT_EQ(times.seconds.size(), 20u);
  for (std::size_t k = 0; k < 20; ++k) EXPECT_NEAR(times.seconds[k], 0.005 * double(k), 1e-8) << k;
}

TEST(PointTimes, EmptyAndTruncatedClouds) {
  auto empty = cloud_with_time("time", PointField::FLOAT32, 1000.25, 0);
  EXPECT_TRUE(read_point_times(empty).seconds.empty());
  auto huge = cloud_with_time("time", PointField::FLOAT32, 1000.25, 4);
  huge.width = 1u << 20;
  huge.height = 1u << 20;  // 2^40 points claimed over 112 bytes
  huge.row_step = huge.point_step << 20;
  EXPECT_THROW(read_point_times(huge), MalformedCloud);
}

}  // namespace
}  // namespace insmos::ros1
