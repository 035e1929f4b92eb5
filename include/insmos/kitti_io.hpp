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
#include <vector>

#include <Eigen/Core>
#include <Eigen/Geometry>

#include "insmos/types.hpp"  // PointsXYZI, MosClass, ObjectClass, Box

namespace insmos {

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

// ---------------------------------------------------------------- scans (PointsXYZI: types.hpp)
PointsXYZI read_scan(const std::filesystem::path& path);
// Creates the parent folders.
void write_scan(const std::filesystem::path& path, const PointsXYZI& points);

// ---------------------------------------------------------------- labels
struct Labels {
  std::vector<std::uint16_t> semantic;
  std::vector<std::uint16_t> instance;
  std::size_t size() const { return semantic.size(); }
};

// With expected_points, a file with another number of labels is a FormatError.
Labels read_labels(const std::filesystem::path& path, std::optional<std::size_t> expected_points = std::nullopt);
// Instance ids are 0 when `instance` is empty; otherwise both must have the same size.
void write_labels(const std::filesystem::path& path, const std::vector<std::uint16_t>& semantic,
                  const std::vector<std::uint16_t>& instance = {});
void write_labels(const std::filesystem::path& path, const Labels& labels);

// mos_class of each id (types.hpp).
std::vector<MosClass> mos_classes(const std::vector<std::uint16_t>& semantic);

// Prediction files: semantic id 251 where moving, 9 elsewhere, instance 0.
constexpr std::uint16_t kPredictionStaticId = 9;
constexpr std::uint16_t kPredictionMovingId = 251;
void write_prediction(const std::filesystem::path& path, const std::vector<bool>& moving);
void write_prediction(const std::filesystem::path& path, const std::vector<std::uint8_t>& moving);  // nonzero
void write_prediction(const std::filesystem::path& path, const std::vector<MosClass>& classes);     // Moving

// ---------------------------------------------------------------- calibration, poses, times
// Every "NAME: numbers" line of a calib.txt; blank lines are skipped, anything else is a
// FormatError naming the line.
struct Calibration {
  std::filesystem::path source;
  std::map<std::string, std::vector<double>> entries;
  // The entry as a 4x4 homogeneous matrix; FormatError if it is missing or has not 12 numbers.
  Eigen::Matrix4d matrix(const std::string& name) const;
};
Calibration read_calib(const std::filesystem::path& path);
// P0..P3 (KITTI sequence 00's camera matrix, as the Python writer does) and Tr.
void write_calib(const std::filesystem::path& path, const Eigen::Matrix4d& tr);

using Poses = std::vector<Eigen::Isometry3d>;

// The raw 3x4 (row-major) matrices of a poses.txt, as 4x4 homogeneous matrices.
std::vector<Eigen::Matrix4d> read_pose_matrices(const std::filesystem::path& path);
// LiDAR poses inv(Tr) * inv(P_0) * P_i * Tr from a poses.txt and the calibration's Tr.
Poses read_poses(const std::filesystem::path& poses_path, const Eigen::Matrix4d& tr);
// The same for a sequence folder: poses.txt with calib.txt's Tr, or Tr = I without calib.txt.
Poses read_sequence_poses(const std::filesystem::path& seq_dir);
// A poses.txt such that read_poses(path, tr) returns the LiDAR poses relative to the first one.
void write_poses(const std::filesystem::path& path, const Poses& lidar_poses, const Eigen::Matrix4d& tr);

std::vector<double> read_times(const std::filesystem::path& path);
void write_times(const std::filesystem::path& path, const std::vector<double>& times);

// ---------------------------------------------------------------- boxes
// One box a line: "<Car|Pedestrian|Cyclist> <score> <moving 0|1> x y z l w h yaw"; blank lines
// are skipped, anything else is a FormatError naming the line.
std::vector<Box> read_boxes(const std::filesystem::path& path);
// Numbers with 6 decimals, as the Python writer; creates the parent folders.
void write_boxes(const std::filesystem::path& path, const std::vector<Box>& boxes);

// ---------------------------------------------------------------- a sequence folder
// "000042" for 42.
std::string frame_name(std::size_t index);

// The scans velodyne/*.bin of a sequence folder, sorted by name; FileError when the folder has
// no velodyne/ or no scan.
std::vector<std::filesystem::path> list_scans(const std::filesystem::path& seq_dir);

struct KittiSequence {
  std::filesystem::path dir;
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
  std::filesystem::path scan_path(std::size_t i) const;
  std::filesystem::path label_path(std::size_t i) const;
  std::filesystem::path box_path(std::size_t i) const;
  bool has_labels(std::size_t i) const;

 private:
  std::size_t record_index(std::size_t i) const;
};

// Lists the scans and reads poses and times; FormatError when poses.txt has fewer lines than
// there are scans, or times.txt fewer than the poses need.
KittiSequence open_sequence(const std::filesystem::path& seq_dir);

}  // namespace insmos
