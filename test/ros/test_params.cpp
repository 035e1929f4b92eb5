#include "params.hpp"

#include <string>

#include <gtest/gtest.h>

namespace insmos::ros1 {
namespace {

const std::string kDefaultModel = "/share/insmos/models/default.json";

XmlRpc::XmlRpcValue empty_namespace() {
  XmlRpc::XmlRpcValue params;
  params.begin();  // makes it an empty struct, as getParam returns for a namespace
  return params;
}

// The ParameterError message of read_settings, or "" when it accepted the parameters.
std::string error_of(const XmlRpc::XmlRpcValue& params) {
  try {
    read_settings(params, kDefaultModel);
  } catch (const ParameterError& e) {
    return e.what();
  }
  return "";
}

TEST(Params, DefaultsWithoutParameters) {
  for (const XmlRpc::XmlRpcValue& params : {XmlRpc::XmlRpcValue(), empty_namespace()}) {
    const Settings s = read_settings(params, kDefaultModel);
    EXPECT_EQ(s.segmenter.model_path, kDefaultModel);
    EXPECT_FALSE(s.segmenter.n_scans.has_value());  // the model's
    EXPECT_EQ(s.segmenter.num_threads, 2);
    EXPECT_TRUE(s.segmenter.refine);
    EXPECT_TRUE(s.segmenter.refinement.empty());  // the model's thresholds
    EXPECT_EQ(s.node.odom_frame, "odom");
    EXPECT_EQ(s.node.intensity_field, "intensity");
    EXPECT_FLOAT_EQ(s.node.intensity_scale, 1.0f);
    EXPECT_DOUBLE_EQ(s.node.tf_timeout, 0.5);
    EXPECT_EQ(s.node.queue_size, 5);
    EXPECT_FLOAT_EQ(s.node.intensity_min, 0.0f);  // the widest range the core scales by itself
    EXPECT_FLOAT_EQ(s.node.intensity_max, 65535.0f);
    EXPECT_DOUBLE_EQ(s.node.diagnostic_period, 1.0);
    EXPECT_FALSE(s.node.deskew);  // off by default: scans run as they come
    EXPECT_DOUBLE_EQ(s.node.marker_view_distance, 60.0);
    for (const auto& v : s.segmenter.min_box_score) EXPECT_FALSE(v.has_value());  // the model's
    EXPECT_TRUE(s.unknown.empty());
  }
}

TEST(Params, MinBoxScorePerClassOverTheModels) {
  XmlRpc::XmlRpcValue p;
  p["min_box_score_car"] = 0.35;
  p["min_box_score_cyclist"] = 1;  // YAML "1"
  p["marker_view_distance"] = 25.0;
  const Settings s = read_settings(p, kDefaultModel);
  EXPECT_TRUE(s.unknown.empty());
  EXPECT_DOUBLE_EQ(s.node.marker_view_distance, 25.0);
  MinBoxScore model = {0.2, 0.3, 0.4};
  const MinBoxScore m = apply_min_box_score(s.segmenter.min_box_score, model);
  EXPECT_DOUBLE_EQ(m[0], 0.35);
  EXPECT_DOUBLE_EQ(m[1], 0.3);  // not given: the model's
  EXPECT_DOUBLE_EQ(m[2], 1.0);
  EXPECT_EQ(min_box_score_text(m), "0.35 0.3 1");
}

TEST(Params, EveryParameterIsRead) {
  XmlRpc::XmlRpcValue p;
  p["model"] = std::string("/tmp/m.json");
  p["n_scans"] = 6;
  p["num_threads"] = 1;
  p["refine"] = false;
  p["odom_frame"] = std::string("/map");
  p["intensity_field"] = std::string("reflectivity");
  p["intensity_scale"] = 1;  // an int where a double is expected is fine (YAML "1")
  p["tf_timeout"] = 0.25;
  p["queue_size"] = 3;
  p["diagnostic_period"] = 0.2;
  p["deskew"] = true;
  p["intensity_min"] = -1;
  p["intensity_max"] = 255.0;
  p["alpha0"] = 0.7;
  p["theta0"] = 4;
  p["match_size"] = 0.5;
  p["alpha_static"] = 0.4;
  p["use_sim_time"] = true;  // someone else's: not reported as unknown
  p["alhpa1"] = 0.1;         // a typo: reported
  const Settings s = read_settings(p, kDefaultModel);
  EXPECT_EQ(s.segmenter.model_path, "/tmp/m.json");
  EXPECT_EQ(s.segmenter.n_scans, 6);
  EXPECT_EQ(s.segmenter.num_threads, 1);
  EXPECT_FALSE(s.segmenter.refine);
  EXPECT_EQ(s.node.odom_frame, "map");  // tf2 frame ids have no leading slash
  EXPECT_EQ(s.node.intensity_field, "reflectivity");
  EXPECT_FLOAT_EQ(s.node.intensity_scale, 1.0f);
  EXPECT_DOUBLE_EQ(s.node.tf_timeout, 0.25);
  EXPECT_EQ(s.node.queue_size, 3);
  EXPECT_DOUBLE_EQ(s.node.diagnostic_period, 0.2);
  EXPECT_TRUE(s.node.deskew);
  EXPECT_FLOAT_EQ(s.node.intensity_min, -1.0f);
  EXPECT_FLOAT_EQ(s.node.intensity_max, 255.0f);
  EXPECT_EQ(s.unknown, std::vector<std::string>{"alhpa1"});

  RefinementConfig model;
  model.alpha1 = 0.35;
  model.theta0 = 8;
  const RefinementConfig r = apply_overrides(s.segmenter.refinement, model);
  EXPECT_DOUBLE_EQ(r.alpha0, 0.7);
  EXPECT_DOUBLE_EQ(r.alpha1, 0.35);  // not given: the model's
  EXPECT_EQ(r.theta0, 4);
  EXPECT_DOUBLE_EQ(r.match_size, 0.5);
  EXPECT_DOUBLE_EQ(r.alpha_static, 0.4);
  EXPECT_EQ(r.theta1, model.theta1);
}

TEST(Params, BadValuesNameTheParameter) {
  struct Case {
    const char* name;
    XmlRpc::XmlRpcValue value;
    const char* words;
  };
  const Case cases[] = {
      {"alpha0", XmlRpc::XmlRpcValue(1.5), "in [0, 1]"},
      {"alpha1", XmlRpc::XmlRpcValue(std::string("high")), "expected a number"},
      {"beta1", XmlRpc::XmlRpcValue(2.5), "expected an integer"},
      {"theta1", XmlRpc::XmlRpcValue(-1), "in [0, 1000]"},
      {"match_xy", XmlRpc::XmlRpcValue(-0.1), "in [0, 100]"},
      {"alpha_static", XmlRpc::XmlRpcValue(1.2), "in [0, 1]"},
      {"n_scans", XmlRpc::XmlRpcValue(0), "in [1, 100]"},
      {"num_threads", XmlRpc::XmlRpcValue(0), "in [1, 256]"},
      {"refine", XmlRpc::XmlRpcValue(1), "true or false"},
      {"deskew", XmlRpc::XmlRpcValue(std::string("yes")), "true or false"},
      {"tf_timeout", XmlRpc::XmlRpcValue(0.0), "> 0"},
      {"intensity_scale", XmlRpc::XmlRpcValue(-2.0), "in [1e-09, 1e+09]"},
      {"intensity_scale", XmlRpc::XmlRpcValue(1e300), "in [1e-09, 1e+09]"},  // beyond float
      {"intensity_max", XmlRpc::XmlRpcValue(-0.5), "above ~intensity_min"},
      {"intensity_min", XmlRpc::XmlRpcValue(3e38), "in [-1e+09, 1e+09]"},
      {"queue_size", XmlRpc::XmlRpcValue(0), "in [1, 1000]"},
      {"odom_frame", XmlRpc::XmlRpcValue(std::string("")), "frame id"},
      {"model", XmlRpc::XmlRpcValue(3), "expected a string"},
      {"diagnostic_period", XmlRpc::XmlRpcValue(0), "in [0.05, 3600]"},
      // Issue 18: 1e-7 spun a core publishing /diagnostics; 1e10 (>= 2^31 s) made
      // ros::WallDuration throw late in onInit and crashed the manager.
      {"diagnostic_period", XmlRpc::XmlRpcValue(1e-7), "in [0.05, 3600]"},
      {"diagnostic_period", XmlRpc::XmlRpcValue(1e10), "in [0.05, 3600]"},
      {"min_box_score_car", XmlRpc::XmlRpcValue(1.5), "in [0, 1]"},
      {"min_box_score_pedestrian", XmlRpc::XmlRpcValue(-0.1), "in [0, 1]"},
      {"min_box_score_cyclist", XmlRpc::XmlRpcValue(std::string("high")), "expected a number"},
      {"marker_view_distance", XmlRpc::XmlRpcValue(0.5), "in [1, 10000]"},
  };
  for (const Case& c : cases) {
    XmlRpc::XmlRpcValue p;
    p[c.name] = c.value;
    const std::string error = error_of(p);
    EXPECT_EQ(error.rfind(std::string("~") + c.name + ":", 0), 0u) << c.name << ": " << error;
    EXPECT_NE(error.find(c.words), std::string::npos) << c.name << ": " << error;
  }
}

TEST(Params, DiagnosticPeriodBoundsAreAccepted) {
  for (double period : {kMinDiagnosticPeriod, kMaxDiagnosticPeriod}) {
    XmlRpc::XmlRpcValue p;
    p["diagnostic_period"] = period;
    EXPECT_DOUBLE_EQ(read_settings(p, kDefaultModel).node.diagnostic_period, period);
  }
}

TEST(Params, LeadingSlashesAreStripped) {
  EXPECT_EQ(strip_leading_slash("/velodyne"), "velodyne");
  EXPECT_EQ(strip_leading_slash("//a/b"), "a/b");
  EXPECT_EQ(strip_leading_slash("velodyne"), "velodyne");
  EXPECT_EQ(strip_leading_slash("/"), "");
}

TEST(Params, NoModelAnywhere) {
  const std::string error = [] {
    try {
      read_settings(XmlRpc::XmlRpcValue(), "");
    } catch (const ParameterError& e) {
      return std::string(e.what());
    }
    return std::string();
  }();
  EXPECT_EQ(error.rfind("~model:", 0), 0u) << error;
}

TEST(Params, ValidateChecksTheResolvedThresholds) {
  RefinementConfig r;
  EXPECT_NO_THROW(validate(r));
  r.beta0 = 2;  // e.g. an odd model default
  EXPECT_THROW(validate(r), ParameterError);
}

}  // namespace
}  // namespace insmos::ros1
