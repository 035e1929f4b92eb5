// Odometry-frame cells (scan_window.hpp; scan_window.odometry_cells / odometry_anchor in Python).
// Compiled with -ffp-contract=off (CMakeLists.txt): numpy multiplies and adds in separate float64
// operations, so a fused multiply-add here (GCC contracts across statements on FMA targets,
// -march=native) would round differently and move points across cell borders.
#include <cmath>
#include <limits>
#include <stdexcept>

#include "insmos/nn/thread_pool.hpp"
#include "insmos/scan_window.hpp"

namespace insmos {

namespace {
constexpr int64_t kGrain = 16384;  // points a task

// floor(v) as int64, as numpy's float64 -> int64 cast of a finite floor. A value outside int64
// (only from absurd poses; valid points are finite and within max_range) is an error, not UB.
int64_t floor_cell(double v) {
  const double f = std::floor(v);
  if (!(f > -9.2e18 && f < 9.2e18)) throw std::out_of_range("odometry_cells: a cell beyond the int64 range");
  return static_cast<int64_t>(f);
}
}  // namespace

OdometryCells odometry_cells(const PointsXYZI& points, const Eigen::Isometry3d& pose, double voxel_size,
                             ThreadPool* pool) {
  if (!(voxel_size > 0)) throw std::invalid_argument("odometry_cells: voxel_size must be positive");
  const Eigen::Matrix4d P = pose.matrix();
  const int64_t n = points.rows();
  OdometryCells cells(static_cast<size_t>(3 * n));
  parallel_ranges(pool, n, kGrain, [&](int64_t begin, int64_t end, int) {
    for (int64_t i = begin; i < end; ++i) {
      const float* p = points.data() + 4 * i;
      const double x = p[0], y = p[1], z = p[2];
      for (int d = 0; d < 3; ++d) {
        // R[d,0]·x + R[d,1]·y + R[d,2]·z + T[d], left to right (numpy's expression order)
        double v = x * P(d, 0);
        v = v + y * P(d, 1);
        v = v + z * P(d, 2);
        v = v + P(d, 3);
        cells[static_cast<size_t>(3 * i + d)] = floor_cell(v / voxel_size);
      }
    }
  });
  return cells;
}

std::array<int64_t, 3> odometry_anchor(const Eigen::Isometry3d& pose, double voxel_size) {
  std::array<int64_t, 3> anchor{};
  for (int d = 0; d < 3; ++d) {
    const int64_t origin = floor_cell(pose.translation()[d] / voxel_size);
    // np.floor_divide rounds towards −∞
    int64_t q = origin / kOdometryAnchorStep;
    if (origin % kOdometryAnchorStep != 0 && origin < 0) --q;
    anchor[static_cast<size_t>(d)] = q * kOdometryAnchorStep;
  }
  return anchor;
}

}  // namespace insmos
