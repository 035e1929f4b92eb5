// Per-point times of a sensor_msgs/PointCloud2, for de-skewing (~deskew, insmos/deskew.hpp).
//
// Drivers name and type the field differently (docs/ROS.md §1):
//   time       Velodyne (velodyne_pointcloud)  float32 (or float64) s, relative to the stamp
//   t          Ouster (ouster-ros)             uint32 ns, relative to the stamp
//   timestamp  Hesai (HesaiLidar_ROS)          float64 s, absolute (or relative)
// The first of these fields a cloud has is read. Whether seconds are relative or absolute is
// decided from the values: absolute when their median lies nearer the stamp than zero (an
// absolute time then has the stamp subtracted; float32 cannot hold one, ~128 s resolution at
// today's 1.7e9 s). Non-finite values stay NaN: the de-skew leaves those points as they are.
#pragma once

#include <cstdint>
#include <stdexcept>
#include <string>
#include <vector>

#include <sensor_msgs/PointCloud2.h>

namespace insmos::ros1 {

/// Why a scan ran without de-skewing (diagnostics "deskew skipped: <name>").
enum class DeskewSkip {
  kNoTimeField,     // none of the fields time, t, timestamp
  kBadTimeField,    // the time field's datatype is not one its convention uses, or it lies beyond point_step
  kNoValidTimes,    // no finite time within DeskewConfig::max_time_offset of the stamp
  kTfUnavailable,   // no tf odom_frame -> cloud frame at the sweep's first or last point time
  kCount
};
const char* skip_name(DeskewSkip reason);  // "no_time_field", ...

/// A cloud whose times cannot be read; `reason` is kNoTimeField or kBadTimeField, the message
/// names the field and its datatype.
class TimeFieldError : public std::runtime_error {
 public:
  TimeFieldError(DeskewSkip reason, const std::string& what) : std::runtime_error(what), reason(reason) {}
  DeskewSkip reason;
};

struct PointTimes {
  std::string field;             // "time", "t" or "timestamp"
  const char* sensor = "";       // "Velodyne", "Ouster", "Hesai": whose convention the name is
  bool absolute = false;         // the values were absolute times (the stamp has been subtracted)
  std::vector<double> seconds;   // per point (width x height, row-major), relative to header.stamp; NaN if not finite
};

/// Throws TimeFieldError, or MalformedCloud for a layout to_points rejects as well.
PointTimes read_point_times(const sensor_msgs::PointCloud2& cloud);

}  // namespace insmos::ros1
