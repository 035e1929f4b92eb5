#include "insmos/box_filter.hpp"

#include <cctype>
#include <cmath>
#include <sstream>
#include <stdexcept>

namespace insmos {

std::string min_box_score_parameter(ObjectClass cls) {
  std::string name = class_name(cls);
  for (char& c : name) c = static_cast<char>(std::tolower(static_cast<unsigned char>(c)));
  return "min_box_score_" + name;
}

void validate_min_box_score(const MinBoxScore& min_score) {
  for (std::size_t k = 0; k < kNumObjectClasses; ++k) {
    const double v = min_score[k];
    if (!(v >= 0.0 && v <= 1.0)) {  // NaN fails too
      std::ostringstream what;
      what << min_box_score_parameter(static_cast<ObjectClass>(k)) << ": expected a value in [0, 1], got " << v;
      throw std::invalid_argument(what.str());
    }
  }
}

MinBoxScore apply_min_box_score(const MinBoxScoreOverrides& overrides, MinBoxScore base) {
  for (std::size_t k = 0; k < kNumObjectClasses; ++k)
    if (overrides[k]) base[k] = *overrides[k];
  validate_min_box_score(base);
  return base;
}

}  // namespace insmos
