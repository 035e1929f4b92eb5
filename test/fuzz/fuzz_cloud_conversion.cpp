// libFuzzer target: any PointCloud2 header and data through to_points, clamp_intensities,
// read_point_times and deskew (~deskew), select_points and labeled_cloud (what the nodelet does
// with a cloud before and after the core). Allowed outcomes for a bad cloud: MalformedCloud, and
// TimeFieldError for its times. Anything else that escapes (std::bad_alloc, std::length_error,
// ...), a crash, a leak, undefined behaviour, or a finite point the de-skew makes non-finite is a
// finding. The stamp is 1000 s, so that seeds can hold absolute times (timestamp ~ 1000.05).
//
// Input layout (little-endian; corpus/cloud_conversion holds examples, scripts/fuzz_seeds.py
// writes them): u32 width, height, point_step, row_step; u8 is_bigendian, field count (mod 9),
// intensity field choice; f32 intensity scale; per field u8 name id, u32 offset, u8 datatype,
// u32 count; the rest is the data.
#include <cmath>
#include <cstddef>
#include <cstdint>
#include <cstdlib>
#include <cstring>
#include <optional>
#include <string>
#include <vector>

#include "cloud_conversion.hpp"
#include "fuzz_bytes.hpp"
#include "insmos/deskew.hpp"
#include "point_times.hpp"

namespace {

using insmos::fuzz::Bytes;

const char* const kNames[] = {"x", "y", "z", "intensity", "reflectivity", "ring", "", "X", "time", "t", "timestamp"};
constexpr int kNameCount = sizeof kNames / sizeof kNames[0];
const char* const kIntensityFields[] = {"intensity", "", "reflectivity", "x"};

bool read_cloud(Bytes& in, sensor_msgs::PointCloud2& cloud, insmos::ros1::IntensitySource& intensity) {
  std::uint8_t bigendian = 0, n_fields = 0, intensity_choice = 0;
  float scale = 1;
  if (!in.read(cloud.width) || !in.read(cloud.height) || !in.read(cloud.point_step) || !in.read(cloud.row_step) ||
      !in.read(bigendian) || !in.read(n_fields) || !in.read(intensity_choice) || !in.read(scale)) {
    return false;
  }
  cloud.is_bigendian = bigendian & 1;
  intensity.field = kIntensityFields[intensity_choice % 4];
  intensity.scale = std::isfinite(scale) ? scale : 1.0f;  // the parameter reader only gives finite scales
  for (int k = 0; k < n_fields % 9; ++k) {
    sensor_msgs::PointField f;
    std::uint8_t name = 0;
    if (!in.read(name) || !in.read(f.offset) || !in.read(f.datatype) || !in.read(f.count)) return false;
    f.name = kNames[name % kNameCount];
    cloud.fields.push_back(f);
  }
  cloud.data = in.rest();
  cloud.header.frame_id = "lidar";
  cloud.header.stamp = ros::Time(1000, 0);
  return true;
}

void check(bool condition, const char* what) {
  if (!condition) {
    std::fprintf(stderr, "fuzz_cloud_conversion: %s\n", what);
    std::abort();
  }
}

// The times, and the de-skew of `points` with them over a sweep that moves and turns.
void check_times(const sensor_msgs::PointCloud2& cloud, insmos::PointsXYZI points) {
  using namespace insmos;
  ros1::PointTimes times;
  try {
    times = ros1::read_point_times(cloud);
  } catch (const ros1::TimeFieldError&) {
    return;
  } catch (const ros1::MalformedCloud&) {
    return;
  }
  check(times.seconds.size() == static_cast<std::size_t>(points.rows()), "read_point_times answered a different count");
  for (double t : times.seconds) check(!std::isinf(t), "an infinite point time (non-finite ones must be NaN)");
  const std::optional<TimeSpan> span = usable_time_span(times.seconds);
  if (!span) return;
  Eigen::Isometry3d end = Eigen::Isometry3d::Identity();
  end.linear() = Eigen::AngleAxisd(0.3, Eigen::Vector3d::UnitZ()).toRotationMatrix();
  end.translation() << 2.0, -0.5, 0.1;
  std::vector<PoseAtTime> poses = {{span->first, Eigen::Isometry3d::Identity()}};
  if (span->last > span->first) poses.push_back({span->last, end});
  const PointsXYZI before = points;
  const DeskewStats stats = deskew(points, times.seconds, SweepMotion(poses));
  check(stats.moved + stats.without_time + stats.invalid_points == static_cast<std::size_t>(points.rows()),
        "deskew lost count of points");
  for (Eigen::Index k = 0; k < points.rows(); ++k) {
    if (before.row(k).head<3>().allFinite()) check(points.row(k).head<3>().allFinite(), "deskew made a point non-finite");
  }
}

}  // namespace

extern "C" int LLVMFuzzerTestOneInput(const std::uint8_t* data, std::size_t size) {
  using namespace insmos::ros1;
  Bytes in(data, size);
  sensor_msgs::PointCloud2 cloud;
  IntensitySource intensity;
  if (!read_cloud(in, cloud, intensity)) return 0;

  ConvertedCloud converted;
  try {
    converted = to_points(cloud, intensity);
  } catch (const MalformedCloud&) {
    return 0;
  }
  const std::size_t n = std::size_t(cloud.width) * cloud.height;
  check(converted.points.rows() == static_cast<Eigen::Index>(n), "to_points answered a different point count");

  const IntensityLimits range{0.0f, 1.0f};
  clamp_intensities(converted.points, range);
  for (Eigen::Index k = 0; k < converted.points.rows(); ++k) {
    const float v = converted.points(k, 3);
    check(v >= range.min && v <= range.max, "an intensity left outside the range");
  }

  check_times(cloud, converted.points);

  std::vector<std::uint8_t> moving(n);
  for (std::size_t k = 0; k < n; ++k) moving[k] = cloud.data[k % cloud.data.size()] & 1;
  const auto moving_cloud = select_points(cloud, moving, true);
  const auto static_cloud = select_points(cloud, moving, false);
  check(std::size_t(moving_cloud.width) + static_cloud.width == n, "select_points lost points");

  insmos::SegmentationResult result;
  result.moving = moving;
  result.probability.assign(n, 0.5f);
  result.instance.assign(n, 0);
  const auto labeled = labeled_cloud(cloud.header, cloud.width, cloud.height, converted.points, result);
  check(labeled.data.size() == n * labeled.point_step, "labeled_cloud has the wrong size");
  return 0;
}
