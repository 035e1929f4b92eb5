// The one translator from the nodelet's private ROS parameters to the core's SegmenterConfig and
// the node's own options. It reads a plain XmlRpcValue (the whole private namespace, fetched
// with one getParam), so it is tested without a master (test/ros/test_params.cpp).
#pragma once

#include <optional>
#include <stdexcept>
#include <string>
#include <vector>

#include <xmlrpcpp/XmlRpcValue.h>

#include "insmos/segmenter.hpp"

namespace insmos::ros1 {

/// A bad parameter value; the message starts with the parameter's name ("~alpha0: ...").
class ParameterError : public std::runtime_error {
 public:
  using std::runtime_error::runtime_error;
};

/// What the node does around the core (not the core's business).
struct NodeOptions {
  std::string odom_frame = "odom";           // fixed frame the sensor pose is looked up in
  std::string intensity_field = "intensity"; // cloud field read as intensity; "" = none (0)
  float intensity_scale = 1.0f;              // intensity = field value * scale
  float intensity_min = 0.0f;                // intensities outside [min, max] are clamped (counted)
  float intensity_max = 65535.0f;            // the widest sensor range the core scales by itself
  double tf_timeout = 0.5;                   // s (wall) a scan may wait for its tf
  int queue_size = 5;                        // scans waiting for the core (for tf: max(this, 10))
  double diagnostic_period = 1.0;            // s (wall) between diagnostics
};

/// ~diagnostic_period's range (s).
constexpr double kMinDiagnosticPeriod = 0.05;
constexpr double kMaxDiagnosticPeriod = 3600.0;

/// Refinement thresholds given as parameters; the rest come from the model's defaults, which
/// are known only once the model is loaded.
struct RefinementOverrides {
  std::optional<double> alpha0, alpha1, beta0;
  std::optional<int> beta1, theta0, theta1;
  std::optional<double> z_lift, match_xy, match_z, match_size, alpha_static;

  RefinementConfig applied_to(RefinementConfig model_defaults) const;
  bool empty() const;
};

struct Settings {
  SegmenterConfig segmenter;  // refinement left unset: see `refinement`
  RefinementOverrides refinement;
  NodeOptions node;
  std::vector<std::string> unknown;  // private parameters nobody reads (typos?), for a warning
};

/// `params` is the private namespace as a struct (absent or empty: every default).
/// `default_model` is used when `model` is not given. Throws ParameterError.
Settings read_settings(const XmlRpc::XmlRpcValue& params, const std::string& default_model);

/// Throws ParameterError naming the threshold when a value is out of its range (after the
/// overrides are applied to the model's defaults, which may themselves be odd).
void validate(const RefinementConfig& refinement);

/// "velodyne" for "/velodyne": tf2 rejects frame ids with a leading slash (old bags and some
/// drivers still send them).
std::string strip_leading_slash(std::string frame);

/// Private parameters that belong to other parts of the node (nodelet, roslaunch), so an
/// unknown-parameter warning skips them.
bool is_foreign_parameter(const std::string& name);

}  // namespace insmos::ros1
