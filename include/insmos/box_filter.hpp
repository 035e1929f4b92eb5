// Which detected boxes a front end shows: per class a minimum score (issue 16: most boxes on real
// scans were weak ones on walls, poles and vegetation). The model's config.detector.min_box_score
// (chosen on validation data by `train.py calibrate`, docs/TRAINING.md) is the default;
// SegmenterConfig::min_box_score overrides it class by class. Mirrors publication_mask of
// training/insmos_train/segmenter.py. ROS-free.
//
// A publication filter, applied after the refinement: the refinement (its rules and its history)
// sees every box, so the moving labels are those calibrate scored; what changes is the boxes a
// scan answers and the per-point instance ids, which refer to the answered boxes only.
#pragma once

#include <array>
#include <optional>
#include <string>

#include "insmos/types.hpp"  // Box, ObjectClass, kNumObjectClasses

namespace insmos {

/// Per class (index = ObjectClass), the score a box needs to be answered: score >= it. 0 answers
/// every box the detector keeps (its own score_threshold still applies before).
using MinBoxScore = std::array<double, kNumObjectClasses>;
/// Per class an override of a model's value; unset ones keep it.
using MinBoxScoreOverrides = std::array<std::optional<double>, kNumObjectClasses>;

/// "min_box_score_car", "min_box_score_pedestrian", "min_box_score_cyclist": the ROS parameter
/// of a class (class_name() in lower case).
std::string min_box_score_parameter(ObjectClass cls);

/// std::invalid_argument "min_box_score_car: expected a value in [0, 1], got V" for the first
/// class out of range (NaN included).
void validate_min_box_score(const MinBoxScore& min_score);

/// `base` with every set override in place, validated.
MinBoxScore apply_min_box_score(const MinBoxScoreOverrides& overrides, MinBoxScore base);

/// The box is answered: its score is at or above its class's minimum (compared in double).
inline bool published(const Box& box, const MinBoxScore& min_score) {
  return box.score >= min_score[static_cast<std::size_t>(box.cls)];
}

}  // namespace insmos
