// How per-point logits become moving labels (docs/TRAINING.md, "Calibration");
// mirrors training/insmos_train/decision.py.
//
// argmax (the paper): moving where the moving logit is the largest.
// threshold: p = (1 - w) * softmax(logits)[2] + w * softmax(motion_logits)[2]; moving <=> p > t,
// with t = moving_threshold and w = motion_head_weight, both chosen on validation data by
// `train.py calibrate`. The refinement's beta0 reads the same p.
#pragma once

#include <cstdint>
#include <string>
#include <vector>

#include <Eigen/Core>

namespace insmos {

/// Per-point (unlabeled, static, moving) logits of one head, a row per point.
using Logits = Eigen::Matrix<float, Eigen::Dynamic, 3, Eigen::RowMajor>;

struct DecisionConfig {
  enum class Rule { kArgmax, kThreshold };
  Rule rule = Rule::kArgmax;
  double moving_threshold = 0.5;   // in [0, 1)
  double motion_head_weight = 0.0;  // in [0, 1]; 0 with argmax
};

/// Throws std::invalid_argument naming the field when the config is out of range (as Decision's
/// checks in decision.py).
void validate(const DecisionConfig& config);

/// "argmax" or "p > 0.75, motion head weight 0.5": for logs and diagnostics.
std::string describe(const DecisionConfig& config);

/// softmax(l)[2] of one head in float32, in PyTorch's CPU order (max, exp(x - max), sum in order,
/// times the reciprocal); its vectorised exp may differ from std::exp by an ulp.
float head_probability(const float* l);

/// argmax == 2 with the first maximum winning (0, 0, 0 is static).
bool argmax_moving(const float* l);

struct Decided {
  std::vector<uint8_t> moving;      // per row
  std::vector<float> probability;   // per row, what the refinement's beta0 reads
};

Decided decide(const DecisionConfig& config, const Logits& logits, const Logits& motion_logits);

}  // namespace insmos
