// Scan-by-scan inference: window -> network -> refinement (mirrors
// training/insmos_train/segmenter.py).
#include "insmos/segmenter.hpp"

#include <algorithm>
#include <chrono>
#include <cmath>
#include <stdexcept>
#include <string>

#include "insmos/box_filter.hpp"
#include "insmos/model.hpp"
#include "insmos/motion_net.hpp"  // check_window
#include "insmos/network.hpp"
#include "insmos/refinement.hpp"
#include "insmos/scan_window.hpp"
#include "insmos/nn/thread_pool.hpp"

namespace insmos {

namespace {

using Clock = std::chrono::steady_clock;

double ms_since(Clock::time_point t) {
  return std::chrono::duration<double, std::milli>(Clock::now() - t).count();
}

// Every box answered is finite with a positive size. A network fed inputs far outside its
// training range (intensities of 1e6 and more) overflows and decodes boxes with NaN/Inf fields;
// such a box is no detection, so it goes before the refinement and the point owners see it.
bool well_formed(const Box& b) {
  return b.center.allFinite() && b.size.allFinite() && (b.size.array() > 0).all() && std::isfinite(b.yaw) &&
         std::isfinite(b.score);
}

void drop_malformed_boxes(std::vector<Box>& boxes) {
  boxes.erase(std::remove_if(boxes.begin(), boxes.end(), [](const Box& b) { return !well_formed(b); }), boxes.end());
}

// The model's window with SegmenterConfig::n_scans in place of its length.
WindowConfig window_config(const SegmenterConfig& c, const Model& model) {
  WindowConfig window = model.info().window;
  if (c.n_scans) window.n_scans = *c.n_scans;
  if (window.n_scans < 1)
    throw std::invalid_argument("Segmenter: n_scans must be >= 1, got " + std::to_string(window.n_scans));
  check_window(model.config().motion_net, window.n_scans);  // a causal model's reach (the override too)
  return window;
}

}  // namespace

struct Segmenter::Impl {
  SegmenterConfig config;
  Model model;
  ThreadPool pool;
  Network network;
  ScanWindow window;
  Refiner refiner;
  IntensityRange intensity;
  MinBoxScore min_box_score;

  explicit Impl(const SegmenterConfig& c)
      : config(c),
        model(c.model_path),
        pool(c.num_threads),
        network(model, &pool),
        window(window_config(c, model), model.config().motion_net.odometry_voxel()),
        refiner(apply_overrides(c.refinement, model.info().refinement)),
        intensity(c.intensity),
        min_box_score(apply_min_box_score(c.min_box_score, model.info().min_box_score)) {
    network.set_pruning(c.prune);
    network.set_streaming(c.stream);
  }

