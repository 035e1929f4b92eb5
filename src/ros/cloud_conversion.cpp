#include "cloud_conversion.hpp"

#include <cmath>
#include <cstring>
#include <limits>
#include <optional>

#include <sensor_msgs/PointField.h>

namespace insmos::ros1 {

using sensor_msgs::PointField;

std::size_t datatype_size(std::uint8_t datatype) {
  switch (datatype) {
    case PointField::INT8: case PointField::UINT8: return 1;
    case PointField::INT16: case PointField::UINT16: return 2;
    case PointField::INT32: case PointField::UINT32: case PointField::FLOAT32: return 4;
    case PointField::FLOAT64: return 8;
    default: return 0;
  }
}

namespace {

template <typename T>
double load(const std::uint8_t* p) {
  T value;
  std::memcpy(&value, p, sizeof(T));  // fields need not be aligned
  return static_cast<double>(value);
}

}  // namespace

double read_number(const std::uint8_t* p, std::uint8_t datatype) {
  switch (datatype) {
    case PointField::INT8: return load<std::int8_t>(p);
    case PointField::UINT8: return load<std::uint8_t>(p);
    case PointField::INT16: return load<std::int16_t>(p);
    case PointField::UINT16: return load<std::uint16_t>(p);
    case PointField::INT32: return load<std::int32_t>(p);
    case PointField::UINT32: return load<std::uint32_t>(p);
    case PointField::FLOAT32: return load<float>(p);
    default: return load<double>(p);  // FLOAT64; others are rejected by find_field
  }
}

namespace {

// double -> float without undefined behaviour: a finite value beyond float's range becomes
// +-inf (a float64 field may hold anything, and the cast of such a value is UB).
float narrow(double value) {
  constexpr double kMax = std::numeric_limits<float>::max();
  if (value > kMax) return std::numeric_limits<float>::infinity();
  if (value < -kMax) return -std::numeric_limits<float>::infinity();
  return static_cast<float>(value);  // NaN stays NaN
}

struct Field {
  std::uint32_t offset = 0;
  std::uint8_t datatype = 0;
};

// The first field called `name`, checked against point_step; nullopt when absent.
std::optional<Field> find_field(const sensor_msgs::PointCloud2& cloud, const std::string& name,
                                bool floating_only) {
  for (const auto& f : cloud.fields) {
    if (f.name != name) continue;
    const std::size_t size = datatype_size(f.datatype);
    if (size == 0) {
      throw MalformedCloud("field '" + name + "' has unknown datatype " + std::to_string(f.datatype));
    }
    if (floating_only && f.datatype != PointField::FLOAT32 && f.datatype != PointField::FLOAT64) {
      throw MalformedCloud("field '" + name + "' must be float32 or float64, not datatype " +
                           std::to_string(f.datatype));
    }
    if (std::size_t(f.offset) + size > cloud.point_step) {
      throw MalformedCloud("field '" + name + "' (offset " + std::to_string(f.offset) + ", " +
                           std::to_string(size) + " bytes) lies beyond point_step " +
                           std::to_string(cloud.point_step));
    }
    return Field{f.offset, f.datatype};
  }
  return std::nullopt;
}

Field required_coordinate(const sensor_msgs::PointCloud2& cloud, const char* name) {
  auto field = find_field(cloud, name, true);
  if (!field) {
    std::string names;
    for (const auto& f : cloud.fields) names += (names.empty() ? "" : ", ") + f.name;
    throw MalformedCloud(std::string("no field '") + name + "' (fields: " +
                         (names.empty() ? "none" : names) + ")");
  }
  return *field;
}

std::size_t point_count(const sensor_msgs::PointCloud2& cloud) {
  return std::size_t(cloud.width) * cloud.height;
}

}  // namespace

void check_extent(const sensor_msgs::PointCloud2& cloud) {
  if (cloud.is_bigendian) throw MalformedCloud("big-endian clouds are not supported (is_bigendian is true)");
  if (cloud.point_step == 0) throw MalformedCloud("point_step is 0");
  const std::size_t row_bytes = std::size_t(cloud.width) * cloud.point_step;
  if (cloud.row_step < row_bytes) {
    throw MalformedCloud("row_step " + std::to_string(cloud.row_step) + " < width " +
                         std::to_string(cloud.width) + " * point_step " + std::to_string(cloud.point_step));
  }
  // The last row may end right after its last point.
  const std::size_t needed = std::size_t(cloud.height - 1) * cloud.row_step + row_bytes;
  if (cloud.data.size() < needed) {
    throw MalformedCloud("data has " + std::to_string(cloud.data.size()) + " bytes, " +
                         std::to_string(cloud.width) + " x " + std::to_string(cloud.height) +
                         " points need " + std::to_string(needed));
  }
}

const std::uint8_t* point_ptr(const sensor_msgs::PointCloud2& cloud, std::size_t index) {
  const std::size_t row = index / cloud.width, col = index % cloud.width;
  return cloud.data.data() + row * cloud.row_step + col * cloud.point_step;
}

ConvertedCloud to_points(const sensor_msgs::PointCloud2& cloud, const IntensitySource& intensity) {
  ConvertedCloud out;
  const std::size_t n = point_count(cloud);
  if (n == 0) {
    out.has_intensity = !intensity.field.empty() && find_field(cloud, intensity.field, false).has_value();
    return out;  // an empty cloud is answered, whatever its fields
  }
  // Before any allocation: the header's width x height may claim far more points than the data
  // holds (2^40 points in 16 bytes would otherwise be a std::bad_alloc).
  check_extent(cloud);
  out.points.resize(static_cast<Eigen::Index>(n), 4);
  const Field x = required_coordinate(cloud, "x");
  const Field y = required_coordinate(cloud, "y");
  const Field z = required_coordinate(cloud, "z");
  const std::optional<Field> found =
      intensity.field.empty() ? std::nullopt : find_field(cloud, intensity.field, false);
  out.has_intensity = found.has_value();
  const Field i = found.value_or(Field{});

  // The KITTI-like layout (x, y, z, intensity float32 at 0, 4, 8, 12, no padding) is one copy.
  const bool packed_xyzi = x.offset == 0 && y.offset == 4 && z.offset == 8 && out.has_intensity && i.offset == 12 &&
                           x.datatype == PointField::FLOAT32 && y.datatype == PointField::FLOAT32 &&
                           z.datatype == PointField::FLOAT32 && i.datatype == PointField::FLOAT32 &&
                           cloud.point_step == 16 && cloud.row_step == cloud.width * 16u;
  if (packed_xyzi) {
    std::memcpy(out.points.data(), cloud.data.data(), n * 16);
    if (intensity.scale != 1.0f) out.points.col(3) *= intensity.scale;
    return out;
  }
  for (std::size_t k = 0; k < n; ++k) {
    const std::uint8_t* p = point_ptr(cloud, k);
    const auto row = static_cast<Eigen::Index>(k);
    out.points(row, 0) = narrow(read_number(p + x.offset, x.datatype));
    out.points(row, 1) = narrow(read_number(p + y.offset, y.datatype));
    out.points(row, 2) = narrow(read_number(p + z.offset, z.datatype));
    out.points(row, 3) = out.has_intensity ? narrow(read_number(p + i.offset, i.datatype) * intensity.scale) : 0.0f;
  }
  return out;
}

std::size_t clamp_intensities(PointsXYZI& points, const IntensityLimits& range) {
  std::size_t clamped = 0;
  for (Eigen::Index k = 0; k < points.rows(); ++k) {
    float& value = points(k, 3);
    if (value >= range.min && value <= range.max) continue;  // NaN fails both tests
    value = value > range.max ? range.max : range.min;     // NaN -> min
    ++clamped;
  }
  return clamped;
}

sensor_msgs::PointCloud2 select_points(const sensor_msgs::PointCloud2& cloud,
                                       const std::vector<std::uint8_t>& moving, bool want_moving) {
  sensor_msgs::PointCloud2 out;
  out.header = cloud.header;
  out.fields = cloud.fields;
  out.is_bigendian = cloud.is_bigendian;
  out.point_step = cloud.point_step;
  out.is_dense = cloud.is_dense;
  out.height = 1;
  std::size_t selected = 0;
  for (std::uint8_t m : moving) selected += (m != 0) == want_moving;
  out.width = static_cast<std::uint32_t>(selected);
  out.row_step = out.width * out.point_step;
  out.data.resize(std::size_t(out.row_step));
  std::uint8_t* dst = out.data.data();
  for (std::size_t k = 0; k < moving.size(); ++k) {
    if ((moving[k] != 0) != want_moving) continue;
    std::memcpy(dst, point_ptr(cloud, k), cloud.point_step);
    dst += cloud.point_step;
  }
  return out;
}

sensor_msgs::PointCloud2 labeled_cloud(const std_msgs::Header& header, std::uint32_t width,
                                       std::uint32_t height, const PointsXYZI& points,
                                       const SegmentationResult& result) {
  // x y z intensity moving_prob instance: 4 bytes each, then label: every field aligned.
  struct Layout { const char* name; std::uint32_t offset; std::uint8_t datatype; };
  static constexpr Layout kFields[] = {
      {"x", 0, PointField::FLOAT32},           {"y", 4, PointField::FLOAT32},
      {"z", 8, PointField::FLOAT32},           {"intensity", 12, PointField::FLOAT32},
      {"moving_prob", 16, PointField::FLOAT32}, {"instance", 20, PointField::INT32},
      {"label", 24, PointField::UINT8}};
  constexpr std::uint32_t kPointStep = 28;

  sensor_msgs::PointCloud2 out;
  out.header = header;
  out.width = width;
  out.height = height;
  for (const Layout& f : kFields) {
    PointField field;
    field.name = f.name;
    field.offset = f.offset;
    field.datatype = f.datatype;
    field.count = 1;
    out.fields.push_back(field);
  }
  out.is_bigendian = false;
  out.point_step = kPointStep;
  out.row_step = width * kPointStep;
  const std::size_t n = static_cast<std::size_t>(points.rows());
  out.data.assign(n * kPointStep, 0);
  out.is_dense = points.leftCols<3>().allFinite();

  std::uint8_t* p = out.data.data();
  for (std::size_t k = 0; k < n; ++k, p += kPointStep) {
    std::memcpy(p, points.row(static_cast<Eigen::Index>(k)).data(), 16);
    const float prob = k < result.probability.size() ? result.probability[k] : 0.0f;
    const std::int32_t instance = k < result.instance.size() ? result.instance[k] : 0;
    std::memcpy(p + 16, &prob, 4);
    std::memcpy(p + 20, &instance, 4);
    p[24] = (k < result.moving.size() && result.moving[k]) ? kLabelMoving : kLabelStatic;
  }
  return out;
}

}  // namespace insmos::ros1
