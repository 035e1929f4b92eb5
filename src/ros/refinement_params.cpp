#include "refinement_params.hpp"

#include <cstdio>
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

}  // namespace

InsMOSConfig to_reconfigure(const RefinementConfig& refinement) {
  InsMOSConfig config = InsMOSConfig::__getDefault__();
  dynamic_reconfigure::Config message;
  config.__toMessage__(message);
  for (auto& d : message.doubles) d.value = parameter(d.name).get(refinement);
  for (auto& i : message.ints) i.value = static_cast<int>(parameter(i.name).get(refinement));
  config.__fromMessage__(message);
  return config;
}

RefinementOverrides reconfigure_values(const InsMOSConfig& config) {
  dynamic_reconfigure::Config message;
  config.__toMessage__(message);
  RefinementOverrides values;
  for (const auto& d : message.doubles) values[d.name] = d.value;
  for (const auto& i : message.ints) values[i.name] = i.value;
  return values;
}

RefinementConfig from_reconfigure(const InsMOSConfig& config) {
  return apply_overrides(reconfigure_values(config), RefinementConfig{});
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
