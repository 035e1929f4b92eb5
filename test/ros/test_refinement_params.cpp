// The ROS layer's view of the core's refinement table: dynamic_reconfigure (cfg/InsMOS.cfg is
// generated from the table) and the diagnostics.
#include "refinement_params.hpp"

#include <string>

#include <dynamic_reconfigure/Config.h>
#include <gtest/gtest.h>

namespace insmos::ros1 {
namespace {

TEST(RefinementParams, TheCfgIsTheTable) {
  const RefinementOverrides defaults = reconfigure_values(InsMOSConfig::__getDefault__());
  const RefinementOverrides low = reconfigure_values(InsMOSConfig::__getMin__());
  const RefinementOverrides high = reconfigure_values(InsMOSConfig::__getMax__());
  EXPECT_EQ(defaults.size(), refinement_parameters().size());
  for (const RefinementParameter& p : refinement_parameters()) {
    ASSERT_EQ(defaults.count(p.name), 1u) << p.name;
    EXPECT_EQ(defaults.at(p.name), p.default_value) << p.name;
    EXPECT_EQ(low.at(p.name), p.low) << p.name;
    EXPECT_EQ(high.at(p.name), p.high) << p.name;
  }
}

TEST(RefinementParams, ReconfigureRoundTrip) {
  LiveSettings live;
  RefinementConfig& r = live.refinement;
  r.alpha0 = 0.45;
  r.theta1 = 2;
  r.alpha_static = 0.5;
  live.min_box_score = {0.35, 0.4, 0.05};
  const InsMOSConfig c = to_reconfigure(live);
  EXPECT_DOUBLE_EQ(c.alpha0, 0.45);
  EXPECT_EQ(c.theta1, 2);
  EXPECT_DOUBLE_EQ(c.min_box_score_pedestrian, 0.4);
  const LiveSettings back = from_reconfigure(c);
  for (const RefinementParameter& p : refinement_parameters())
    EXPECT_EQ(p.get(back.refinement), p.get(r)) << p.name;
  EXPECT_EQ(back.min_box_score, live.min_box_score);
  InsMOSConfig bad = c;
  bad.beta0 = 3;  // a hand-made config: the .cfg's clamp never gives this
  EXPECT_THROW(from_reconfigure(bad), std::invalid_argument);
  bad = c;
  bad.min_box_score_cyclist = 1.5;
  EXPECT_THROW(from_reconfigure(bad), std::invalid_argument);
}

TEST(RefinementParams, TheCfgHasEveryClassMinBoxScore) {
  // cfg/InsMOS.cfg lists the class names itself: they must be min_box_score_parameter()'s, in [0, 1].
  dynamic_reconfigure::Config low, high;
  InsMOSConfig::__getMin__().__toMessage__(low);
  InsMOSConfig::__getMax__().__toMessage__(high);
  for (std::size_t k = 0; k < kNumObjectClasses; ++k) {
    const std::string name = min_box_score_parameter(static_cast<ObjectClass>(k));
    auto find = [&](const dynamic_reconfigure::Config& m) {
      for (const auto& d : m.doubles)
        if (d.name == name) return d.value;
      ADD_FAILURE() << "cfg/InsMOS.cfg has no double " << name;
      return -1.0;
    };
    EXPECT_EQ(find(low), 0.0) << name;
    EXPECT_EQ(find(high), 1.0) << name;
  }
}

TEST(RefinementParams, DiagnosticsKeepTheirKeys) {
  RefinementConfig r;
  const auto entries = refinement_diagnostics(r);
  ASSERT_EQ(entries.size(), 3u);
  EXPECT_EQ(entries[0].first, "refinement alpha0 alpha1 beta0 beta1 theta0 theta1");
  EXPECT_EQ(entries[0].second, "0.6 0.3 1e-05 5 5 3");
  EXPECT_EQ(entries[1].first, "refinement z_lift match_xy match_z match_size");
  EXPECT_EQ(entries[1].second, "0.03 1 0.5 0.3");
  EXPECT_EQ(entries[2].first, "refinement alpha_static");
  EXPECT_EQ(entries[2].second, "0");
}

}  // namespace
}  // namespace insmos::ros1
