// The refinement's thresholds in the ROS layer, row by row of the core's table
// (include/insmos/refinement_parameters.def): dynamic_reconfigure's config (cfg/InsMOS.cfg is
// generated from the same table) and the diagnostics' entries. Tested without a master
// (test/ros/test_refinement_params.cpp).
#pragma once

#include <string>
#include <utility>
#include <vector>

#include <insmos/InsMOSConfig.h>

#include "insmos/refinement.hpp"

namespace insmos::ros1 {

/// The thresholds as dynamic_reconfigure's config.
InsMOSConfig to_reconfigure(const RefinementConfig& refinement);

/// dynamic_reconfigure's values by name (every parameter of the .cfg).
RefinementOverrides reconfigure_values(const InsMOSConfig& config);

/// The thresholds dynamic_reconfigure asks for; std::invalid_argument naming the first one out of
/// its range (the .cfg's ranges are the table's, so only a hand-made config can be).
RefinementConfig from_reconfigure(const InsMOSConfig& config);

/// The diagnostics' entries, key -> value: the thresholds of rules 1-3 and the geometry each in
/// one entry ("refinement alpha0 alpha1 beta0 beta1 theta0 theta1" -> "0.6 0.3 1e-05 5 5 3",
/// "refinement z_lift match_xy match_z match_size"), every other parameter of the table in one of
/// its own ("refinement alpha_static" -> "0").
std::vector<std::pair<std::string, std::string>> refinement_diagnostics(const RefinementConfig& refinement);

}  // namespace insmos::ros1
