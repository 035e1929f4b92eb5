// The table of refinement parameters (include/insmos/refinement_parameters.def) as data.
#include <cmath>
#include <sstream>
#include <stdexcept>

#include "insmos/refinement.hpp"

namespace insmos {

namespace {

RefinementParameter row(const char* name, double RefinementConfig::*member, double default_value, double low,
                        double high, bool optional, const char* doc) {
  return {name, false, default_value, low, high, optional, doc, member, nullptr};
}
RefinementParameter row(const char* name, int RefinementConfig::*member, double default_value, double low,
                        double high, bool optional, const char* doc) {
  return {name, true, default_value, low, high, optional, doc, nullptr, member};
}

std::string number_text(double v) {
  std::ostringstream out;
  out << v;
  return out.str();
}

}  // namespace

const std::vector<RefinementParameter>& refinement_parameters() {
  static const std::vector<RefinementParameter> table = {
#define INSMOS_REFINEMENT_PARAMETER(name, type, default_value, low, high, optional, doc) \
  row(#name, &RefinementConfig::name, default_value, low, high, optional, doc),
#include "insmos/refinement_parameters.def"
#undef INSMOS_REFINEMENT_PARAMETER
  };
  return table;
}

const RefinementParameter* find_refinement_parameter(const std::string& name) {
  for (const RefinementParameter& p : refinement_parameters())
    if (name == p.name) return &p;
  return nullptr;
}

double RefinementParameter::get(const RefinementConfig& config) const {
  return integer ? static_cast<double>(config.*count) : config.*real;
}

void RefinementParameter::set(RefinementConfig& config, double value) const {
  if (!(value >= low && value <= high)) {
    throw std::invalid_argument(std::string(name) + ": expected a value in [" + number_text(low) + ", " +
                                number_text(high) + "], got " + number_text(value));
  }
  if (integer) {
    if (value != std::floor(value))
      throw std::invalid_argument(std::string(name) + ": expected an integer, got " + number_text(value));
    config.*count = static_cast<int>(value);
  } else {
    config.*real = value;
  }
}

void validate_refinement(const RefinementConfig& config) {
  RefinementConfig copy = config;
  for (const RefinementParameter& p : refinement_parameters()) p.set(copy, p.get(config));
}

RefinementConfig apply_overrides(const RefinementOverrides& overrides, RefinementConfig base) {
  for (const auto& [name, value] : overrides) {
    const RefinementParameter* p = find_refinement_parameter(name);
    if (!p) throw std::invalid_argument(name + ": not a refinement parameter");
    p->set(base, value);
  }
  validate_refinement(base);
  return base;
}

}  // namespace insmos
