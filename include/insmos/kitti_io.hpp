// Readers and writers of the SemanticKITTI / KITTI-road sequence layout (DESIGN §6).
//
//   sequences/XX/velodyne/NNNNNN.bin    float32 x, y, z, intensity
//   sequences/XX/labels/NNNNNN.label    uint32: semantic id (low 16 bits) | instance id << 16
//   sequences/XX/poses.txt              12 numbers a line: camera pose of scan i (3x4, row-major)
//   sequences/XX/calib.txt              lines "NAME: numbers"; "Tr" maps LiDAR -> camera
//   sequences/XX/times.txt              seconds, one line a scan
//   sequences/XX/boxes/NNNNNN.txt       one box a line (see read_boxes)
//
// LiDAR pose of scan i in the frame of scan 0: inv(Tr) * inv(P_0) * P_i * Tr.
// Same formats and conventions as training/insmos_train/data/{kitti,boxes}.py.
//
// Every failure throws an insmos::KittiIoError (a std::runtime_error) whose message names the
// file (and the line, for text files): FileError when a file cannot be opened, read or written,
// FormatError when its content is wrong.
#pragma once

#include <cstddef>
#include <cstdint>
#include <filesystem>
#include <map>
#include <optional>
#include <stdexcept>
#include <string>
#include <string_view>
#include <vector>

#include <Eigen/Core>
#include <Eigen/Geometry>

