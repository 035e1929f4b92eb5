#include "params.hpp"

#include <cmath>
#include <cstdio>
#include <map>
#include <set>
#include <sstream>

namespace insmos::ros1 {
namespace {

const char* type_name(XmlRpc::XmlRpcValue::Type type) {
  switch (type) {
    case XmlRpc::XmlRpcValue::TypeBoolean: return "a bool";
    case XmlRpc::XmlRpcValue::TypeInt: return "an int";
    case XmlRpc::XmlRpcValue::TypeDouble: return "a double";
    case XmlRpc::XmlRpcValue::TypeString: return "a string";
    case XmlRpc::XmlRpcValue::TypeArray: return "a list";
    case XmlRpc::XmlRpcValue::TypeStruct: return "a dictionary";
    default: return "something else";
  }
}

std::string to_text(const XmlRpc::XmlRpcValue& value) {
  std::ostringstream out;
  value.write(out);
  return out.str();
}

// Reads typed private parameters out of the namespace struct, remembering which names it read
// so the rest can be reported as unknown.
class Reader {
 public:
  explicit Reader(const XmlRpc::XmlRpcValue& params) {
    if (params.getType() == XmlRpc::XmlRpcValue::TypeStruct) {
      for (auto it = params.begin(); it != params.end(); ++it) values_[it->first] = it->second;
    } else if (params.valid()) {
      throw ParameterError("the private namespace must hold parameters, got " + to_text(params));
    }
  }

  [[noreturn]] void fail(const std::string& name, const std::string& what) const {
    std::string message = "~" + name + ": " + what;
    auto it = values_.find(name);
    if (it != values_.end()) message += ", got " + to_text(it->second);
    throw ParameterError(message);
  }

  std::optional<double> number(const std::string& name) {
    XmlRpc::XmlRpcValue* value = find(name);
    if (!value) return std::nullopt;
    double result = 0;
    if (value->getType() == XmlRpc::XmlRpcValue::TypeDouble) {
      result = static_cast<double>(*value);
    } else if (value->getType() == XmlRpc::XmlRpcValue::TypeInt) {
      result = static_cast<int>(*value);  // YAML writes 1 for 1.0
    } else {
      fail(name, std::string("expected a number, not ") + type_name(value->getType()));
    }
    if (!std::isfinite(result)) fail(name, "expected a finite number");
    return result;
  }

  std::optional<int> integer(const std::string& name) {
    XmlRpc::XmlRpcValue* value = find(name);
    if (!value) return std::nullopt;
    if (value->getType() != XmlRpc::XmlRpcValue::TypeInt) {
      fail(name, std::string("expected an integer, not ") + type_name(value->getType()));
    }
    return static_cast<int>(*value);
  }

  std::optional<bool> boolean(const std::string& name) {
    XmlRpc::XmlRpcValue* value = find(name);
    if (!value) return std::nullopt;
    if (value->getType() != XmlRpc::XmlRpcValue::TypeBoolean) {
      fail(name, std::string("expected true or false, not ") + type_name(value->getType()));
    }
    return static_cast<bool>(*value);
  }

  std::optional<std::string> text(const std::string& name) {
    XmlRpc::XmlRpcValue* value = find(name);
    if (!value) return std::nullopt;
    if (value->getType() != XmlRpc::XmlRpcValue::TypeString) {
      fail(name, std::string("expected a string, not ") + type_name(value->getType()));
    }
    return static_cast<std::string>(*value);
  }

  // Range checks name the parameter and the allowed range.
  template <typename T>
  std::optional<T> in_range(const std::string& name, std::optional<T> value, T low, T high) {
    if (value && !(*value >= low && *value <= high)) {
      std::ostringstream what;
      what << "expected a value in [" << low << ", " << high << "]";
      fail(name, what.str());
    }
    return value;
  }
  std::optional<double> positive(const std::string& name, std::optional<double> value) {
    if (value && !(*value > 0)) fail(name, "expected a value > 0");
    return value;
  }

  std::vector<std::string> unread() const {
    std::vector<std::string> names;
    for (const auto& [name, value] : values_) {
      if (!read_.count(name) && !is_foreign_parameter(name)) names.push_back(name);
    }
    return names;
  }

 private:
  XmlRpc::XmlRpcValue* find(const std::string& name) {
    read_.insert(name);
    auto it = values_.find(name);
    return it == values_.end() ? nullptr : &it->second;
  }

