// Box geometry (include/insmos/box_ops.hpp), line by line as training/insmos_train/box_ops.py.
// Expressions keep Python's evaluation order; the core is built without FP contraction
// (-std=c++17, no -ffast-math), so every double operation rounds as numpy's does.
#include "insmos/box_ops.hpp"

#include <algorithm>
#include <cmath>
#include <numeric>
#include <stdexcept>
#include <string>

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
  // Testing every voxel against every box cost ~40 ms a scan with a trained model's ~100 boxes
  // on 55k voxels. A coarse BEV grid over the voxels (cells of 8 × 8 voxels) lists, per
  // cell and in box order, the boxes whose pre-check square (centre ± reach, widened by one voxel
  // against rounding) overlaps it; each voxel runs the unchanged test against its cell's list
  // only. A box outside that square fails the pre-check anyway, so the one-hot is the same.
  int32_t lo[2] = {cells[0], cells[1]}, hi[2] = {cells[0], cells[1]};
  for (int64_t i = 1; i < n; ++i)
    for (int d = 0; d < 2; ++d) {
      lo[d] = std::min(lo[d], cells[3 * i + d]);
      hi[d] = std::max(hi[d], cells[3 * i + d]);
    }
  // 8 × 8 voxels a cell, coarser when the voxels are spread so far that the grid would outgrow them
  int64_t bin = 8, gx = 0, gy = 0;
  for (;; bin *= 2) {
    gx = (int64_t(hi[0]) - lo[0]) / bin + 1;
    gy = (int64_t(hi[1]) - lo[1]) / bin + 1;
    if (gx * gy <= 4 * n + 4096) break;
  }
  auto bin_range = [&](double centre, double reach, int d, int64_t g, int64_t* b0, int64_t* b1) {
    const double a = std::floor((centre - reach - 1 - lo[d]) / bin), b = std::floor((centre + reach + 1 - lo[d]) / bin);
    if (std::isnan(a) || std::isnan(b)) {  // (inf − inf): listed everywhere, the test decides
      *b0 = 0;
      *b1 = g - 1;
      return true;
    }
    if (b < 0 || a > static_cast<double>(g - 1)) return false;  // beyond every voxel
    *b0 = a < 0 ? 0 : static_cast<int64_t>(a);
    *b1 = b > static_cast<double>(g - 1) ? g - 1 : static_cast<int64_t>(b);
    return true;
  };
  std::vector<std::array<int64_t, 4>> range(nb);
  std::vector<char> listed(nb, 0);
  std::vector<int64_t> begin(static_cast<size_t>(gx * gy + 1), 0);
  for (size_t k = 0; k < nb; ++k) {
    const Scaled& q = boxes[k];
    std::array<int64_t, 4>& r = range[k];
    if (q.label < 0 || q.label >= n_classes) continue;
    if (!bin_range(q.centre[0], q.reach, 0, gx, &r[0], &r[1]) || !bin_range(q.centre[1], q.reach, 1, gy, &r[2], &r[3]))
      continue;
    listed[k] = 1;
    for (int64_t y = r[2]; y <= r[3]; ++y)
      for (int64_t x = r[0]; x <= r[1]; ++x) ++begin[static_cast<size_t>(y * gx + x + 1)];
  }
  for (size_t c = 1; c < begin.size(); ++c) begin[c] += begin[c - 1];
  std::vector<int32_t> list(static_cast<size_t>(begin.back()));
  std::vector<int64_t> fill(begin.begin(), begin.end() - 1);
  for (size_t k = 0; k < nb; ++k) {
    if (!listed[k]) continue;
    const std::array<int64_t, 4>& r = range[k];
    for (int64_t y = r[2]; y <= r[3]; ++y)
      for (int64_t x = r[0]; x <= r[1]; ++x) list[static_cast<size_t>(fill[static_cast<size_t>(y * gx + x)]++)] = static_cast<int32_t>(k);
  }
  parallel_ranges(pool, n, 4096, [&](int64_t b, int64_t e, int) {
    for (int64_t i = b; i < e; ++i) {
      const double v0 = cells[3 * i], v1 = cells[3 * i + 1], v2 = cells[3 * i + 2];
      const int64_t cell = (int64_t(cells[3 * i + 1]) - lo[1]) / bin * gx + (int64_t(cells[3 * i]) - lo[0]) / bin;
      for (int64_t j = begin[static_cast<size_t>(cell)]; j < begin[static_cast<size_t>(cell) + 1]; ++j) {
        const Scaled& q = boxes[static_cast<size_t>(list[static_cast<size_t>(j)])];
        if (onehot(i, q.label) != 0.0f) continue;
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

// ---------------------------------------------------------------- points in boxes
// inside_box / points_in_boxes of training/insmos_train/data/boxes.py. Python tests every point
// against every box; here a BEV grid of the points gives each box the points of the cells its
// bounding circle touches (a superset of the points that can be inside), which then get exactly
// the Python test, so the answers are the same.
namespace {

// ---------------------------------------------------------------- coordinate access
// Rows of a float scan (x, y, z, intensity) or of double coordinates, read as double.
struct FloatRows {
  const float* data;
  int64_t n;
  Eigen::Vector3d operator()(int64_t i) const {
    const float* p = data + 4 * i;
    return {static_cast<double>(p[0]), static_cast<double>(p[1]), static_cast<double>(p[2])};
  }
  double x(int64_t i) const { return data[4 * i]; }
  double y(int64_t i) const { return data[4 * i + 1]; }
};
struct DoubleRows {
  const double* data;
  int64_t n;
  Eigen::Vector3d operator()(int64_t i) const { return {data[3 * i], data[3 * i + 1], data[3 * i + 2]}; }
  double x(int64_t i) const { return data[3 * i]; }
  double y(int64_t i) const { return data[3 * i + 1]; }
};

FloatRows rows_of(const PointsXYZI& points, int64_t n) {
  if (n < 0) n = points.rows();
  if (n > points.rows()) throw std::invalid_argument("points in boxes: more points asked for than given");
  return {points.data(), n};
}
DoubleRows rows_of(const PointsXYZd& xyz) { return {xyz.data(), xyz.rows()}; }

// ---------------------------------------------------------------- a BEV grid of the points
// Counting sort of the points into square cells; cells(box) visits the points of every cell the
// box's bounding square (radius + margin) overlaps. Non-finite points go into no cell (no box
// contains them: every comparison with NaN is false).
template <typename Rows>
class Grid {
 public:
  Grid(const Rows& rows, std::size_t n_boxes) : rows_(rows) {
    const int64_t n = rows.n;
    // Few boxes or few points: a linear scan is as cheap as building the grid.
    if (n == 0 || n_boxes * static_cast<std::size_t>(n) < 200000) return;
    double x0 = INFINITY, x1 = -INFINITY, y0 = INFINITY, y1 = -INFINITY;
    for (int64_t i = 0; i < n; ++i) {
      const double x = rows.x(i), y = rows.y(i);
      if (!std::isfinite(x) || !std::isfinite(y)) continue;
      x0 = std::min(x0, x), x1 = std::max(x1, x), y0 = std::min(y0, y), y1 = std::max(y1, y);
    }
    if (!(x0 <= x1)) return;
    cell_ = 2.0;
    // At most ~4 cells a point and 4 M cells in all.
    const double area = (x1 - x0 + cell_) * (y1 - y0 + cell_);
    const double max_cells = std::min(4e6, 4.0 * static_cast<double>(n) + 1024.0);
    if (area / (cell_ * cell_) > max_cells) cell_ = std::sqrt(area / max_cells) * 1.01;
    x0_ = x0, y0_ = y0;
    nx_ = static_cast<int64_t>((x1 - x0) / cell_) + 1;
    ny_ = static_cast<int64_t>((y1 - y0) / cell_) + 1;
    start_.assign(static_cast<std::size_t>(nx_ * ny_ + 1), 0);
    std::vector<int64_t> key(static_cast<std::size_t>(n), -1);
    for (int64_t i = 0; i < n; ++i) {
      const double x = rows.x(i), y = rows.y(i);
      if (!std::isfinite(x) || !std::isfinite(y)) continue;
      const int64_t cx = std::min(nx_ - 1, static_cast<int64_t>((x - x0_) / cell_));
      const int64_t cy = std::min(ny_ - 1, static_cast<int64_t>((y - y0_) / cell_));
      key[static_cast<std::size_t>(i)] = cy * nx_ + cx;
      ++start_[static_cast<std::size_t>(cy * nx_ + cx + 1)];
    }
    for (std::size_t c = 1; c < start_.size(); ++c) start_[c] += start_[c - 1];
    order_.resize(static_cast<std::size_t>(start_.back()));
    std::vector<int64_t> fill(start_.begin(), start_.end() - 1);
    for (int64_t i = 0; i < n; ++i) {  // ascending point order inside each cell
      const int64_t k = key[static_cast<std::size_t>(i)];
      if (k >= 0) order_[static_cast<std::size_t>(fill[static_cast<std::size_t>(k)]++)] = i;
    }
    gridded_ = true;
  }

  // fn(i) for every point that may lie within `radius` of (cx, cy) on x and on y (and others).
  template <typename Fn>
  void candidates(double cx, double cy, double radius, Fn&& fn) const {
    if (!gridded_) {
      for (int64_t i = 0; i < rows_.n; ++i) fn(i);
      return;
    }
    if (!std::isfinite(cx) || !std::isfinite(cy) || !std::isfinite(radius)) {
      if (std::isnan(cx) || std::isnan(cy) || std::isnan(radius)) return;  // contains nothing
      for (int64_t i = 0; i < rows_.n; ++i) fn(i);  // an infinite box: test them all
      return;
    }
    const double r = radius * (1 + 1e-9) + 1e-6;  // margin: the cell bounds are rounded too
    const int64_t gx0 = clamp_cell((cx - r - x0_) / cell_, nx_), gx1 = clamp_cell((cx + r - x0_) / cell_, nx_);
    const int64_t gy0 = clamp_cell((cy - r - y0_) / cell_, ny_), gy1 = clamp_cell((cy + r - y0_) / cell_, ny_);
    if ((cx + r < x0_) || (cy + r < y0_) || (cx - r - x0_) / cell_ >= nx_ || (cy - r - y0_) / cell_ >= ny_) return;
    for (int64_t gy = gy0; gy <= gy1; ++gy) {
      for (int64_t gx = gx0; gx <= gx1; ++gx) {
        const std::size_t c = static_cast<std::size_t>(gy * nx_ + gx);
        for (int64_t k = start_[c]; k < start_[c + 1]; ++k) fn(order_[static_cast<std::size_t>(k)]);
      }
    }
  }

  bool gridded() const { return gridded_; }

 private:
  static int64_t clamp_cell(double v, int64_t n) {
    if (!(v > 0)) return 0;
    if (v >= static_cast<double>(n - 1)) return n - 1;
    return static_cast<int64_t>(v);
  }

  const Rows& rows_;
  bool gridded_ = false;
  double x0_ = 0, y0_ = 0, cell_ = 1;
  int64_t nx_ = 0, ny_ = 0;
  std::vector<int64_t> start_, order_;
};

// The box lifted by z_lift, with what the per-point test needs.
struct LiftedBox {
  double cx, cy, cz, half_l, half_w, half_h, c, s;
  LiftedBox(const Box& box, double z_lift)
      : cx(box.center.x()),
        cy(box.center.y()),
        cz(box.center.z() + z_lift),
        half_l(box.size.x() / 2),
        half_w(box.size.y() / 2),
        half_h(box.size.z() / 2),
        c(std::cos(box.yaw)),
        s(std::sin(box.yaw)) {}
  // to_box_frame + the comparisons of inside_box, operation for operation.
  bool contains(const Eigen::Vector3d& p) const {
    const double dx = p.x() - cx, dy = p.y() - cy, dz = p.z() - cz;
    const double a = c * dx;
    const double b = s * dy;
    const double lx = a + b;
    const double e = -s * dx;
    const double f = c * dy;
    const double ly = e + f;
    return std::abs(lx) <= half_l && std::abs(ly) <= half_w && std::abs(dz) <= half_h;
  }
};

template <typename Rows>
std::vector<std::vector<int64_t>> point_sets(const Rows& rows, const std::vector<Box>& boxes, double z_lift) {
  std::vector<std::vector<int64_t>> sets(boxes.size());
  const Grid<Rows> grid(rows, boxes.size());
  for (std::size_t k = 0; k < boxes.size(); ++k) {
    const LiftedBox box(boxes[k], z_lift);
    const double radius = 0.5 * std::hypot(boxes[k].size.x(), boxes[k].size.y());
    std::vector<int64_t>& members = sets[k];
    grid.candidates(box.cx, box.cy, radius, [&](int64_t i) {
      if (box.contains(rows(i))) members.push_back(i);
    });
    if (grid.gridded()) std::sort(members.begin(), members.end());
  }
  return sets;
}

template <typename Rows>
std::vector<int32_t> owners(const Rows& rows, const std::vector<Box>& boxes, double z_lift) {
  std::vector<int32_t> owner(static_cast<std::size_t>(rows.n), -1);
  const Grid<Rows> grid(rows, boxes.size());
  for (std::size_t k = 0; k < boxes.size(); ++k) {
    const Box& b = boxes[k];
    const LiftedBox box(b, z_lift);
    // points_in_boxes: only points with |x - bx| <= r and |y - by| <= r (r = half the BEV
    // diagonal, not lifted) and no owner yet are tested.
    const double radius = 0.5 * std::hypot(b.size.x(), b.size.y());
    grid.candidates(b.center.x(), b.center.y(), radius, [&](int64_t i) {
      int32_t& o = owner[static_cast<std::size_t>(i)];
      if (o >= 0) return;
      if (!(std::abs(rows.x(i) - b.center.x()) <= radius && std::abs(rows.y(i) - b.center.y()) <= radius)) return;
      if (box.contains(rows(i))) o = static_cast<int32_t>(k);
    });
  }
  return owner;
}

}  // namespace

bool inside_box(const Eigen::Vector3d& p, const Box& box, double z_lift) { return LiftedBox(box, z_lift).contains(p); }

std::vector<std::vector<int64_t>> box_point_sets(const PointsXYZI& points, const std::vector<Box>& boxes,
                                                 double z_lift, int64_t n) {
  return point_sets(rows_of(points, n), boxes, z_lift);
}
std::vector<std::vector<int64_t>> box_point_sets(const PointsXYZd& xyz, const std::vector<Box>& boxes,
                                                 double z_lift) {
  return point_sets(rows_of(xyz), boxes, z_lift);
}

std::vector<int32_t> points_in_boxes(const PointsXYZI& points, const std::vector<Box>& boxes, double z_lift,
                                     int64_t n) {
  return owners(rows_of(points, n), boxes, z_lift);
}
std::vector<int32_t> points_in_boxes(const PointsXYZd& xyz, const std::vector<Box>& boxes, double z_lift) {
  return owners(rows_of(xyz), boxes, z_lift);
}

std::vector<int32_t> points_in_boxes(const PointsXYZI& points, const std::vector<BoxParams>& boxes, double z_lift) {
  std::vector<Box> b(boxes.size());
  for (std::size_t k = 0; k < boxes.size(); ++k) {
    const BoxParams& p = boxes[k];
    b[k].center = Eigen::Vector3d(p[0], p[1], p[2]);
    b[k].size = Eigen::Vector3d(p[3], p[4], p[5]);
    b[k].yaw = p[6];
  }
  return points_in_boxes(points, b, z_lift);
}

}  // namespace insmos
