#include "point_times.hpp"

#include <algorithm>
#include <cmath>
#include <limits>

#include <sensor_msgs/PointField.h>

#include "cloud_conversion.hpp"

namespace insmos::ros1 {
namespace {

using sensor_msgs::PointField;

struct Convention {
  const char* field;
  const char* sensor;
  std::vector<std::uint8_t> datatypes;  // the datatypes drivers use for it
  double unit;                          // seconds per value
  bool may_be_absolute;                 // seconds that may count from the epoch
};

const std::vector<Convention>& conventions() {
  static const std::vector<Convention> table = {
      {"time", "Velodyne", {PointField::FLOAT32, PointField::FLOAT64}, 1.0, true},
      {"t", "Ouster", {PointField::UINT32}, 1e-9, false},  // uint32 ns: at most 4.3 s, never absolute
      {"timestamp", "Hesai", {PointField::FLOAT64, PointField::FLOAT32}, 1.0, true}};
  return table;
}

const char* datatype_name(std::uint8_t datatype) {
  switch (datatype) {
    case PointField::INT8: return "int8";
    case PointField::UINT8: return "uint8";
    case PointField::INT16: return "int16";
    case PointField::UINT16: return "uint16";
    case PointField::INT32: return "int32";
    case PointField::UINT32: return "uint32";
    case PointField::FLOAT32: return "float32";
    case PointField::FLOAT64: return "float64";
    default: return "unknown";
  }
}

std::string accepted(const Convention& c) {
  std::string names;
  for (std::uint8_t d : c.datatypes) names += std::string(names.empty() ? "" : " or ") + datatype_name(d);
  return names;
}

// The median of the finite values (NaN when there is none).
double finite_median(const std::vector<double>& values) {
  std::vector<double> finite;
  finite.reserve(values.size());
  for (double v : values) {
    if (std::isfinite(v)) finite.push_back(v);
  }
  if (finite.empty()) return std::numeric_limits<double>::quiet_NaN();
  auto middle = finite.begin() + static_cast<std::ptrdiff_t>(finite.size() / 2);
  std::nth_element(finite.begin(), middle, finite.end());
  return *middle;
}

}  // namespace

const char* skip_name(DeskewSkip reason) {
  switch (reason) {
    case DeskewSkip::kNoTimeField: return "no_time_field";
    case DeskewSkip::kBadTimeField: return "bad_time_field";
    case DeskewSkip::kNoValidTimes: return "no_valid_times";
    case DeskewSkip::kTfUnavailable: return "tf_unavailable";
    default: return "unknown";
  }
}

PointTimes read_point_times(const sensor_msgs::PointCloud2& cloud) {
  const Convention* convention = nullptr;
  const PointField* field = nullptr;
  for (const Convention& c : conventions()) {
    auto it = std::find_if(cloud.fields.begin(), cloud.fields.end(), [&](const PointField& f) { return f.name == c.field; });
    if (it != cloud.fields.end()) {
      convention = &c;
      field = &*it;
      break;
    }
  }
  if (!field) {
    std::string names;
    for (const auto& f : cloud.fields) names += (names.empty() ? "" : ", ") + f.name;
    throw TimeFieldError(DeskewSkip::kNoTimeField, "no per-point time field 'time', 't' or 'timestamp' (fields: " +
                                                       (names.empty() ? std::string("none") : names) + ")");
  }
  const std::string name = field->name;
  if (std::find(convention->datatypes.begin(), convention->datatypes.end(), field->datatype) ==
      convention->datatypes.end()) {
    throw TimeFieldError(DeskewSkip::kBadTimeField,
                         "time field '" + name + "' is " + datatype_name(field->datatype) + " (datatype " +
                             std::to_string(field->datatype) + "); the " + convention->sensor + " convention is " +
                             accepted(*convention));
  }
  const std::size_t size = datatype_size(field->datatype);
  if (std::size_t(field->offset) + size > cloud.point_step) {
    throw TimeFieldError(DeskewSkip::kBadTimeField, "time field '" + name + "' (offset " +
                                                        std::to_string(field->offset) + ") lies beyond point_step " +
                                                        std::to_string(cloud.point_step));
  }

  PointTimes out;
  out.field = name;
  out.sensor = convention->sensor;
  const std::size_t n = std::size_t(cloud.width) * cloud.height;
  if (n == 0) return out;
  check_extent(cloud);  // before allocating: the header may claim far more points than the data holds
  out.seconds.resize(n);
  for (std::size_t k = 0; k < n; ++k) {
    const double value = read_number(point_ptr(cloud, k) + field->offset, field->datatype) * convention->unit;
    out.seconds[k] = std::isfinite(value) ? value : std::numeric_limits<double>::quiet_NaN();
  }
  if (!convention->may_be_absolute) return out;

  const double stamp = cloud.header.stamp.toSec();
  const double median = finite_median(out.seconds);
  out.absolute = std::abs(median - stamp) < std::abs(median);
  if (!out.absolute) return out;
  if (field->datatype != PointField::FLOAT64) {
    throw TimeFieldError(DeskewSkip::kBadTimeField,
                         "time field '" + name + "' holds absolute times (median " + std::to_string(median) +
                             " s, stamp " + std::to_string(stamp) + " s) in float32, which cannot resolve them");
  }
  for (double& t : out.seconds) t -= stamp;  // NaN stays NaN
  return out;
}

}  // namespace insmos::ros1
