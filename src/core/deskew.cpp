#include "insmos/deskew.hpp"

#include <algorithm>
#include <cmath>
#include <limits>
#include <stdexcept>
#include <string>
#include <utility>

namespace insmos {
namespace {

std::string describe_pose(std::size_t k, double time) {
  return "sweep pose " + std::to_string(k) + " (time " + std::to_string(time) + " s)";
}

bool finite_time(double t, const DeskewConfig& config) {
  return std::isfinite(t) && std::abs(t) <= config.max_time_offset;
}

}  // namespace

SweepMotion::SweepMotion(std::vector<PoseAtTime> poses) : poses_(std::move(poses)) {
  if (poses_.empty()) throw std::invalid_argument("a sweep's motion needs at least one pose");
  for (std::size_t k = 0; k < poses_.size(); ++k) {
    const PoseAtTime& p = poses_[k];
    if (!std::isfinite(p.time)) throw std::invalid_argument(describe_pose(k, p.time) + ": the time is not finite");
    if (k > 0 && !(p.time > poses_[k - 1].time)) {
      throw std::invalid_argument(describe_pose(k, p.time) + ": times must increase strictly");
    }
    if (!p.pose.matrix().allFinite()) throw std::invalid_argument(describe_pose(k, p.time) + ": the pose is not finite");
    const Eigen::Matrix3d r = p.pose.linear();
    const double error = (r.transpose() * r - Eigen::Matrix3d::Identity()).cwiseAbs().maxCoeff();
    if (error > kRotationTolerance || r.determinant() < 0) {
      throw std::invalid_argument(describe_pose(k, p.time) + ": the rotation is not a rotation (R^T R off I by " +
                                  std::to_string(error) + ")");
    }
    rotations_.emplace_back(r);
    rotations_.back().normalize();
    // The inverse of an Isometry3d is its transpose: only right for an exact rotation.
    poses_[k].pose.linear() = rotations_.back().toRotationMatrix();
  }
}

Eigen::Isometry3d SweepMotion::pose_at(double time) const {
  if (!(time > poses_.front().time)) return poses_.front().pose;  // also NaN: the start, never NaN
  if (time >= poses_.back().time) return poses_.back().pose;
  // The segment [k - 1, k] holding `time` (a sweep has a handful of poses: a scan is enough).
  std::size_t k = 1;
  while (poses_[k].time < time) ++k;
  const PoseAtTime &a = poses_[k - 1], &b = poses_[k];
  const double s = (time - a.time) / (b.time - a.time);
  Eigen::Isometry3d pose = Eigen::Isometry3d::Identity();
  pose.linear() = rotations_[k - 1].slerp(s, rotations_[k]).toRotationMatrix();
  pose.translation() = (1 - s) * a.pose.translation() + s * b.pose.translation();
  return pose;
}

std::optional<TimeSpan> usable_time_span(const std::vector<double>& times, const DeskewConfig& config) {
  TimeSpan span{std::numeric_limits<double>::infinity(), -std::numeric_limits<double>::infinity(), 0};
  for (double t : times) {
    if (!finite_time(t, config)) continue;
    span.first = std::min(span.first, t);
    span.last = std::max(span.last, t);
    ++span.usable;
  }
  if (span.usable == 0) return std::nullopt;
  return span;
}

DeskewStats deskew(PointsXYZI& points, const std::vector<double>& times, const SweepMotion& motion,
                   const DeskewConfig& config) {
  if (times.size() != static_cast<std::size_t>(points.rows())) {
    throw std::invalid_argument("deskew: " + std::to_string(times.size()) + " point times for " +
                                std::to_string(points.rows()) + " points");
  }
  DeskewStats stats;
  // Times outside the motion's range take the pose at its end: clamp them first.
  auto clamped = [&](double t) { return std::clamp(t, motion.first_time(), motion.last_time()); };
  double lo = std::numeric_limits<double>::infinity(), hi = -lo;
  for (double t : times) {
    if (!finite_time(t, config)) continue;
    lo = std::min(lo, clamped(t));
    hi = std::max(hi, clamped(t));
  }
  // The correction pose(0)^-1 * pose(t) on a grid of kGridStep over the times, blended linearly
  // between neighbours for each point: a slerp per point cost ~1.5 us (190 ms for a 124k-point
  // KITTI scan on a loaded machine), the blend a few ns. The blend's error is second order in the
  // step: below 1e-7 m for a point 80 m away from a sensor turning at 1 rad/s.
  constexpr double kGridStep = 1e-4;  // s
  const std::size_t cells = hi > lo ? static_cast<std::size_t>(std::ceil((hi - lo) / kGridStep)) : 0;
  const double step = cells ? (hi - lo) / double(cells) : 0.0;
  const Eigen::Isometry3d to_stamp = motion.pose_at(0.0).inverse();
  std::vector<Eigen::Matrix<double, 3, 4>> grid;
  if (hi >= lo) {
    grid.reserve(cells + 1);
    for (std::size_t i = 0; i <= cells; ++i) {
      const double t = i == cells ? hi : lo + double(i) * step;
      grid.push_back((to_stamp * motion.pose_at(t)).matrix().topRows<3>());
    }
  }
  constexpr double kFloatMax = std::numeric_limits<float>::max();
  for (Eigen::Index k = 0; k < points.rows(); ++k) {
    const double t = times[static_cast<std::size_t>(k)];
    const Eigen::Vector3d p = points.row(k).head<3>().cast<double>();
    if (!p.allFinite()) {
      ++stats.invalid_points;
      continue;
    }
    if (!finite_time(t, config)) {
      ++stats.without_time;
      continue;
    }
    if (t < motion.first_time() || t > motion.last_time()) ++stats.outside_motion;
    const Eigen::Vector4d h(p.x(), p.y(), p.z(), 1.0);
    Eigen::Vector3d moved;
    if (cells == 0) {
      moved = grid[0] * h;
    } else {
      const double x = (clamped(t) - lo) / step;
      const std::size_t i = std::min(static_cast<std::size_t>(x), cells - 1);
      const double w = x - double(i);
      moved = (1 - w) * (grid[i] * h) + w * (grid[i + 1] * h);
    }
    // A finite point the move would take beyond float's range stays where it was (it is beyond
    // any max_range and answered static either way).
    if (!(moved.cwiseAbs().maxCoeff() <= kFloatMax)) {
      ++stats.invalid_points;
      continue;
    }
    points.row(k).head<3>() = moved.cast<float>().transpose();
    ++stats.moved;
  }
  return stats;
}

}  // namespace insmos
