// De-skewing a LiDAR sweep: every point into the sensor frame at the scan's stamp. ROS-free.
//
// A spinning LiDAR takes its points over a whole sweep (0.1 s at 10 Hz) while the sensor moves:
// at 20 m/s the points at the sweep's start and end are 2 m apart in the world even for a static
// wall, and the window's alignment (one pose per scan) then sees the wall "move". With each
// point's time t (seconds relative to the stamp) and the sensor's pose at a few times of the
// sweep (SweepMotion), a point p seen at time t is moved to pose(0)^-1 * pose(t) * p. Between two
// known poses the motion is taken as constant: rotation by slerp, translation linearly, which is
// exact for a sensor that moves and turns at constant rates (and within millimetres for a car
// turning through a 0.1 s sweep).
#pragma once

#include <cstddef>
#include <optional>
#include <vector>

#include <Eigen/Geometry>

#include "insmos/types.hpp"

namespace insmos {

struct DeskewConfig {
  /// A point time further than this from the stamp (s) is not of this sweep (a corrupt field, or
  /// absolute times taken for relative ones): the point is left as it is and counted. Sweeps
  /// last 0.05-0.2 s; one second leaves room for slow (1 Hz) sensors.
  double max_time_offset = 1.0;
};

/// The sensor pose in a fixed frame at `time` (s, relative to the scan's stamp).
struct PoseAtTime {
  double time = 0;
  Eigen::Isometry3d pose = Eigen::Isometry3d::Identity();
};

/// The sensor's motion over one sweep: known poses at increasing times, constant velocity between
/// neighbours. Before the first and after the last known time the pose is held at the end (the
/// motion beyond is not known, and extrapolating a bad pose would throw points far away).
class SweepMotion {
 public:
  /// tf2 accepts quaternions up to 1 % off unit length, i.e. R^T R up to ~2 % off I.
  static constexpr double kRotationTolerance = 0.03;

  /// Throws std::invalid_argument naming the fault: no pose, a non-finite time or pose, times
  /// not strictly increasing, or a rotation that is not one (|R^T R - I| > kRotationTolerance,
  /// or a reflection). Rotations within the tolerance are made exact (normalised quaternions).
  explicit SweepMotion(std::vector<PoseAtTime> poses);

  Eigen::Isometry3d pose_at(double time) const;
  double first_time() const { return poses_.front().time; }
  double last_time() const { return poses_.back().time; }

 private:
  std::vector<PoseAtTime> poses_;
  std::vector<Eigen::Quaterniond> rotations_;  // of poses_, for slerp
};

/// The earliest and latest usable point times (finite, within max_time_offset of the stamp):
/// the times at which a front end must know the sensor's pose. nullopt when none is usable.
struct TimeSpan {
  double first = 0, last = 0;
  std::size_t usable = 0;  // points with a usable time
};
std::optional<TimeSpan> usable_time_span(const std::vector<double>& times, const DeskewConfig& config = {});

struct DeskewStats {
  std::size_t moved = 0;           // points moved to the stamp's frame
  std::size_t without_time = 0;    // non-finite time, or beyond max_time_offset: left as they are
  std::size_t outside_motion = 0;  // time outside [first_time, last_time]: moved with the end's pose
  std::size_t invalid_points = 0;  // non-finite coordinates: left as they are (the core answers them static)
};

/// Moves every point (columns 0-2; the intensity stays) from the sensor frame at its time to the
/// sensor frame at time 0, the stamp. `times` has one entry per point (s, relative to the stamp).
/// The corrections are computed every 0.1 ms of the sweep and blended linearly in between (far
/// below a millimetre off the exact motion). Never makes a finite point non-finite. Throws
/// std::invalid_argument when the sizes differ.
DeskewStats deskew(PointsXYZI& points, const std::vector<double>& times, const SweepMotion& motion,
                   const DeskewConfig& config = {});

}  // namespace insmos
