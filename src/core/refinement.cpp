// Instance-based refinement (mirrors training/insmos_train/refinement.py) and the point-in-box
// tests of training/insmos_train/data/boxes.py.
//
// Python tests every point against every box; here a BEV grid of the points gives each box the
// points of the cells its bounding circle touches (a superset of the points that can be inside),
// which then get exactly the Python test, so the sets are the same.
#include "insmos/refinement.hpp"

#include <algorithm>
#include <cmath>
#include <stdexcept>
#include <string>

namespace insmos {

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
  if (n > points.rows()) throw std::invalid_argument("refinement: more points asked for than given");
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

template <typename Rows, typename Prob>
RefinementOutput refine_rows(const Rows& rows, const std::vector<uint8_t>& moving, const std::vector<Prob>& prob,
                             const std::vector<Box>& boxes, const Eigen::Matrix4d& pose,
                             const std::vector<const PastInstances*>& history, const RefinementConfig& cfg) {
  if (static_cast<int64_t>(moving.size()) != rows.n || prob.size() != moving.size()) {
    throw std::invalid_argument("refine: points, moving labels and probabilities differ in number (" +
                                std::to_string(rows.n) + ", " + std::to_string(moving.size()) + ", " +
                                std::to_string(prob.size()) + ")");
  }
  const std::size_t n = boxes.size();
  std::vector<uint8_t> state(n, 0);
  const std::vector<std::vector<int64_t>> members = point_sets(rows, boxes, cfg.z_lift);
  // Rule 1 and the counts for rule 2.
  int64_t moving_cars = 0;
  std::vector<uint8_t> dynamic_candidate(n, 0);
  std::vector<double> shares(n, 0.0);
  for (std::size_t k = 0; k < n; ++k) {
    const std::vector<int64_t>& idx = members[k];
    double& share = shares[k];
    if (!idx.empty()) {
      int64_t m = 0;
      for (int64_t i : idx) m += moving[static_cast<std::size_t>(i)] != 0;
      share = static_cast<double>(m) / static_cast<double>(idx.size());  // moving[idx].mean()
    }
    if (share > cfg.alpha0) state[k] = 1;
    if (boxes[k].cls == ObjectClass::Car) {
      if (share > cfg.alpha1) ++moving_cars;
      if (!idx.empty()) {
        int64_t confident = 0;
        for (int64_t i : idx) confident += static_cast<double>(prob[static_cast<std::size_t>(i)]) > cfg.beta0;
        if (static_cast<double>(confident) / static_cast<double>(idx.size()) > 0.5) dynamic_candidate[k] = 1;
      }
    }
  }
  // Rule 2: a highly dynamic scene (more than beta1 moving cars).
  if (moving_cars > cfg.beta1) {
    for (std::size_t k = 0; k < n; ++k) state[k] = state[k] || dynamic_candidate[k];
  }
  // Rule 3: instances that were moving in the past.
  if (n && !history.empty()) {
    const std::size_t used = std::min(history.size(), static_cast<std::size_t>(std::max(cfg.theta0, 0)));
    const std::vector<const PastInstances*> recent(history.begin(), history.begin() + static_cast<std::ptrdiff_t>(used));
    const std::vector<int64_t> matches = count_moving_matches(boxes, pose, recent, cfg);
    for (std::size_t k = 0; k < n; ++k) state[k] = state[k] || matches[k] > cfg.theta1;
  }
  // Rule 4: points in moving boxes move; those of static boxes with a moving share below
  // alpha_static are static; all others keep the network's label.
  RefinementOutput out;
  out.moving.resize(moving.size());
  for (std::size_t i = 0; i < moving.size(); ++i) out.moving[i] = moving[i] != 0;
  for (std::size_t k = 0; k < n; ++k) {
    if (state[k] || !(shares[k] < cfg.alpha_static)) continue;
    for (int64_t i : members[k]) out.moving[static_cast<std::size_t>(i)] = 0;
  }
  for (std::size_t k = 0; k < n; ++k) {
    if (!state[k]) continue;
    for (int64_t i : members[k]) out.moving[static_cast<std::size_t>(i)] = 1;
  }
  out.box_moving = std::move(state);
  return out;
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

std::vector<int32_t> box_owners(const PointsXYZI& points, const std::vector<Box>& boxes, double z_lift,
                                     int64_t n) {
  return owners(rows_of(points, n), boxes, z_lift);
}
std::vector<int32_t> box_owners(const PointsXYZd& xyz, const std::vector<Box>& boxes, double z_lift) {
  return owners(rows_of(xyz), boxes, z_lift);
}

std::vector<int64_t> count_moving_matches(const std::vector<Box>& boxes, const Eigen::Matrix4d& pose,
                                          const std::vector<const PastInstances*>& history,
                                          const RefinementConfig& cfg) {
  std::vector<int64_t> counts(boxes.size(), 0);
  for (const PastInstances* past : history) {
    if (past->boxes.empty()) continue;
    const Eigen::Matrix4d to_past = past->pose.inverse() * pose;  // np.linalg.inv(past.pose) @ pose
    for (std::size_t k = 0; k < boxes.size(); ++k) {
      const Eigen::Vector4d centre(boxes[k].center.x(), boxes[k].center.y(), boxes[k].center.z(), 1.0);
      const Eigen::Vector3d moved = (to_past * centre).head<3>();
      bool found = false;
      for (std::size_t q = 0; q < past->boxes.size() && !found; ++q) {
        if (!past->moving[q]) continue;
        const Box& p = past->boxes[q];
        const Eigen::Vector3d d = (p.center - moved).cwiseAbs();
        const Eigen::Vector3d size = (p.size - boxes[k].size).cwiseAbs();
        found = d.x() < cfg.match_xy && d.y() < cfg.match_xy && d.z() < cfg.match_z && size.x() < cfg.match_size &&
                size.y() < cfg.match_size && size.z() < cfg.match_size;
      }
      if (found) ++counts[k];
    }
  }
  return counts;
}

RefinementOutput refine(const PointsXYZI& points, const std::vector<uint8_t>& moving,
                        const std::vector<float>& probability, const std::vector<Box>& boxes,
                        const Eigen::Matrix4d& pose, const std::vector<const PastInstances*>& history,
                        const RefinementConfig& cfg) {
  return refine_rows(rows_of(points, static_cast<int64_t>(moving.size())), moving, probability, boxes, pose, history,
                     cfg);
}
RefinementOutput refine(const PointsXYZd& xyz, const std::vector<uint8_t>& moving,
                        const std::vector<double>& probability, const std::vector<Box>& boxes,
                        const Eigen::Matrix4d& pose, const std::vector<const PastInstances*>& history,
                        const RefinementConfig& cfg) {
  return refine_rows(rows_of(xyz), moving, probability, boxes, pose, history, cfg);
}

// ---------------------------------------------------------------- Refiner
Refiner::Refiner(const RefinementConfig& cfg) : cfg_(cfg) {}

void Refiner::set_config(const RefinementConfig& cfg) {
  cfg_ = cfg;
  const std::size_t keep = static_cast<std::size_t>(std::max(cfg_.theta0, 0));
  while (history_.size() > keep) history_.pop_back();
}

std::vector<const PastInstances*> Refiner::history_view() const {
  std::vector<const PastInstances*> view;
  view.reserve(history_.size());
  for (const PastInstances& p : history_) view.push_back(&p);
  return view;
}

void Refiner::remember(const std::vector<Box>& boxes, const std::vector<uint8_t>& box_moving,
                       const Eigen::Matrix4d& pose) {
  const std::size_t keep = static_cast<std::size_t>(std::max(cfg_.theta0, 0));
  if (keep == 0) return;  // deque(maxlen=0) keeps nothing
  PastInstances past;
  past.boxes = boxes;  // copies
  past.moving = box_moving;
  for (std::size_t k = 0; k < past.boxes.size(); ++k) past.boxes[k].moving = box_moving[k] != 0;
  past.pose = pose;
  history_.push_front(std::move(past));
  while (history_.size() > keep) history_.pop_back();
}

RefinementOutput Refiner::operator()(const PointsXYZI& points, const std::vector<uint8_t>& moving,
                                     const std::vector<float>& probability, const std::vector<Box>& boxes,
                                     const Eigen::Matrix4d& pose, bool remember_scan) {
  RefinementOutput out = refine(points, moving, probability, boxes, pose, history_view(), cfg_);
  if (remember_scan) remember(boxes, out.box_moving, pose);
  return out;
}
RefinementOutput Refiner::operator()(const PointsXYZd& xyz, const std::vector<uint8_t>& moving,
                                     const std::vector<double>& probability, const std::vector<Box>& boxes,
                                     const Eigen::Matrix4d& pose, bool remember_scan) {
  RefinementOutput out = refine(xyz, moving, probability, boxes, pose, history_view(), cfg_);
  if (remember_scan) remember(boxes, out.box_moving, pose);
  return out;
}

}  // namespace insmos
