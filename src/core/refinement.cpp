// Instance-based refinement: the rules (mirrors training/insmos_train/refinement.py). The points in
// each box come from box_ops (box_point_sets).
#include "insmos/refinement.hpp"

#include <algorithm>
#include <cmath>
#include <stdexcept>
#include <string>

namespace insmos {

namespace {

void check_sizes(int64_t rows, std::size_t moving, std::size_t prob) {
  if (static_cast<int64_t>(moving) != rows || prob != moving) {
    throw std::invalid_argument("refine: points, moving labels and probabilities differ in number (" +
                                std::to_string(rows) + ", " + std::to_string(moving) + ", " + std::to_string(prob) +
                                ")");
  }
}

// Rules 1-4 on the boxes' point sets (box_point_sets).
template <typename Prob>
RefinementOutput apply_rules(const std::vector<std::vector<int64_t>>& members, const std::vector<uint8_t>& moving,
                             const std::vector<Prob>& prob, const std::vector<Box>& boxes, const Eigen::Matrix4d& pose,
                             const std::vector<const PastInstances*>& history, const RefinementConfig& cfg) {
  const std::size_t n = boxes.size();
  std::vector<uint8_t> state(n, 0);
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
    if (boxes[k].cls == ObjectClass::kCar) {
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
  const int64_t n = static_cast<int64_t>(moving.size());
  if (n > points.rows()) throw std::invalid_argument("refinement: more points asked for than given");
  check_sizes(n, moving.size(), probability.size());
  return apply_rules(box_point_sets(points, boxes, cfg.z_lift, n), moving, probability, boxes, pose, history, cfg);
}
RefinementOutput refine(const PointsXYZd& xyz, const std::vector<uint8_t>& moving,
                        const std::vector<double>& probability, const std::vector<Box>& boxes,
                        const Eigen::Matrix4d& pose, const std::vector<const PastInstances*>& history,
                        const RefinementConfig& cfg) {
  check_sizes(xyz.rows(), moving.size(), probability.size());
  return apply_rules(box_point_sets(xyz, boxes, cfg.z_lift), moving, probability, boxes, pose, history, cfg);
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