  // A scan into the window, as process() and remember() take it.
  struct Accepted {
    std::vector<uint8_t> valid;
    bool history_reset = false;
    std::optional<float> intensity_divisor_decided;
  };
  Accepted accept(const PointsXYZI& points, const Eigen::Isometry3d& pose, double stamp) {
    Accepted a;
    const long resets = window.reset_count();
    PointsXYZI scaled = points;
    IntensityRange next = intensity;  // committed once the scan is accepted
    if (next.normalise(scaled)) a.intensity_divisor_decided = next.divisor();
    a.valid = window.push(scaled, pose, stamp, &pool);  // throws before any change
    intensity = next;
    a.history_reset = window.reset_count() != resets;
    if (a.history_reset) refiner.reset();
    return a;
  }
};

Segmenter::Segmenter(const SegmenterConfig& config) : impl_(std::make_unique<Impl>(config)) {}
Segmenter::~Segmenter() = default;

void Segmenter::reset() {
  impl_->window.clear();
  impl_->network.reset_stream();
  impl_->refiner.reset();
}

void Segmenter::set_refinement(const RefinementConfig& refinement) {
  validate_refinement(refinement);
  impl_->refiner.set_config(refinement);
}
const RefinementConfig& Segmenter::refinement() const { return impl_->refiner.config(); }
std::size_t Segmenter::refinement_history_size() const { return impl_->refiner.history().size(); }
void Segmenter::set_min_box_score(const MinBoxScore& min_score) {
  validate_min_box_score(min_score);
  impl_->min_box_score = min_score;
}
const MinBoxScore& Segmenter::min_box_score() const { return impl_->min_box_score; }
const ModelInfo& Segmenter::model_info() const { return impl_->model.info(); }
int Segmenter::n_scans() const { return impl_->window.n_scans(); }
int Segmenter::num_threads() const { return impl_->pool.size(); }
bool Segmenter::streams() const { return impl_->network.streams(); }

RememberedScan Segmenter::remember(const PointsXYZI& points, const Eigen::Isometry3d& pose, double stamp) {
  Impl& s = *impl_;
  const Clock::time_point t0 = Clock::now();
  const Impl::Accepted a = s.accept(points, pose, stamp);
  RememberedScan r;
  r.history_reset = a.history_reset;
  r.intensity_divisor_decided = a.intensity_divisor_decided;
  r.invalid_points = static_cast<std::size_t>(std::count(a.valid.begin(), a.valid.end(), uint8_t{0}));
  // The windowed pass reads the window afresh every scan: nothing else to keep.
  if (s.network.streams()) s.network.remember(s.window.window(&s.pool));
  r.ms = ms_since(t0);
  return r;
}

SegmentationResult Segmenter::process(const PointsXYZI& points, const Eigen::Isometry3d& pose, double stamp) {
  Impl& s = *impl_;
  const Clock::time_point t0 = Clock::now();
  SegmentationResult result;

  // ---- window
  const Impl::Accepted accepted = s.accept(points, pose, stamp);
  const std::vector<uint8_t>& valid = accepted.valid;
  result.history_reset = accepted.history_reset;
  result.intensity_divisor_decided = accepted.intensity_divisor_decided;
  const Window window = s.window.window(&s.pool);
  result.window_scans = window.scans;
  const double window_ms = ms_since(t0);

  // ---- network (run on an empty current scan too, like the Python side: the past scans still
  // make a window, the detector sees no point)
  NetworkOutput out = s.network.forward(window);
  const int64_t n_current = window.n_current;
  if (out.logits.rows() != n_current) {
    throw std::logic_error("Segmenter: the network answered " + std::to_string(out.logits.rows()) + " points of " +
                           std::to_string(n_current));
  }
  result.timings.window = window_ms + out.input_ms;
  result.timings.network_input = out.input_ms;
  result.timings.motion_net = out.motion_net_ms;
  result.timings.detector = out.detector_ms;
  result.timings.fusion = out.fusion_ms;
  result.network_stages = std::move(out.stage_ms);
  drop_malformed_boxes(out.boxes);

  // ---- labels, refinement, instances
  const Clock::time_point t2 = Clock::now();
  Decided decided = decide(s.model.info().decision, out.logits, out.motion_logits);
  const std::vector<uint8_t>& net_moving = decided.moving;
  const std::vector<float>& prob = decided.probability;
  const Eigen::Matrix4d pose_matrix = pose.matrix();
  std::vector<uint8_t> moving;
  std::vector<uint8_t> box_moving(out.boxes.size(), 0);
  if (s.config.refine) {
    // Only full windows teach the history (refinement.hpp).
    const bool full_window = window.scans == s.window.n_scans();
    RefinementOutput refined = s.refiner(window.points, net_moving, prob, out.boxes, pose_matrix, full_window);
    moving = std::move(refined.moving);
    box_moving = std::move(refined.box_moving);
  } else {
    moving = net_moving;
  }
  // Publication (box_filter.hpp): the refinement above saw every box; the boxes answered, and
  // so the instances of the points, are those at or above their class's min_box_score.
  result.boxes.reserve(out.boxes.size());
  for (std::size_t k = 0; k < out.boxes.size(); ++k) {
    if (!published(out.boxes[k], s.min_box_score)) {
      ++result.boxes_below_min_score;
      continue;
    }
    result.boxes.push_back(out.boxes[k]);
    result.boxes.back().moving = box_moving[k] != 0;
  }
  const std::vector<int32_t> owner =
      points_in_boxes(window.points, result.boxes, s.refiner.config().z_lift, n_current);

  // ---- every input point answered (invalid ones static, probability 0, no instance)
  const std::size_t n = valid.size();
  result.valid = valid;
  result.moving.assign(n, 0);
  result.network_moving.assign(n, 0);
  result.probability.assign(n, 0.0f);
  result.instance.assign(n, 0);
  std::size_t r = 0;
  for (std::size_t i = 0; i < n; ++i) {
    if (!valid[i]) {
      ++result.invalid_points;
      continue;
    }
    result.moving[i] = moving[r];
    result.network_moving[i] = net_moving[r];
    result.probability[i] = prob[r];
    result.instance[i] = owner[r] + 1;
    ++r;
  }
  result.timings.refinement = ms_since(t2);
  result.timings.total = ms_since(t0);
  return result;
}

}  // namespace insmos
