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
  bool deskew = false;                       // move each point to the stamp with its time and tf (deskew.hpp)
  double tf_timeout = 0.5;                   // s (wall) a scan may wait for its tf (also the sweep's ends' tf)
  int queue_size = 5;                        // scans waiting for the core (for tf: max(this, 10))
  double diagnostic_period = 1.0;            // s (wall) between diagnostics
  double marker_view_distance = 60.0;        // m, rviz camera to ego: the marker text is sized for it
                                             // (config/insmos.rviz's Orbit view distance)
};

/// ~diagnostic_period's range (s).
constexpr double kMinDiagnosticPeriod = 0.05;
constexpr double kMaxDiagnosticPeriod = 3600.0;

struct Settings {
  SegmenterConfig segmenter;  // refinement: the thresholds given as parameters, by name
  NodeOptions node;
  std::vector<std::string> unknown;  // private parameters nobody reads (typos?), for a warning
};

/// `params` is the private namespace as a struct (absent or empty: every default).
/// `default_model` is used when `model` is not given. Throws ParameterError.
Settings read_settings(const XmlRpc::XmlRpcValue& params, const std::string& default_model);

/// "0.3 0.25 0.4": per class (Car Pedestrian Cyclist), for the diagnostics and the start-up log.
std::string min_box_score_text(const MinBoxScore& min_score);

/// validate_refinement (the core's table) with its error as a ParameterError ("~alpha0: ...").
void validate(const RefinementConfig& refinement);

/// "velodyne" for "/velodyne": tf2 rejects frame ids with a leading slash (old bags and some
/// drivers still send them).
std::string strip_leading_slash(std::string frame);

/// Private parameters that belong to other parts of the node (nodelet, roslaunch), so an
/// unknown-parameter warning skips them.
bool is_foreign_parameter(const std::string& name);

}  // namespace insmos::ros1
