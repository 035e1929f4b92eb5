#include "refinement_params.hpp"

#include <cstdio>
#include <optional>
#include <set>

#include <dynamic_reconfigure/Config.h>

namespace insmos::ros1 {
namespace {

// The diagnostics' grouped entries (kept as the e2e test and existing dashboards read them).
const std::vector<std::vector<std::string>>& diagnostic_groups() {
  static const std::vector<std::vector<std::string>> groups = {
      {"alpha0", "alpha1", "beta0", "beta1", "theta0", "theta1"},
      {"z_lift", "match_xy", "match_z", "match_size"},
  };
  return groups;
}

std::string value_text(const RefinementParameter& p, const RefinementConfig& r) {
  char buffer[64];
  if (p.integer) {
    std::snprintf(buffer, sizeof buffer, "%d", r.*p.count);
  } else {
    std::snprintf(buffer, sizeof buffer, "%g", r.*p.real);
  }
  return buffer;
}

const RefinementParameter& parameter(const std::string& name) {
  const RefinementParameter* p = find_refinement_parameter(name);
  if (!p) throw std::logic_error("refinement_params: '" + name + "' is not in the core's table");
  return *p;
}

/// The class whose min_box_score parameter this is, if it is one.
std::optional<std::size_t> min_box_score_class(const std::string& name) {
  for (std::size_t k = 0; k < kNumObjectClasses; ++k)
    if (name == min_box_score_parameter(static_cast<ObjectClass>(k))) return k;
  return std::nullopt;
}

}  // namespace

InsMOSConfig to_reconfigure(const LiveSettings& settings) {
  InsMOSConfig config = InsMOSConfig::__getDefault__();
  dynamic_reconfigure::Config message;
  config.__toMessage__(message);
  for (auto& d : message.doubles) {
    const std::optional<std::size_t> cls = min_box_score_class(d.name);
    d.value = cls ? settings.min_box_score[*cls] : parameter(d.name).get(settings.refinement);
  }
  for (auto& i : message.ints) i.value = static_cast<int>(parameter(i.name).get(settings.refinement));
  config.__fromMessage__(message);
  return config;
}

RefinementOverrides reconfigure_values(const InsMOSConfig& config) {
  dynamic_reconfigure::Config message;
  config.__toMessage__(message);
  RefinementOverrides values;
  for (const auto& d : message.doubles)
    if (!min_box_score_class(d.name)) values[d.name] = d.value;
  for (const auto& i : message.ints) values[i.name] = i.value;
  return values;
}

LiveSettings from_reconfigure(const InsMOSConfig& config) {
  dynamic_reconfigure::Config message;
  config.__toMessage__(message);
  LiveSettings settings;
  settings.refinement = apply_overrides(reconfigure_values(config), RefinementConfig{});
  for (const auto& d : message.doubles)
    if (const std::optional<std::size_t> cls = min_box_score_class(d.name)) settings.min_box_score[*cls] = d.value;
  validate_min_box_score(settings.min_box_score);
  return settings;
}

std::vector<std::pair<std::string, std::string>> refinement_diagnostics(const RefinementConfig& refinement) {
  std::vector<std::pair<std::string, std::string>> entries;
  std::set<std::string> grouped;
  for (const std::vector<std::string>& group : diagnostic_groups()) {
    std::string key = "refinement", value;
    for (const std::string& name : group) {
      key += " " + name;
      value += (value.empty() ? "" : " ") + value_text(parameter(name), refinement);
      grouped.insert(name);
    }
    entries.emplace_back(key, value);
  }
  for (const RefinementParameter& p : refinement_parameters())
    if (!grouped.count(p.name)) entries.emplace_back(std::string("refinement ") + p.name, value_text(p, refinement));
  return entries;
}

}  // namespace insmos::ros1
