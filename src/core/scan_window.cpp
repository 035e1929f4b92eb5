// The scan window (mirrors training/insmos_train/scan_window.py: valid_mask, align, ScanWindow).
#include "insmos/scan_window.hpp"

#include <cmath>
#include <stdexcept>
#include <string>
#include <unordered_set>

#include "insmos/nn/thread_pool.hpp"

namespace insmos {

namespace {
constexpr int64_t kGrain = 16384;  // points a task (alignment, validity)
}  // namespace

std::vector<uint8_t> valid_points(const PointsXYZI& points, double max_range) {
  const int64_t n = points.rows();
  std::vector<uint8_t> valid(static_cast<std::size_t>(n));
  // np.float32(max_range) ** 2 is a float32 square.
  const float range = static_cast<float>(max_range);
  const float range2 = range * range;
  const float* p = points.data();
  for (int64_t i = 0; i < n; ++i, p += 4) {
    const bool finite = std::isfinite(p[0]) && std::isfinite(p[1]) && std::isfinite(p[2]) && std::isfinite(p[3]);
    // (xyz * xyz).sum(axis=1, dtype=float32): squares rounded to float, summed x, y, z in order.
    // Separate statements keep a compiler from contracting them into FMAs.
    const float xx = p[0] * p[0];
    const float yy = p[1] * p[1];
    const float zz = p[2] * p[2];
    float r2 = xx + yy;
    r2 = r2 + zz;
    valid[static_cast<std::size_t>(i)] = finite && r2 <= range2;
  }
  return valid;
}

namespace {

// Rows of `src` transformed by T into rows [begin, end) of `dst`.
void transform_rows(const PointsXYZI& src, const Eigen::Matrix4d& T, PointsXYZI& dst, int64_t dst_offset,
                    int64_t begin, int64_t end) {
  const double r00 = T(0, 0), r01 = T(0, 1), r02 = T(0, 2), t0 = T(0, 3);
  const double r10 = T(1, 0), r11 = T(1, 1), r12 = T(1, 2), t1 = T(1, 3);
  const double r20 = T(2, 0), r21 = T(2, 1), r22 = T(2, 2), t2 = T(2, 3);
  for (int64_t i = begin; i < end; ++i) {
    const float* s = src.data() + 4 * i;
    float* d = dst.data() + 4 * (dst_offset + i);
    const double x = s[0], y = s[1], z = s[2];
    // xyz @ R.T + t, in double, rounded once to float.
    d[0] = static_cast<float>(r00 * x + r01 * y + r02 * z + t0);
    d[1] = static_cast<float>(r10 * x + r11 * y + r12 * z + t1);
    d[2] = static_cast<float>(r20 * x + r21 * y + r22 * z + t2);
    d[3] = s[3];
  }
}

// inv(pose_to) * pose_from with the general inverse (np.linalg.inv): a pose read from a text
// file is not exactly orthonormal, so the transpose would differ from the Python side.
Eigen::Matrix4d relative(const Eigen::Isometry3d& pose_from, const Eigen::Isometry3d& pose_to) {
  const Eigen::Matrix4d to = pose_to.matrix();
  return to.inverse() * pose_from.matrix();
}

bool finite_pose(const Eigen::Isometry3d& pose) { return pose.matrix().allFinite(); }

}  // namespace

PointsXYZI align_points(const PointsXYZI& points, const Eigen::Isometry3d& pose_from,
                        const Eigen::Isometry3d& pose_to, ThreadPool* pool) {
  const Eigen::Matrix4d T = relative(pose_from, pose_to);
  PointsXYZI out(points.rows(), 4);
  parallel_ranges(pool, points.rows(), kGrain,
                  [&](int64_t b, int64_t e, int) { transform_rows(points, T, out, 0, b, e); });
  return out;
}

ScanWindow::ScanWindow(const WindowConfig& config, std::optional<double> odometry_voxel)
    : n_scans_(config.n_scans), delta_t_(config.delta_t), max_range_(config.max_range), odometry_voxel_(odometry_voxel) {
  if (odometry_voxel && !(*odometry_voxel > 0 && std::isfinite(*odometry_voxel)))
    throw std::invalid_argument("ScanWindow: the odometry voxel size must be positive");
  const int n_scans = config.n_scans;
  const double delta_t = config.delta_t, max_range = config.max_range;
  if (n_scans < 1) throw std::invalid_argument("ScanWindow: n_scans must be >= 1, got " + std::to_string(n_scans));
  if (!(delta_t > 0) || !std::isfinite(delta_t)) {
    throw std::invalid_argument("ScanWindow: delta_t must be a positive number of seconds, got " +
                                std::to_string(delta_t));
  }
  if (!(max_range > 0)) {
    throw std::invalid_argument("ScanWindow: max_range must be positive, got " + std::to_string(max_range));
  }
}

void ScanWindow::clear() { history_.clear(); }

std::vector<uint8_t> ScanWindow::push(const PointsXYZI& points, const Eigen::Isometry3d& pose, double stamp,
                                      ThreadPool* pool) {
  if (!std::isfinite(stamp)) throw std::invalid_argument("ScanWindow::push: the stamp is not finite");
  if (!finite_pose(pose)) throw std::invalid_argument("ScanWindow::push: the pose is not finite");
  std::vector<uint8_t> mask = valid_points(points, max_range_);
  int64_t kept = 0;
  for (uint8_t v : mask) kept += v;
  Frame frame{PointsXYZI(kept, 4), pose, stamp, pushed_, nullptr};
  if (kept == points.rows()) {
    frame.points = points;
  } else {
    int64_t r = 0;
    for (int64_t i = 0; i < points.rows(); ++i) {
      if (mask[static_cast<std::size_t>(i)]) frame.points.row(r++) = points.row(i);
    }
  }
  // Computed before the history changes: a throw (absurd pose) leaves the window as it was.
  if (odometry_voxel_) frame.cells = std::make_shared<const OdometryCells>(odometry_cells(frame.points, pose, *odometry_voxel_, pool));
  if (!history_.empty() && stamp <= history_.back().stamp) {
    history_.clear();
    ++resets_;
  }
  ++pushed_;
  history_.push_back(std::move(frame));
  const double horizon = (n_scans_ - 1) * delta_t_ + delta_t_ / 2;
  // Keep frames with stamp - f.stamp <= horizon (the history is sorted by stamp, oldest first).
  while (!history_.empty() && !(stamp - history_.front().stamp <= horizon)) history_.pop_front();
  return mask;
}

Window ScanWindow::window(ThreadPool* pool) const {
  Window w;
  if (history_.empty()) {
    w.points.resize(0, 4);
    return w;
  }
  const int64_t current_index = static_cast<int64_t>(history_.size()) - 1;
  const Frame& current = history_.back();
  // (j, index into history_) in window order: current first, then j = 1, 2, ...
  std::vector<std::pair<int, int64_t>> chosen{{0, current_index}};
  std::unordered_set<int64_t> used{current_index};
  for (int j = 1; j < n_scans_; ++j) {
    const double target = current.stamp - j * delta_t_;
    int64_t best = -1;
    double best_gap = delta_t_ / 2;
    for (int64_t k = 0; k < current_index; ++k) {
      const double gap = std::abs(history_[static_cast<std::size_t>(k)].stamp - target);
      if (gap < best_gap && used.count(k) == 0) {
        best = k;
        best_gap = gap;
      }
    }
    if (best >= 0) {
      used.insert(best);
      chosen.emplace_back(j, best);
    }
  }
  w.n_current = current.points.rows();
  w.scans = static_cast<int>(chosen.size());
  w.pose = current.pose;
  for (const auto& [j, k] : chosen) {
    const Frame& f = history_[static_cast<std::size_t>(k)];
    w.offsets.push_back(j);
    w.ids.push_back(f.id);
    w.stamps.push_back(f.stamp);
    if (odometry_voxel_) w.cells.push_back(f.cells);
  }
  if (odometry_voxel_) {  // MotionNet reads the cells: nothing to align
    w.points = current.points;
    w.t.assign(static_cast<std::size_t>(w.n_current), 0);
    return w;
  }
  int64_t total = 0;
  for (const auto& c : chosen) total += history_[static_cast<std::size_t>(c.second)].points.rows();
  w.points.resize(total, 4);
  w.t.resize(static_cast<std::size_t>(total));
  int64_t offset = 0;
  for (const auto& [j, k] : chosen) {
    const Frame& f = history_[static_cast<std::size_t>(k)];
    const int64_t n = f.points.rows();
    if (j == 0) {
      if (n > 0) w.points.topRows(n) = f.points;  // the current scan as it is
    } else {
      const Eigen::Matrix4d T = relative(f.pose, current.pose);
      parallel_ranges(pool, n, kGrain,
                      [&](int64_t b, int64_t e, int) { transform_rows(f.points, T, w.points, offset, b, e); });
    }
    std::fill(w.t.begin() + offset, w.t.begin() + offset + n, -j);
    offset += n;
  }
  return w;
}

}  // namespace insmos
