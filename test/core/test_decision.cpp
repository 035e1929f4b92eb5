// The decision rule (docs/TRAINING.md, "Calibration"): argmax, and the threshold on the (two-head) moving probability.
#include <gtest/gtest.h>

#include <array>
#include <cmath>
#include <initializer_list>
#include <stdexcept>
#include <vector>

#include "insmos/decision.hpp"

using insmos::decide;
using insmos::DecisionConfig;
using insmos::Logits;

namespace {

Logits rows(std::initializer_list<std::array<float, 3>> r) {
  Logits l(static_cast<Eigen::Index>(r.size()), 3);
  Eigen::Index i = 0;
  for (const auto& x : r) l.row(i++) << x[0], x[1], x[2];
  return l;
}

}  // namespace

TEST(Decision, ArgmaxIsThePapersRuleWithTheFirstMaximumWinning) {
  const Logits l = rows({{0, 0, 0}, {0, 1, 1}, {0, 0, 1}, {2, 0, 1}, {-1, -1, 0.5f}});
  const auto d = decide(DecisionConfig{}, l, Logits(0, 3));  // MotionNet's head is not read
  EXPECT_EQ(d.moving, (std::vector<uint8_t>{0, 0, 1, 0, 1}));
  EXPECT_NEAR(d.probability[0], 1.0f / 3.0f, 1e-7);
  // (0.3, 0.3, 0.4)-like rows are moving by argmax although p < 0.5.
  const auto close = decide(DecisionConfig{}, rows({{0, 0, 0.3f}}), Logits(0, 3));
  EXPECT_TRUE(close.moving[0]);
  EXPECT_LT(close.probability[0], 0.5f);
}

TEST(Decision, ThresholdOnTheFinalHead) {
  DecisionConfig c;
  c.rule = DecisionConfig::Rule::kThreshold;
  c.moving_threshold = 0.7;
  const Logits l = rows({{0, 0, 1}, {0, 0, 2}, {0, 0, 3}});  // p = 0.576, 0.787, 0.909
  const auto d = decide(c, l, Logits(0, 3));
  EXPECT_EQ(d.moving, (std::vector<uint8_t>{0, 1, 1}));
  EXPECT_NEAR(d.probability[1], std::exp(2.0) / (2 + std::exp(2.0)), 1e-6);
}

TEST(Decision, TwoHeadMeanAndItsProbabilityFeedsTheRefinement) {
  DecisionConfig c;
  c.rule = DecisionConfig::Rule::kThreshold;
  c.moving_threshold = 0.6;
  c.motion_head_weight = 0.5;
  const Logits final_head = rows({{0, 0, 3}, {0, 0, 3}});
  const Logits motion_head = rows({{0, 0, 3}, {0, 3, 0}});
  const auto d = decide(c, final_head, motion_head);
  const float p_hi = insmos::head_probability(final_head.data());
  const float p_lo = insmos::head_probability(motion_head.data() + 3);
  EXPECT_FLOAT_EQ(d.probability[0], p_hi);
  EXPECT_FLOAT_EQ(d.probability[1], 0.5f * p_hi + 0.5f * p_lo);
  EXPECT_EQ(d.moving, (std::vector<uint8_t>{1, 0}));  // 0.909 vs (0.909 + 0.045) / 2 = 0.477
  EXPECT_THROW(decide(c, final_head, Logits(1, 3)), std::invalid_argument);
}

TEST(Decision, ValidateNamesTheField) {
  DecisionConfig c;
  c.motion_head_weight = 0.5;  // with argmax
  EXPECT_THROW(insmos::validate(c), std::invalid_argument);
  c.rule = DecisionConfig::Rule::kThreshold;
  EXPECT_NO_THROW(insmos::validate(c));
  c.moving_threshold = 0.75;
  EXPECT_EQ(insmos::describe(c), "p > 0.75, motion head weight 0.5");
  EXPECT_EQ(insmos::describe(DecisionConfig{}), "argmax");
  c.moving_threshold = -0.1;
  EXPECT_THROW(insmos::validate(c), std::invalid_argument);
}
