// The decision rule (docs/TRAINING.md, "Calibration"); mirrors training/insmos_train/decision.py.
#include "insmos/decision.hpp"

#include <algorithm>
#include <cmath>
#include <cstdio>
#include <stdexcept>
#include <string>

namespace insmos {

void validate(const DecisionConfig& c) {
  if (!(c.moving_threshold >= 0.0 && c.moving_threshold < 1.0))
    throw std::invalid_argument("decision.moving_threshold must be in [0, 1), got " + std::to_string(c.moving_threshold));
  if (!(c.motion_head_weight >= 0.0 && c.motion_head_weight <= 1.0))
    throw std::invalid_argument("decision.motion_head_weight must be in [0, 1], got " +
                                std::to_string(c.motion_head_weight));
  if (c.rule == DecisionConfig::Rule::kArgmax && c.motion_head_weight != 0.0)
    throw std::invalid_argument("decision.motion_head_weight needs rule 'threshold' (argmax reads the final head only)");
}

std::string describe(const DecisionConfig& c) {
  if (c.rule == DecisionConfig::Rule::kArgmax) return "argmax";
  char text[96];
  std::snprintf(text, sizeof text, "p > %.3g, motion head weight %.3g", c.moving_threshold, c.motion_head_weight);
  return text;
}

float head_probability(const float* l) {
  const float m = std::max(std::max(l[0], l[1]), l[2]);
  const float e0 = std::exp(l[0] - m), e1 = std::exp(l[1] - m), e2 = std::exp(l[2] - m);
  float s = e0 + e1;
  s = s + e2;
  const float r = 1.0f / s;
  return e2 * r;
}

bool argmax_moving(const float* l) { return l[2] > l[0] && l[2] > l[1]; }

Decided decide(const DecisionConfig& c, const Logits& logits, const Logits& motion_logits) {
  const Eigen::Index n = logits.rows();
  const bool mix = c.rule == DecisionConfig::Rule::kThreshold && c.motion_head_weight != 0.0;
  if (mix && motion_logits.rows() != n)
    throw std::invalid_argument("decide: " + std::to_string(n) + " final-head rows but " +
                                std::to_string(motion_logits.rows()) + " MotionNet rows");
  // decision.py computes (1 - w) * p + w * p_motion in float32 with w a float32 scalar; this file
  // is compiled with -ffp-contract=off so no fused multiply-add changes the rounding.
  const float w = static_cast<float>(c.motion_head_weight);
  const float keep = 1.0f - w;
  const float threshold = static_cast<float>(c.moving_threshold);
  Decided out;
  out.moving.resize(static_cast<std::size_t>(n));
  out.probability.resize(static_cast<std::size_t>(n));
  for (Eigen::Index i = 0; i < n; ++i) {
    const float* l = logits.data() + 3 * i;
    float p = head_probability(l);
    if (mix) p = keep * p + w * head_probability(motion_logits.data() + 3 * i);
    const auto k = static_cast<std::size_t>(i);
    out.probability[k] = p;
    out.moving[k] = c.rule == DecisionConfig::Rule::kArgmax ? argmax_moving(l) : p > threshold;
  }
  return out;
}

}  // namespace insmos
