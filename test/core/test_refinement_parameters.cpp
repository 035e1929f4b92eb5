// The table of refinement parameters (refinement_parameters.def): the struct, the rows, the range
// checks and the one way to override (by name).
#include <set>
#include <stdexcept>
#include <string>

#include <gtest/gtest.h>

#include "insmos/refinement.hpp"

namespace insmos {
namespace {

std::string error_of(const RefinementOverrides& overrides) {
  try {
    apply_overrides(overrides, RefinementConfig{});
  } catch (const std::invalid_argument& e) {
    return e.what();
  }
  return "";
}

TEST(RefinementParameters, EveryRowIsAMemberWithItsDefaultInItsRange) {
  const RefinementConfig defaults;
  std::set<std::string> names;
  for (const RefinementParameter& p : refinement_parameters()) {
    EXPECT_TRUE(names.insert(p.name).second) << p.name;
    EXPECT_EQ(p.get(defaults), p.default_value) << p.name;
    EXPECT_LE(p.low, p.default_value) << p.name;
    EXPECT_GE(p.high, p.default_value) << p.name;
    EXPECT_EQ(p.integer, p.count != nullptr) << p.name;
    EXPECT_EQ(p.integer, p.real == nullptr) << p.name;
    EXPECT_EQ(find_refinement_parameter(p.name), &p);
    EXPECT_NE(std::string(p.doc), "");
  }
  EXPECT_EQ(names, (std::set<std::string>{"alpha0", "alpha1", "beta0", "beta1", "theta0", "theta1", "z_lift",
                                          "match_xy", "match_z", "match_size", "alpha_static"}));
  EXPECT_EQ(find_refinement_parameter("alhpa0"), nullptr);
  // the paper's values
  EXPECT_EQ(defaults.alpha0, 0.6);
  EXPECT_EQ(defaults.beta0, 1e-5);
  EXPECT_EQ(defaults.theta1, 3);
  EXPECT_EQ(defaults.alpha_static, 0.0);
}

TEST(RefinementParameters, OverridesByNameOverTheBase) {
  RefinementConfig base;
  base.alpha1 = 0.35;
  base.theta0 = 8;
  const RefinementConfig r = apply_overrides({{"alpha0", 0.7}, {"theta0", 4}, {"alpha_static", 0.4}}, base);
  EXPECT_DOUBLE_EQ(r.alpha0, 0.7);
  EXPECT_DOUBLE_EQ(r.alpha1, 0.35);  // not given: the base's
  EXPECT_EQ(r.theta0, 4);
  EXPECT_DOUBLE_EQ(r.alpha_static, 0.4);
  EXPECT_EQ(r.theta1, base.theta1);
  EXPECT_NO_THROW(apply_overrides({}, base));
}

TEST(RefinementParameters, BadValuesNameTheParameterAndTheRange) {
  EXPECT_EQ(error_of({{"alpha0", 1.5}}), "alpha0: expected a value in [0, 1], got 1.5");
  EXPECT_EQ(error_of({{"theta1", -1}}), "theta1: expected a value in [0, 1000], got -1");
  EXPECT_EQ(error_of({{"match_xy", -0.1}}), "match_xy: expected a value in [0, 100], got -0.1");
  EXPECT_EQ(error_of({{"beta1", 2.5}}), "beta1: expected an integer, got 2.5");
  EXPECT_EQ(error_of({{"alhpa0", 0.5}}), "alhpa0: not a refinement parameter");
  RefinementConfig odd;
  odd.beta0 = 2;  // e.g. an odd model value
  EXPECT_THROW(validate_refinement(odd), std::invalid_argument);
  EXPECT_THROW(apply_overrides({}, odd), std::invalid_argument);
  EXPECT_NO_THROW(validate_refinement(RefinementConfig{}));
}

}  // namespace
}  // namespace insmos
