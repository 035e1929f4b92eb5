// sensor_msgs/PointCloud2 <-> the core's PointsXYZI and the labelled output clouds.
//
// Input: any field layout with float32 or float64 x, y, z; organised (height > 1) or not; any
// point_step and row_step (padding between points and rows is skipped); little-endian only.
// The intensity comes from a named field of any numeric type, times a scale; a cloud without
// that field gets intensity 0. NaN/Inf coordinates are passed on as they are (the core answers
// such points static).
#pragma once

#include <cstdint>
#include <stdexcept>
#include <string>
#include <vector>

#include <sensor_msgs/PointCloud2.h>

#include "insmos/kitti_io.hpp"
#include "insmos/segmenter.hpp"

namespace insmos::ros1 {

/// A cloud whose layout cannot be read (missing x/y/z, field beyond point_step, too little data,
/// big-endian, ...). The message says what is wrong.
class MalformedCloud : public std::runtime_error {
 public:
  using std::runtime_error::runtime_error;
};

struct IntensitySource {
  std::string field = "intensity";  // "" = do not read any field
  float scale = 1.0f;
};

struct ConvertedCloud {
  PointsXYZI points;            // width * height rows, in the cloud's row-major point order
  bool has_intensity = false;   // the intensity field was found
};

/// Throws MalformedCloud (before allocating anything for the points). Values beyond float's
/// range become +-inf.
ConvertedCloud to_points(const sensor_msgs::PointCloud2& cloud, const IntensitySource& intensity);

// Reading single fields, shared by to_points and read_point_times (point_times.hpp).
/// Bytes of a PointField datatype; 0 for an unknown one.
std::size_t datatype_size(std::uint8_t datatype);
/// The little-endian value at `p` (any alignment) of a known datatype, as a double.
double read_number(const std::uint8_t* p, std::uint8_t datatype);
/// Throws MalformedCloud unless width x height points of point_step bytes fit in the data
/// (row_step, big-endian and point_step 0 are checked too).
void check_extent(const sensor_msgs::PointCloud2& cloud);
/// The first byte of point `index` (row-major); check_extent first.
const std::uint8_t* point_ptr(const sensor_msgs::PointCloud2& cloud, std::size_t index);

/// The intensities the node hands to the core (after the scale). The core brings 0-1, 0-255 and
/// 0-65535 sensors into the model's [0, 1] itself (insmos/intensity.hpp); values far beyond
/// (1e6 ... 3e38) overflowed the network (NaN boxes) and slowed it down.
struct IntensityLimits {
  float min = 0.0f;
  float max = 65535.0f;
};

/// Clamps every intensity (column 3) into `range` (NaN -> range.min); returns how many changed.
std::size_t clamp_intensities(PointsXYZI& points, const IntensityLimits& range);

/// The points of `cloud` whose `moving` flag equals `want_moving`, with the input's fields and
/// header, as one row (height 1). `moving` has one entry per point (width * height).
sensor_msgs::PointCloud2 select_points(const sensor_msgs::PointCloud2& cloud,
                                       const std::vector<std::uint8_t>& moving, bool want_moving);

/// Label values of the `label` field of ~labeled_points.
constexpr std::uint8_t kLabelStatic = 0;
constexpr std::uint8_t kLabelMoving = 1;

/// Every input point with fields x, y, z, intensity (float32; the converted values),
/// moving_prob (float32), instance (int32: 1 + index into the scan's boxes, 0 = none) and
/// label (uint8: kLabelStatic / kLabelMoving). Keeps the input's header, width and height.
sensor_msgs::PointCloud2 labeled_cloud(const std_msgs::Header& header, std::uint32_t width,
                                       std::uint32_t height, const PointsXYZI& points,
                                       const SegmentationResult& result);

}  // namespace insmos::ros1
