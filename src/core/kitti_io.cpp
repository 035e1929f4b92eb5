#include "insmos/kitti_io.hpp"

#include <algorithm>
#include <cerrno>
#include <charconv>
#include <cstdio>
#include <cstring>
#include <fstream>
#include <functional>
#include <system_error>

#include <Eigen/LU>

namespace insmos {

namespace fs = std::filesystem;

static_assert(__BYTE_ORDER__ == __ORDER_LITTLE_ENDIAN__,
              "KITTI files are little-endian; this reader copies bytes as they are");
static_assert(sizeof(float) == 4, "KITTI scans are float32");

namespace {

constexpr std::size_t kPointBytes = 4 * sizeof(float);
constexpr std::size_t kLabelBytes = sizeof(std::uint32_t);

std::string quoted(const fs::path& path) { return "'" + path.string() + "'"; }

std::string at_line(const fs::path& path, int line) {
  return quoted(path) + ":" + std::to_string(line) + ": ";
}

// ---------------------------------------------------------------- opening and closing files
void require_file(const fs::path& path) {
  std::error_code ec;
  const auto status = fs::status(path, ec);
  if (!fs::exists(status)) throw FileError(quoted(path) + ": no such file");
  if (fs::is_directory(status)) throw FileError(quoted(path) + ": is a folder, not a file");
}

std::ifstream open_in(const fs::path& path, std::ios::openmode mode) {
  require_file(path);
  std::ifstream in(path, mode);
  if (!in) throw FileError(quoted(path) + ": cannot open: " + std::strerror(errno));
  return in;
}

std::ofstream open_out(const fs::path& path, std::ios::openmode mode) {
  const fs::path parent = path.parent_path();
  std::error_code ec;
  if (!parent.empty()) fs::create_directories(parent, ec);
  if (ec) throw FileError(quoted(path) + ": cannot create its folder: " + ec.message());
  std::ofstream out(path, mode | std::ios::trunc);
  if (!out) throw FileError(quoted(path) + ": cannot open for writing: " + std::strerror(errno));
  return out;
}

void close_out(std::ofstream& out, const fs::path& path) {
  out.close();
  if (!out) throw FileError(quoted(path) + ": write failed");
}

// Size of a binary file, checked to be a whole number of records.
std::size_t record_count(const fs::path& path, std::size_t record_bytes, const char* what) {
  require_file(path);
  std::error_code ec;
  const std::uintmax_t bytes = fs::file_size(path, ec);
  if (ec) throw FileError(quoted(path) + ": cannot read its size: " + ec.message());
  if (bytes % record_bytes != 0) {
    throw FormatError(quoted(path) + ": size " + std::to_string(bytes) +
                      " bytes is not a multiple of " + std::to_string(record_bytes) + " (" +
                      what + "); truncated or not this kind of file");
  }
  return static_cast<std::size_t>(bytes / record_bytes);
}

void read_bytes(const fs::path& path, void* data, std::size_t bytes) {
  std::ifstream in = open_in(path, std::ios::binary);
  in.read(static_cast<char*>(data), static_cast<std::streamsize>(bytes));
  if (static_cast<std::size_t>(in.gcount()) != bytes) {
    throw FileError(quoted(path) + ": read " + std::to_string(in.gcount()) + " of " +
                    std::to_string(bytes) + " bytes");
  }
}

void write_bytes(const fs::path& path, const void* data, std::size_t bytes) {
  std::ofstream out = open_out(path, std::ios::binary);
  out.write(static_cast<const char*>(data), static_cast<std::streamsize>(bytes));
  close_out(out, path);
}

// ---------------------------------------------------------------- text files
std::vector<std::string_view> split(std::string_view line) {
  std::vector<std::string_view> tokens;
  std::size_t i = 0;
  while (true) {
    i = line.find_first_not_of(" \t\r\n\f\v", i);
    if (i == std::string_view::npos) return tokens;
    const std::size_t end = std::min(line.find_first_of(" \t\r\n\f\v", i), line.size());
    tokens.push_back(line.substr(i, end - i));
    i = end;
  }
}

std::string_view trim(std::string_view text) {
  const auto tokens = split(text);
  if (tokens.empty()) return {};
  const char* begin = tokens.front().data();
  const char* end = tokens.back().data() + tokens.back().size();
  return {begin, static_cast<std::size_t>(end - begin)};
}

std::optional<double> to_double(std::string_view token) {
  if (token.size() > 1 && token.front() == '+') token.remove_prefix(1);  // from_chars rejects '+'
  double value = 0.0;
  const auto [end, ec] = std::from_chars(token.data(), token.data() + token.size(), value);
  if (ec != std::errc() || end != token.data() + token.size()) return std::nullopt;
  return value;
}

using LineHandler = std::function<void(int line, std::string_view text,
                                       const std::vector<std::string_view>& tokens)>;

// Calls `handle` for every non-blank line (numbered from 1).
void for_each_line(const fs::path& path, const LineHandler& handle) {
  std::ifstream in = open_in(path, std::ios::in);
  std::string text;
  int line = 0;
  while (std::getline(in, text)) {
    ++line;
    const auto tokens = split(text);
    if (!tokens.empty()) handle(line, trim(text), tokens);
  }
  if (in.bad()) throw FileError(quoted(path) + ": read failed after line " + std::to_string(line));
}

std::vector<double> numbers(const fs::path& path, int line,
                            const std::vector<std::string_view>& tokens, std::size_t first = 0) {
  std::vector<double> values;
  values.reserve(tokens.size() - std::min(first, tokens.size()));
  for (std::size_t k = first; k < tokens.size(); ++k) {
    const auto value = to_double(tokens[k]);
    if (!value) {
      throw FormatError(at_line(path, line) + "'" + std::string(tokens[k]) + "' is not a number");
    }
    values.push_back(*value);
  }
  return values;
}

Eigen::Matrix4d from_row12(const double* values) {
  Eigen::Matrix4d m = Eigen::Matrix4d::Identity();
  for (int r = 0; r < 3; ++r) {
    for (int c = 0; c < 4; ++c) m(r, c) = values[4 * r + c];
  }
  return m;
}

std::string format_row12(const Eigen::Matrix4d& m) {
  std::string line;
  char buffer[32];
  for (int r = 0; r < 3; ++r) {
    for (int c = 0; c < 4; ++c) {
      std::snprintf(buffer, sizeof buffer, "%.12e", m(r, c));
      if (!line.empty()) line += ' ';
      line += buffer;
    }
  }
  return line;
}

Eigen::Isometry3d to_isometry(const Eigen::Matrix4d& m) {
  Eigen::Isometry3d pose = Eigen::Isometry3d::Identity();
  pose.matrix().topRows<3>() = m.topRows<3>();
  return pose;
}

// KITTI odometry sequence 00's rectified camera matrix, written as P0..P3 by write_calib.
Eigen::Matrix4d kitti_p0() {
  Eigen::Matrix4d p = Eigen::Matrix4d::Identity();
  p.topRows<3>() << 7.188560e+02, 0.0, 6.071928e+02, 0.0,  //
      0.0, 7.188560e+02, 1.852157e+02, 0.0,                 //
      0.0, 0.0, 1.0, 0.0;
  return p;
}

template <typename Moving>
void write_prediction_impl(const fs::path& path, std::size_t n, Moving&& is_moving) {
  std::vector<std::uint16_t> semantic(n);
  for (std::size_t i = 0; i < n; ++i) {
    semantic[i] = is_moving(i) ? kPredictionMovingId : kPredictionStaticId;
  }
  write_labels(path, semantic);
}

}  // namespace

// ---------------------------------------------------------------- scans
PointsXYZI read_scan(const fs::path& path) {
  const std::size_t n = record_count(path, kPointBytes, "x, y, z, intensity float32");
  PointsXYZI points(static_cast<Eigen::Index>(n), 4);
  read_bytes(path, points.data(), n * kPointBytes);
  return points;
}

void write_scan(const fs::path& path, const PointsXYZI& points) {
  write_bytes(path, points.data(), static_cast<std::size_t>(points.rows()) * kPointBytes);
}

// ---------------------------------------------------------------- labels
Labels read_labels(const fs::path& path, std::optional<std::size_t> expected_points) {
  const std::size_t n = record_count(path, kLabelBytes, "uint32 labels");
  if (expected_points && *expected_points != n) {
    throw FormatError(quoted(path) + ": " + std::to_string(n) + " labels for " +
                      std::to_string(*expected_points) + " points");
  }
  std::vector<std::uint32_t> raw(n);
  read_bytes(path, raw.data(), n * kLabelBytes);
  Labels labels;
  labels.semantic.resize(n);
  labels.instance.resize(n);
  for (std::size_t i = 0; i < n; ++i) {
    labels.semantic[i] = static_cast<std::uint16_t>(raw[i] & 0xFFFFu);
    labels.instance[i] = static_cast<std::uint16_t>(raw[i] >> 16);
  }
  return labels;
}

void write_labels(const fs::path& path, const std::vector<std::uint16_t>& semantic,
                  const std::vector<std::uint16_t>& instance) {
  if (!instance.empty() && instance.size() != semantic.size()) {
    throw FormatError(quoted(path) + ": " + std::to_string(semantic.size()) +
                      " semantic ids but " + std::to_string(instance.size()) + " instance ids");
  }
  std::vector<std::uint32_t> raw(semantic.size());
  for (std::size_t i = 0; i < raw.size(); ++i) {
    const std::uint32_t id = instance.empty() ? 0u : instance[i];
    raw[i] = static_cast<std::uint32_t>(semantic[i]) | (id << 16);
  }
  write_bytes(path, raw.data(), raw.size() * kLabelBytes);
}

void write_labels(const fs::path& path, const Labels& labels) {
  write_labels(path, labels.semantic, labels.instance);
}

std::vector<MosClass> mos_classes(const std::vector<std::uint16_t>& semantic) {
  std::vector<MosClass> classes(semantic.size());
  std::transform(semantic.begin(), semantic.end(), classes.begin(),
                 [](std::uint16_t id) { return mos_class(id); });
  return classes;
}

void write_prediction(const fs::path& path, const std::vector<bool>& moving) {
  write_prediction_impl(path, moving.size(), [&](std::size_t i) { return moving[i]; });
}

void write_prediction(const fs::path& path, const std::vector<std::uint8_t>& moving) {
  write_prediction_impl(path, moving.size(), [&](std::size_t i) { return moving[i] != 0; });
}

void write_prediction(const fs::path& path, const std::vector<MosClass>& classes) {
  write_prediction_impl(path, classes.size(),
                        [&](std::size_t i) { return classes[i] == MosClass::kMoving; });
}

// ---------------------------------------------------------------- calibration
Eigen::Matrix4d Calibration::matrix(const std::string& name) const {
  const auto it = entries.find(name);
  if (it == entries.end()) throw FormatError(quoted(source) + ": no '" + name + ":' line");
  if (it->second.size() != 12) {
    throw FormatError(quoted(source) + ": '" + name + ":' has " +
                      std::to_string(it->second.size()) + " numbers, expected 12 (a 3x4 matrix)");
  }
  return from_row12(it->second.data());
}

Calibration read_calib(const fs::path& path) {
  Calibration calib;
  calib.source = path;
  for_each_line(path, [&](int line, std::string_view text, const auto&) {
    const std::size_t colon = text.find(':');
    const std::string name(trim(text.substr(0, std::min(colon, text.size()))));
    if (colon == std::string_view::npos || name.empty()) {
      throw FormatError(at_line(path, line) + "expected 'NAME: numbers', got '" +
                        std::string(text) + "'");
    }
    calib.entries[name] = numbers(path, line, split(text.substr(colon + 1)));
  });
  return calib;
}

void write_calib(const fs::path& path, const Eigen::Matrix4d& tr) {
  std::ofstream out = open_out(path, std::ios::out);
  const std::string p0 = format_row12(kitti_p0());
  for (int i = 0; i < 4; ++i) out << 'P' << i << ": " << p0 << '\n';
  out << "Tr: " << format_row12(tr) << '\n';
  close_out(out, path);
}

// ---------------------------------------------------------------- poses
std::vector<Eigen::Matrix4d> read_pose_matrices(const fs::path& path) {
  std::vector<Eigen::Matrix4d> matrices;
  for_each_line(path, [&](int line, std::string_view, const auto& tokens) {
    if (tokens.size() != 12) {
      throw FormatError(at_line(path, line) + "expected 12 numbers (a 3x4 pose), got " +
                        std::to_string(tokens.size()));
    }
    matrices.push_back(from_row12(numbers(path, line, tokens).data()));
  });
  return matrices;
}

Poses read_poses(const fs::path& poses_path, const Eigen::Matrix4d& tr) {
  const std::vector<Eigen::Matrix4d> camera = read_pose_matrices(poses_path);
  if (camera.empty()) throw FormatError(quoted(poses_path) + ": no poses");
  const Eigen::Matrix4d tr_inv = tr.inverse();
  const Eigen::Matrix4d left = tr_inv * camera.front().inverse();
  Poses poses;
  poses.reserve(camera.size());
  for (const Eigen::Matrix4d& p : camera) poses.push_back(to_isometry(left * p * tr));
  return poses;
}

Poses read_sequence_poses(const fs::path& seq_dir) {
  const fs::path calib_path = seq_dir / "calib.txt";
  const Eigen::Matrix4d tr = fs::exists(calib_path) ? read_calib(calib_path).matrix("Tr")
                                                    : Eigen::Matrix4d::Identity();
  return read_poses(seq_dir / "poses.txt", tr);
}

void write_poses(const fs::path& path, const Poses& lidar_poses, const Eigen::Matrix4d& tr) {
  std::ofstream out = open_out(path, std::ios::out);
  if (!lidar_poses.empty()) {
    const Eigen::Matrix4d first_inv = lidar_poses.front().matrix().inverse();
    const Eigen::Matrix4d tr_inv = tr.inverse();
    for (const Eigen::Isometry3d& pose : lidar_poses) {
      out << format_row12(tr * first_inv * pose.matrix() * tr_inv) << '\n';
    }
  }
  close_out(out, path);
}

// ---------------------------------------------------------------- times
std::vector<double> read_times(const fs::path& path) {
  std::vector<double> times;
  for_each_line(path, [&](int line, std::string_view, const auto& tokens) {
    if (tokens.size() != 1) {
      throw FormatError(at_line(path, line) + "expected one number (seconds), got " +
                        std::to_string(tokens.size()));
    }
    times.push_back(numbers(path, line, tokens).front());
  });
  return times;
}

void write_times(const fs::path& path, const std::vector<double>& times) {
  std::ofstream out = open_out(path, std::ios::out);
  char buffer[32];
  for (double t : times) {
    std::snprintf(buffer, sizeof buffer, "%.6e", t);
    out << buffer << '\n';
  }
  close_out(out, path);
}

// ---------------------------------------------------------------- boxes
std::vector<Box> read_boxes(const fs::path& path) {
  std::vector<Box> boxes;
  for_each_line(path, [&](int line, std::string_view text, const auto& tokens) {
    const auto cls = tokens.size() == 10 ? parse_class(tokens[0]) : std::nullopt;
    if (!cls || (tokens[2] != "0" && tokens[2] != "1")) {
      throw FormatError(at_line(path, line) +
                        "expected '<Car|Pedestrian|Cyclist> score moving(0|1) x y z l w h yaw', "
                        "got '" + std::string(text) + "'");
    }
    const std::vector<double> v = numbers(path, line, tokens, 3);
    Box box;
    box.cls = *cls;
    box.score = numbers(path, line, {tokens[1]}).front();
    box.moving = tokens[2] == "1";
    box.center = Eigen::Vector3d(v[0], v[1], v[2]);
    box.size = Eigen::Vector3d(v[3], v[4], v[5]);
    box.yaw = v[6];
    boxes.push_back(box);
  });
  return boxes;
}

void write_boxes(const fs::path& path, const std::vector<Box>& boxes) {
  std::ofstream out = open_out(path, std::ios::out);
  char buffer[512];
  for (const Box& b : boxes) {
    std::snprintf(buffer, sizeof buffer, "%s %.6f %d %.6f %.6f %.6f %.6f %.6f %.6f %.6f\n",
                  class_name(b.cls), b.score, b.moving ? 1 : 0, b.center.x(), b.center.y(),
                  b.center.z(), b.size.x(), b.size.y(), b.size.z(), b.yaw);
    out << buffer;
  }
  close_out(out, path);
}

// ---------------------------------------------------------------- a sequence folder
std::string frame_name(std::size_t index) {
  char buffer[32];
  std::snprintf(buffer, sizeof buffer, "%06zu", index);
  return buffer;
}

std::vector<fs::path> list_scans(const fs::path& seq_dir) {
  const fs::path velodyne = seq_dir / "velodyne";
  std::error_code ec;
  if (!fs::is_directory(velodyne, ec)) {
    throw FileError(quoted(seq_dir) + ": no velodyne/ folder (not a SemanticKITTI sequence)");
  }
  std::vector<fs::path> scans;
  for (fs::directory_iterator it(velodyne, ec), end; !ec && it != end; it.increment(ec)) {
    if (it->path().extension() == ".bin" && it->is_regular_file(ec)) scans.push_back(it->path());
  }
  if (ec) throw FileError(quoted(velodyne) + ": cannot list: " + ec.message());
  if (scans.empty()) throw FileError(quoted(velodyne) + ": no .bin scans");
  std::sort(scans.begin(), scans.end());
  return scans;
}

namespace {

// Frame names are scan numbers that index poses.txt (so a folder holding scans 20-39 of a
// sequence finds pose 20), unless poses.txt has fewer lines; same rule as the Python reader.
bool frames_index_poses(const std::vector<std::string>& frames, std::size_t n_poses) {
  if (n_poses == 0 || frames.empty()) return false;
  const std::string& last = frames.back();
  std::size_t value = 0;
  const auto [end, ec] = std::from_chars(last.data(), last.data() + last.size(), value);
  return ec == std::errc() && end == last.data() + last.size() && value < n_poses;
}

void check_count(const fs::path& path, std::size_t have, std::size_t need, const char* what) {
  if (have < need) {
    throw FormatError(quoted(path) + ": " + std::to_string(have) + " " + what + " for " +
                      std::to_string(need) + " scans");
  }
}

}  // namespace

fs::path KittiSequence::scan_path(std::size_t i) const {
  return dir / "velodyne" / (frames.at(i) + ".bin");
}

fs::path KittiSequence::label_path(std::size_t i) const {
  return dir / "labels" / (frames.at(i) + ".label");
}

fs::path KittiSequence::box_path(std::size_t i) const {
  return dir / "boxes" / (frames.at(i) + ".txt");
}

bool KittiSequence::has_labels(std::size_t i) const {
  std::error_code ec;
  return fs::is_regular_file(label_path(i), ec);
}

std::size_t KittiSequence::record_index(std::size_t i) const {
  if (i >= frames.size()) {
    throw std::out_of_range(quoted(dir) + ": scan " + std::to_string(i) + " of " +
                            std::to_string(frames.size()));
  }
  return frames_are_indices ? std::stoul(frames[i]) : i;
}

const Eigen::Isometry3d& KittiSequence::pose(std::size_t i) const {
  if (poses.empty()) throw FileError(quoted(dir / "poses.txt") + ": no such file");
  return poses.at(record_index(i));
}

double KittiSequence::time(std::size_t i) const { return times.at(record_index(i)); }

KittiSequence open_sequence(const fs::path& seq_dir) {
  KittiSequence seq;
  seq.dir = seq_dir;
  for (const fs::path& scan : list_scans(seq_dir)) seq.frames.push_back(scan.stem().string());
  const fs::path poses_path = seq_dir / "poses.txt";
  if (fs::exists(poses_path)) {
    seq.poses = read_sequence_poses(seq_dir);
    check_count(poses_path, seq.poses.size(), seq.frames.size(), "poses");
  }
  seq.frames_are_indices = frames_index_poses(seq.frames, seq.poses.size());
  const std::size_t records =
      seq.frames_are_indices ? std::stoul(seq.frames.back()) + 1 : seq.frames.size();
  const fs::path times_path = seq_dir / "times.txt";
  if (fs::exists(times_path)) {
    seq.times = read_times(times_path);
    check_count(times_path, seq.times.size(), records, "times");
  } else {
    seq.times.resize(records);
    for (std::size_t k = 0; k < records; ++k) seq.times[k] = 0.1 * static_cast<double>(k);
  }
  return seq;
}

}  // namespace insmos
