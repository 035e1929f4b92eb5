// Box geometry (include/insmos/box_ops.hpp), line by line as training/insmos_train/box_ops.py.
// Expressions keep Python's evaluation order; the core is built without FP contraction
// (-std=c++17, no -ffast-math), so every double operation rounds as numpy's does.
#include "insmos/box_ops.hpp"

#include <algorithm>
#include <cmath>
#include <numeric>

namespace insmos {

BoxParams box_params(const Box& b) {
  return {b.center.x(), b.center.y(), b.center.z(), b.size.x(), b.size.y(), b.size.z(), b.yaw};
}

std::array<BevPoint, 4> bev_corners(const BoxParams& box) {
  const double x = box[0], y = box[1], l = box[3], w = box[4], yaw = box[6];
  const double c = std::cos(yaw), s = std::sin(yaw);
  const double uv[4][2] = {{0.5 * l, 0.5 * w}, {-0.5 * l, 0.5 * w}, {-0.5 * l, -0.5 * w}, {0.5 * l, -0.5 * w}};
  std::array<BevPoint, 4> out;
  for (int i = 0; i < 4; ++i) {
    const double u = uv[i][0], v = uv[i][1];
    out[static_cast<size_t>(i)] = {x + c * u - s * v, y + s * u + c * v};
  }
  return out;
}

namespace {

/// Sutherland–Hodgman: the part of a convex polygon left of the directed edge a -> b.
std::vector<BevPoint> clip(const std::vector<BevPoint>& polygon, const BevPoint& a, const BevPoint& b) {
  auto side = [&](const BevPoint& p) { return (b[0] - a[0]) * (p[1] - a[1]) - (b[1] - a[1]) * (p[0] - a[0]); };
  std::vector<BevPoint> out;
  const size_t n = polygon.size();
  out.reserve(n + 2);
  for (size_t i = 0; i < n; ++i) {
    const BevPoint& p = polygon[i];
    const BevPoint& q = polygon[(i + 1) % n];
    const double sp = side(p), sq = side(q);
    if (sp >= 0) out.push_back(p);
    if ((sp >= 0) != (sq >= 0)) {
      const double t = sp / (sp - sq);
      out.push_back({p[0] + t * (q[0] - p[0]), p[1] + t * (q[1] - p[1])});
    }
  }
  return out;
}

double area(const std::vector<BevPoint>& polygon) {
  double a = 0.0;
  const size_t n = polygon.size();
  for (size_t i = 0; i < n; ++i) {
    const BevPoint& p = polygon[i];
    const BevPoint& q = polygon[(i + 1) % n];
    a += p[0] * q[1] - q[0] * p[1];
  }
  return 0.5 * std::abs(a);
}

}  // namespace

double bev_iou(const BoxParams& a, const BoxParams& b) {
  if (std::hypot(a[0] - b[0], a[1] - b[1]) > 0.5 * (std::hypot(a[3], a[4]) + std::hypot(b[3], b[4]))) return 0.0;
  const auto ca = bev_corners(a);
  std::vector<BevPoint> polygon(ca.begin(), ca.end());
  const auto cb = bev_corners(b);
  for (int i = 0; i < 4; ++i) {
    polygon = clip(polygon, cb[static_cast<size_t>(i)], cb[static_cast<size_t>((i + 1) % 4)]);
    if (polygon.empty()) return 0.0;
  }
  const double inter = area(polygon);
  const double uni = a[3] * a[4] + b[3] * b[4] - inter;
  return uni > 0 ? inter / uni : 0.0;
}

std::vector<int64_t> nms_bev(const std::vector<BoxParams>& boxes, const std::vector<double>& scores,
                             double iou_threshold, int max_keep) {
  const int64_t n = static_cast<int64_t>(boxes.size());
  std::vector<int64_t> order(static_cast<size_t>(n));
  std::iota(order.begin(), order.end(), 0);
  // np.argsort(-scores, kind="stable")
  std::stable_sort(order.begin(), order.end(), [&](int64_t i, int64_t j) { return -scores[i] < -scores[j]; });
  std::vector<double> radius(static_cast<size_t>(n));
  for (int64_t r = 0; r < n; ++r) {
    const BoxParams& b = boxes[static_cast<size_t>(order[r])];
    radius[static_cast<size_t>(r)] = 0.5 * std::hypot(b[3], b[4]);
  }
  std::vector<char> suppressed(static_cast<size_t>(n), 0);
  std::vector<int64_t> keep;
  for (int64_t rank = 0; rank < n; ++rank) {
    if (suppressed[rank]) continue;
    keep.push_back(order[rank]);
    if (static_cast<int64_t>(keep.size()) >= max_keep) break;
    const BoxParams& a = boxes[static_cast<size_t>(order[rank])];
    for (int64_t later = rank + 1; later < n; ++later) {
      if (suppressed[later]) continue;
      const BoxParams& b = boxes[static_cast<size_t>(order[later])];
      if (!(std::hypot(b[0] - a[0], b[1] - a[1]) <= radius[later] + radius[rank])) continue;
      if (bev_iou(a, b) > iou_threshold) suppressed[later] = 1;
    }
  }
  return keep;
}

FeatureMatrix voxels_in_boxes(const int32_t* cells, int64_t n, const Detections& det, int n_classes,
                              const std::array<double, 3>& origin, double voxel_size, int stride, ThreadPool* pool) {
  FeatureMatrix onehot = FeatureMatrix::Zero(n, n_classes);
  const size_t nb = det.boxes.size();
  if (nb == 0 || n == 0) return onehot;
  struct Scaled {
    double centre[3], half[3], c, s, reach;
    int label;
  };
  const double scale = voxel_size * stride;
  std::vector<Scaled> boxes(nb);
  for (size_t k = 0; k < nb; ++k) {
    const BoxParams& b = det.boxes[k];
    Scaled& q = boxes[k];
    for (int d = 0; d < 3; ++d) {
      q.centre[d] = (b[static_cast<size_t>(d)] - origin[static_cast<size_t>(d)]) / scale;
      q.half[d] = b[static_cast<size_t>(3 + d)] / scale / 2;
    }
    q.c = std::cos(b[6]);
    q.s = std::sin(b[6]);
    // |d_x|, |d_y| <= |u| + |w| <= half_l + half_w for every voxel inside: a safe pre-check.
    q.reach = (q.half[0] + q.half[1]) * (1 + 1e-9) + 1e-6;
    q.label = det.labels[k];
  }
  parallel_ranges(pool, n, 4096, [&](int64_t begin, int64_t end, int) {
    for (int64_t i = begin; i < end; ++i) {
      const double v0 = cells[3 * i], v1 = cells[3 * i + 1], v2 = cells[3 * i + 2];
      for (const Scaled& q : boxes) {
        if (q.label < 0 || q.label >= n_classes || onehot(i, q.label) != 0.0f) continue;
        const double d0 = v0 - q.centre[0], d1 = v1 - q.centre[1], d2 = v2 - q.centre[2];
        if (std::abs(d0) > q.reach || std::abs(d1) > q.reach) continue;
        const double u = q.c * d0 + q.s * d1;
        const double w = -q.s * d0 + q.c * d1;
        if (std::abs(u) <= q.half[0] && std::abs(w) <= q.half[1] && std::abs(d2) <= q.half[2]) onehot(i, q.label) = 1.0f;
      }
    }
  });
  return onehot;
}

std::vector<int32_t> points_in_boxes(const PointsXYZI& points, const std::vector<BoxParams>& boxes, double z_lift) {
  const int64_t n = points.rows();
  std::vector<int32_t> owner(static_cast<size_t>(n), -1);
  for (size_t k = 0; k < boxes.size(); ++k) {
    BoxParams b = boxes[k];
    const double radius = 0.5 * std::hypot(b[3], b[4]);
    b[2] += z_lift;
    const double c = std::cos(b[6]), s = std::sin(b[6]);
    for (int64_t i = 0; i < n; ++i) {
      if (owner[static_cast<size_t>(i)] >= 0) continue;
      const double x = points(i, 0), y = points(i, 1), z = points(i, 2);
      if (!(std::abs(x - b[0]) <= radius) || !(std::abs(y - b[1]) <= radius)) continue;
      const double d0 = x - b[0], d1 = y - b[1], d2 = z - b[2];
      const double u = std::abs(c * d0 + s * d1), w = std::abs(-s * d0 + c * d1), h = std::abs(d2);
      if (u <= b[3] / 2 && w <= b[4] / 2 && h <= b[5] / 2) owner[static_cast<size_t>(i)] = static_cast<int32_t>(k);
    }
  }
  return owner;
}

std::vector<int32_t> points_in_boxes(const PointsXYZI& points, const std::vector<Box>& boxes, double z_lift) {
  std::vector<BoxParams> p;
  p.reserve(boxes.size());
  for (const Box& b : boxes) p.push_back(box_params(b));
  return points_in_boxes(points, p, z_lift);
}

}  // namespace insmos
