// libFuzzer target: the private parameters (read_settings, then what the nodelet builds from
// accepted settings: the refinement check with the model's defaults, the wall timers). Allowed
// outcome for a bad value: a ParameterError naming it. Anything else that escapes (e.g.
// ros::WallDuration's overflow error for a period the reader let through), a crash or undefined
// behaviour is a finding.
//
// Input: a list of entries, each u8 name id (the node's parameters, a foreign one, a typo),
// u8 type, then the value (f64, i32, a u8-length string, or a nested list/struct of numbers).
#include <stdexcept>
#include <algorithm>
#include <cmath>
#include <cstddef>
#include <cstdint>
#include <cstdlib>
#include <cstring>
#include <string>

#include <ros/duration.h>

#include "fuzz_bytes.hpp"
#include "params.hpp"

namespace {

const char* const kNames[] = {
    "model", "n_scans", "num_threads", "refine", "alpha0", "alpha1", "beta0", "beta1", "theta0", "theta1",
    "z_lift", "match_xy", "match_z", "match_size", "alpha_static", "odom_frame", "intensity_field",
    "intensity_scale", "intensity_min", "intensity_max", "tf_timeout", "queue_size", "diagnostic_period",
    "num_worker_threads", "use_sim_time", "alhpa0"};
constexpr std::size_t kNameCount = sizeof(kNames) / sizeof(kNames[0]);

using insmos::fuzz::Bytes;

bool read_value(Bytes& in, XmlRpc::XmlRpcValue& value, int depth) {
  std::uint8_t type = 0;
  if (!in.read(type)) return false;
  switch (type % 7) {
    case 0: {
      double d = 0;
      if (!in.read(d)) return false;
      value = d;
      return true;
    }
    case 1: {
      std::int32_t i = 0;
      if (!in.read(i)) return false;
      value = i;
      return true;
    }
    case 2: {
      std::uint8_t b = 0;
      if (!in.read(b)) return false;
      value = (b & 1) != 0;
      return true;
    }
    case 3: {
      std::uint8_t n = 0;
      if (!in.read(n)) return false;
      value = in.text(n);
      return true;
    }
    case 4:
    case 5: {  // a list or a struct of up to 3 values
      std::uint8_t n = 0;
      if (!in.read(n) || depth > 2) return false;
      for (int k = 0; k < n % 4; ++k) {
        XmlRpc::XmlRpcValue item;
        if (!read_value(in, item, depth + 1)) return false;
        if (type % 7 == 4) {
          value[k] = item;
        } else {
          value[std::string(kNames[k])] = item;
        }
      }
      return true;
    }
    default:
      return true;  // left invalid (TypeInvalid)
  }
}

}  // namespace

extern "C" int LLVMFuzzerTestOneInput(const std::uint8_t* data, std::size_t size) {
  using namespace insmos::ros1;
  Bytes in(data, size);
  XmlRpc::XmlRpcValue params;
  std::uint8_t first = 0;
  if (!in.read(first)) return 0;
  if (first == 0xFF) {  // the namespace itself is not a struct
    if (!read_value(in, params, 0)) return 0;
  } else {
    params.begin();  // an empty struct
    std::uint8_t id = first;
    do {
      XmlRpc::XmlRpcValue value;
      if (!read_value(in, value, 0)) break;
      params[std::string(kNames[id % kNameCount])] = value;
    } while (in.read(id));
  }

  Settings s;
  try {
    s = read_settings(params, "/default/model.json");
    validate(insmos::apply_overrides(s.segmenter.refinement, insmos::RefinementConfig{}));
  } catch (const ParameterError&) {
    return 0;
  } catch (const std::invalid_argument&) {  // the core's table: a threshold out of its range
    return 0;
  }
  // What the nodelet builds from accepted settings must not throw either.
  const NodeOptions& n = s.node;
  ros::WallDuration diagnostics(n.diagnostic_period);
  ros::WallDuration tf_check(std::clamp(n.tf_timeout / 4, 0.01, 0.25));
  if (!(n.intensity_min < n.intensity_max) || !std::isfinite(n.intensity_scale) || !(n.intensity_scale > 0) ||
      n.queue_size < 1 || n.odom_frame.empty() || n.odom_frame.front() == '/') {
    std::abort();
  }
  return 0;
}
