// The settings dynamic_reconfigure changes at run time, in the ROS layer: the refinement's
// thresholds, row by row of the core's table (include/insmos/refinement_parameters.def;
// cfg/InsMOS.cfg is generated from the same table), and the per-class min_box_score
// (include/insmos/box_filter.hpp); their dynamic_reconfigure config and the diagnostics' entries.
// Tested without a master (test/ros/test_refinement_params.cpp).
#pragma once

#include <string>
#include <utility>
#include <vector>

#include <insmos/InsMOSConfig.h>

#include "insmos/box_filter.hpp"
#include "insmos/refinement.hpp"

namespace insmos::ros1 {

/// What dynamic_reconfigure changes, from the next scan on.
struct LiveSettings {
  RefinementConfig refinement;
  MinBoxScore min_box_score{};
};

/// The settings as dynamic_reconfigure's config.
InsMOSConfig to_reconfigure(const LiveSettings& settings);

/// dynamic_reconfigure's refinement values by name (every refinement parameter of the .cfg).
RefinementOverrides reconfigure_values(const InsMOSConfig& config);

/// The settings dynamic_reconfigure asks for; std::invalid_argument naming the first one out of
/// its range (the .cfg's ranges are the tables', so only a hand-made config can be).
LiveSettings from_reconfigure(const InsMOSConfig& config);

/// The diagnostics' entries, key -> value: the thresholds of rules 1-3 and the geometry each in
/// one entry ("refinement alpha0 alpha1 beta0 beta1 theta0 theta1" -> "0.6 0.3 1e-05 5 5 3",
/// "refinement z_lift match_xy match_z match_size"), every other parameter of the table in one of
/// its own ("refinement alpha_static" -> "0").
std::vector<std::pair<std::string, std::string>> refinement_diagnostics(const RefinementConfig& refinement);

}  // namespace insmos::ros1
