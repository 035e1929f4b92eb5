// Test clouds of any field layout for the ROS-layer gtests (cloud conversion, point times).
#pragma once

#include <cstdint>
#include <cstring>
#include <string>
#include <vector>

#include <sensor_msgs/PointCloud2.h>
#include <sensor_msgs/PointField.h>

namespace insmos::ros1::test {

using sensor_msgs::PointField;

struct FieldSpec {
  std::string name;
  std::uint32_t offset;
  std::uint8_t datatype;
};

// Writes `value` converted to `datatype` at `p` (little-endian, any alignment).
inline void put_value(std::uint8_t* p, std::uint8_t datatype, double value) {
  auto put = [&](auto v) { std::memcpy(p, &v, sizeof v); };
  switch (datatype) {
    case PointField::INT8: put(static_cast<std::int8_t>(value)); break;
    case PointField::UINT8: put(static_cast<std::uint8_t>(value)); break;
    case PointField::INT16: put(static_cast<std::int16_t>(value)); break;
    case PointField::UINT16: put(static_cast<std::uint16_t>(value)); break;
    case PointField::INT32: put(static_cast<std::int32_t>(value)); break;
    case PointField::UINT32: put(static_cast<std::uint32_t>(value)); break;
    case PointField::FLOAT32: put(static_cast<float>(value)); break;
    case PointField::FLOAT64: put(value); break;
  }
}

inline std::size_t datatype_bytes(std::uint8_t datatype) {
  switch (datatype) {
    case PointField::INT8: case PointField::UINT8: return 1;
    case PointField::INT16: case PointField::UINT16: return 2;
    case PointField::FLOAT64: return 8;
    default: return 4;
  }
}

// A cloud of `width` x `height` points with the given fields, point_step, and `row_padding`
// bytes after each row; point k gets x = k, y = 10 + k, z = -k, every other field = 100 + k.
inline sensor_msgs::PointCloud2 make_cloud(const std::vector<FieldSpec>& fields, std::uint32_t point_step,
                                    std::uint32_t width, std::uint32_t height = 1,
                                    std::uint32_t row_padding = 0) {
  sensor_msgs::PointCloud2 cloud;
  cloud.header.frame_id = "lidar";
  cloud.header.stamp.fromSec(12.5);
  cloud.width = width;
  cloud.height = height;
  cloud.point_step = point_step;
  cloud.row_step = width * point_step + row_padding;
  cloud.is_dense = true;
  for (const FieldSpec& f : fields) {
    PointField field;
    field.name = f.name;
    field.offset = f.offset;
    field.datatype = f.datatype;
    field.count = 1;
    cloud.fields.push_back(field);
  }
  cloud.data.assign(std::size_t(cloud.row_step) * height, 0xAB);  // padding is garbage
  for (std::uint32_t r = 0; r < height; ++r) {
    for (std::uint32_t c = 0; c < width; ++c) {
      const double k = r * width + c;
      std::uint8_t* p = cloud.data.data() + r * cloud.row_step + c * point_step;
      for (const FieldSpec& f : fields) {
        const double value = f.name == "x" ? k : f.name == "y" ? 10 + k : f.name == "z" ? -k : 100 + k;
        // A field reaching beyond point_step (a malformed layout under test) is left unwritten:
        // writing it would overrun the last point (ASan found this).
        if (f.offset + datatype_bytes(f.datatype) <= point_step) put_value(p + f.offset, f.datatype, value);
      }
    }
  }
  return cloud;
}

// Writes `value` as field `name`'s datatype into point `index` (row-major) of `cloud`.
inline void put_field(sensor_msgs::PointCloud2& cloud, std::size_t index, const std::string& name, double value) {
  for (const PointField& f : cloud.fields) {
    if (f.name != name) continue;
    const std::size_t row = index / cloud.width, col = index % cloud.width;
    put_value(cloud.data.data() + row * cloud.row_step + col * cloud.point_step + f.offset, f.datatype, value);
    return;
  }
}

}  // namespace insmos::ros1::test