  std::map<std::string, XmlRpc::XmlRpcValue> values_;
  std::set<std::string> read_;
};

// The thresholds' ranges, shared by parameter reading and the check of the resolved config.
constexpr double kMaxDistance = 100.0;  // m, match and lift distances
constexpr int kMaxCount = 1000;         // cars, past scans, matches
constexpr double kMaxIntensity = 1e9;   // |intensity_min|, |intensity_max|: well inside float

// The intensity (field value x scale, then clamped into [min, max]). The scale is bounded so
// that the product stays a float; the range defaults to [0, 65535], the widest sensor range the
// core brings into the model's [0, 1] by itself.
void read_intensity(Reader& p, NodeOptions& n) {
  n.intensity_field = p.text("intensity_field").value_or(n.intensity_field);
  n.intensity_scale = static_cast<float>(
      p.in_range("intensity_scale", p.number("intensity_scale"), 1e-9, 1e9).value_or(n.intensity_scale));
  n.intensity_min = static_cast<float>(
      p.in_range("intensity_min", p.number("intensity_min"), -kMaxIntensity, kMaxIntensity).value_or(n.intensity_min));
  n.intensity_max = static_cast<float>(
      p.in_range("intensity_max", p.number("intensity_max"), -kMaxIntensity, kMaxIntensity).value_or(n.intensity_max));
  if (!(n.intensity_min < n.intensity_max)) {
    p.fail("intensity_max", "expected a value above ~intensity_min (" + std::to_string(n.intensity_min) + ")");
  }
}

// Seconds between diagnostics. Below the lower bound the wall timer would spin a core
// publishing /diagnostics; above the upper one ros::WallDuration overflows (it throws from
// 2^31 s on, late in onInit).
double read_diagnostic_period(Reader& p, double fallback) {
  return p.in_range("diagnostic_period", p.number("diagnostic_period"), kMinDiagnosticPeriod, kMaxDiagnosticPeriod)
      .value_or(fallback);
}

}  // namespace

std::string strip_leading_slash(std::string frame) {
  while (!frame.empty() && frame.front() == '/') frame.erase(0, 1);
  return frame;
}


Settings read_settings(const XmlRpc::XmlRpcValue& params, const std::string& default_model) {
  Reader p(params);
  Settings s;

  s.segmenter.model_path = p.text("model").value_or(default_model);
  if (s.segmenter.model_path.empty()) p.fail("model", "expected the path of a model .json");
  s.segmenter.n_scans = p.in_range("n_scans", p.integer("n_scans"), 1, 100);
  s.segmenter.num_threads = p.in_range("num_threads", p.integer("num_threads"), 1, 256).value_or(2);
  s.segmenter.refine = p.boolean("refine").value_or(true);

  // The refinement's thresholds, row by row of the core's table: types here, ranges by the
  // core (again once the model's own values are known, in the Segmenter). Unset ones stay the
  // model's.
  for (const RefinementParameter& t : refinement_parameters()) {
    const std::optional<double> value = t.integer ? std::optional<double>(p.integer(t.name)) : p.number(t.name);
    if (value) s.segmenter.refinement[t.name] = *value;
  }
  try {
    apply_overrides(s.segmenter.refinement, RefinementConfig{});
  } catch (const std::invalid_argument& e) {
    throw ParameterError(std::string("~") + e.what());
  }

  // Per class the score a box needs to be published (include/insmos/box_filter.hpp); unset: the
  // model's detector.min_box_score.
  for (std::size_t k = 0; k < kNumObjectClasses; ++k) {
    const std::string name = min_box_score_parameter(static_cast<ObjectClass>(k));
    s.segmenter.min_box_score[k] = p.in_range(name, p.number(name), 0.0, 1.0);
  }

  NodeOptions& n = s.node;
  n.odom_frame = strip_leading_slash(p.text("odom_frame").value_or(n.odom_frame));
  if (n.odom_frame.empty()) p.fail("odom_frame", "expected a frame id");
  read_intensity(p, n);
  n.deskew = p.boolean("deskew").value_or(n.deskew);
  n.tf_timeout = p.positive("tf_timeout", p.number("tf_timeout")).value_or(n.tf_timeout);
  n.queue_size = p.in_range("queue_size", p.integer("queue_size"), 1, 1000).value_or(n.queue_size);
  n.diagnostic_period = read_diagnostic_period(p, n.diagnostic_period);
  n.marker_view_distance =
      p.in_range("marker_view_distance", p.number("marker_view_distance"), 1.0, 10000.0).value_or(n.marker_view_distance);

  s.unknown = p.unread();
  return s;
}

std::string min_box_score_text(const MinBoxScore& min_score) {
  std::string text;
  char value[32];
  for (double v : min_score) {
    std::snprintf(value, sizeof value, "%g", v);
    text += (text.empty() ? "" : " ") + std::string(value);
  }
  return text;
}

void validate(const RefinementConfig& r) {
  try {
    validate_refinement(r);
  } catch (const std::invalid_argument& e) {
    throw ParameterError(std::string("~") + e.what());
  }
}

bool is_foreign_parameter(const std::string& name) {
  static const std::set<std::string> foreign = {"num_worker_threads", "use_sim_time"};
  return foreign.count(name) > 0;
}

}  // namespace insmos::ros1