namespace insmos {

namespace fs = std::filesystem;

// ---------------------------------------------------------------- errors
class KittiIoError : public std::runtime_error {
 public:
  using std::runtime_error::runtime_error;
};
// A file is missing, unreadable or cannot be written.
class FileError : public KittiIoError {
 public:
  using KittiIoError::KittiIoError;
};
// A file's content is wrong: truncated binary, malformed line, inconsistent counts.
class FormatError : public KittiIoError {
 public:
  using KittiIoError::KittiIoError;
};

// ---------------------------------------------------------------- scans
// One point a row: x, y, z, intensity (float32). Row-major N x 4 is byte for byte the .bin
// layout (and a PointCloud2 with fields x, y, z, intensity at offsets 0, 4, 8, 12, point_step
// 16), so reading, writing and converting are single copies, while `points.leftCols<3>()` is an
// Eigen expression over the coordinates (e.g. `(p.leftCols<3>() * R.transpose()).rowwise() +
// t.transpose()`) and `points.row(i)` one point.
using PointsXYZI = Eigen::Matrix<float, Eigen::Dynamic, 4, Eigen::RowMajor>;

PointsXYZI read_scan(const fs::path& path);
// Creates the parent folders.
void write_scan(const fs::path& path, const PointsXYZI& points);

// ---------------------------------------------------------------- labels
struct Labels {
  std::vector<std::uint16_t> semantic;
  std::vector<std::uint16_t> instance;
  std::size_t size() const { return semantic.size(); }
};

// With expected_points, a file with another number of labels is a FormatError.
Labels read_labels(const fs::path& path, std::optional<std::size_t> expected_points = std::nullopt);
// Instance ids are 0 when `instance` is empty; otherwise both must have the same size.
void write_labels(const fs::path& path, const std::vector<std::uint16_t>& semantic,
                  const std::vector<std::uint16_t>& instance = {});
void write_labels(const fs::path& path, const Labels& labels);

// MOS classes of the network's three logits (same numbering as the Python side).
enum class MosClass : std::uint8_t { Unlabeled = 0, Static = 1, Moving = 2 };

// The public LiDAR-MOS benchmark's mapping: 0, 1 -> unlabeled; 251-259 -> moving; else static.
constexpr MosClass mos_class(std::uint16_t semantic) {
  if (semantic <= 1) return MosClass::Unlabeled;
  if (semantic >= 251 && semantic <= 259) return MosClass::Moving;
  return MosClass::Static;
}
std::vector<MosClass> mos_classes(const std::vector<std::uint16_t>& semantic);

// Prediction files: semantic id 251 where moving, 9 elsewhere, instance 0.
constexpr std::uint16_t kPredictionStaticId = 9;
constexpr std::uint16_t kPredictionMovingId = 251;
void write_prediction(const fs::path& path, const std::vector<bool>& moving);
void write_prediction(const fs::path& path, const std::vector<std::uint8_t>& moving);  // nonzero
void write_prediction(const fs::path& path, const std::vector<MosClass>& classes);     // Moving

// ---------------------------------------------------------------- calibration, poses, times
// Every "NAME: numbers" line of a calib.txt; blank lines are skipped, anything else is a
// FormatError naming the line.
struct Calibration {
  fs::path source;
  std::map<std::string, std::vector<double>> entries;
  // The entry as a 4x4 homogeneous matrix; FormatError if it is missing or has not 12 numbers.
  Eigen::Matrix4d matrix(const std::string& name) const;
};
Calibration read_calib(const fs::path& path);
// P0..P3 (KITTI sequence 00's camera matrix, as the Python writer does) and Tr.
void write_calib(const fs::path& path, const Eigen::Matrix4d& tr);

using Poses = std::vector<Eigen::Isometry3d>;

// The raw 3x4 (row-major) matrices of a poses.txt, as 4x4 homogeneous matrices.
std::vector<Eigen::Matrix4d> read_pose_matrices(const fs::path& path);
// LiDAR poses inv(Tr) * inv(P_0) * P_i * Tr from a poses.txt and the calibration's Tr.
Poses read_poses(const fs::path& poses_path, const Eigen::Matrix4d& tr);
// The same for a sequence folder: poses.txt with calib.txt's Tr, or Tr = I without calib.txt.
Poses read_sequence_poses(const fs::path& seq_dir);
// A poses.txt such that read_poses(path, tr) returns the LiDAR poses relative to the first one.
void write_poses(const fs::path& path, const Poses& lidar_poses, const Eigen::Matrix4d& tr);

std::vector<double> read_times(const fs::path& path);
void write_times(const fs::path& path, const std::vector<double>& times);

// ---------------------------------------------------------------- boxes
enum class ObjectClass : std::uint8_t { Car = 0, Pedestrian = 1, Cyclist = 2 };
constexpr std::size_t kNumObjectClasses = 3;
const char* class_name(ObjectClass cls);
std::optional<ObjectClass> parse_class(std::string_view name);

// A 3D box in the sensor frame: centre (z is the centre too), length along the heading, width,
// height, heading in radians.
struct Box {
  ObjectClass cls = ObjectClass::Car;
  double score = 1.0;
  bool moving = false;
  Eigen::Vector3d center = Eigen::Vector3d::Zero();
  Eigen::Vector3d size = Eigen::Vector3d::Zero();  // l, w, h
  double yaw = 0.0;
};

// One box a line: "<Car|Pedestrian|Cyclist> <score> <moving 0|1> x y z l w h yaw"; blank lines
// are skipped, anything else is a FormatError naming the line.
std::vector<Box> read_boxes(const fs::path& path);
// Numbers with 6 decimals, as the Python writer; creates the parent folders.
void write_boxes(const fs::path& path, const std::vector<Box>& boxes);

// ---------------------------------------------------------------- a sequence folder
// "000042" for 42.
std::string frame_name(std::size_t index);

// The scans velodyne/*.bin of a sequence folder, sorted by name; FileError when the folder has
// no velodyne/ or no scan.
std::vector<fs::path> list_scans(const fs::path& seq_dir);

struct KittiSequence {
  fs::path dir;
  std::vector<std::string> frames;  // file stems of velodyne/*.bin, sorted
  Poses poses;                      // every line of poses.txt as LiDAR poses; empty without it
  std::vector<double> times;        // every line of times.txt, or 0.1 s a scan without it
  // Frame names are scan numbers that index poses/times (a folder holding scans 20-39 of a
  // sequence finds pose 20), unless poses.txt is absent or shorter; the Python reader's rule.
  bool frames_are_indices = false;

  std::size_t size() const { return frames.size(); }
  bool has_poses() const { return !poses.empty(); }
  const Eigen::Isometry3d& pose(std::size_t i) const;  // of scan i; FileError without poses
  double time(std::size_t i) const;                    // of scan i
  fs::path scan_path(std::size_t i) const;
  fs::path label_path(std::size_t i) const;
  fs::path box_path(std::size_t i) const;
  bool has_labels(std::size_t i) const;

 private:
  std::size_t record_index(std::size_t i) const;
};

// Lists the scans and reads poses and times; FormatError when poses.txt has fewer lines than
// there are scans, or times.txt fewer than the poses need.
KittiSequence open_sequence(const fs::path& seq_dir);

}  // namespace insmos
