// The core's shared value types: a scan's points, the MOS classes of the labels, the object
// classes and the 3D box. Every other core header may include this one; it includes only Eigen.
// Same numbering as the Python side (training/insmos_train/data/kitti.py, data/boxes.py). ROS-free.
#pragma once

#include <cstddef>
#include <cstdint>
#include <optional>
#include <string_view>

#include <Eigen/Core>

namespace insmos {

// ---------------------------------------------------------------- scans
// One point a row: x, y, z, intensity (float32). Row-major N x 4 is byte for byte the .bin
// layout (and a PointCloud2 with fields x, y, z, intensity at offsets 0, 4, 8, 12, point_step
// 16), so reading, writing and converting are single copies, while `points.leftCols<3>()` is an
// Eigen expression over the coordinates (e.g. `(p.leftCols<3>() * R.transpose()).rowwise() +
// t.transpose()`) and `points.row(i)` one point.
using PointsXYZI = Eigen::Matrix<float, Eigen::Dynamic, 4, Eigen::RowMajor>;

// ---------------------------------------------------------------- labels
// MOS classes of the network's three logits (same numbering as the Python side).
enum class MosClass : std::uint8_t { kUnlabeled = 0, kStatic = 1, kMoving = 2 };

// The public LiDAR-MOS benchmark's mapping: 0, 1 -> unlabeled; 251-259 -> moving; else static.
constexpr MosClass mos_class(std::uint16_t semantic) {
  if (semantic <= 1) return MosClass::kUnlabeled;
  if (semantic >= 251 && semantic <= 259) return MosClass::kMoving;
  return MosClass::kStatic;
}

// ---------------------------------------------------------------- boxes
enum class ObjectClass : std::uint8_t { kCar = 0, kPedestrian = 1, kCyclist = 2 };
constexpr std::size_t kNumObjectClasses = 3;
const char* class_name(ObjectClass cls);
std::optional<ObjectClass> parse_class(std::string_view name);

// A 3D box in the sensor frame: centre (z is the centre too), length along the heading, width,
// height, heading in radians.
struct Box {
  ObjectClass cls = ObjectClass::kCar;
  double score = 1.0;
  bool moving = false;
  Eigen::Vector3d center = Eigen::Vector3d::Zero();
  Eigen::Vector3d size = Eigen::Vector3d::Zero();  // l, w, h
  double yaw = 0.0;
};

}  // namespace insmos
