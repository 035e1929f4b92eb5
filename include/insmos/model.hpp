// An exported InsMOS model: NAME.json (format "insmos-model", version 1: config, bn_eps, the
// tensor manifest, the name of the weights file) + NAME.safetensors (fp32 tensors under their
// PyTorch names, BatchNorm stored beside each conv). Mirrors training/insmos_train/export.py.
// ROS-free.
//
// The loader parses the architecture from `config`, derives the name and shape of every tensor
// the architecture needs (expected_tensors) and checks each of them in the manifest and in the
// safetensors header (dtype F32, shape, data inside the file). Every failure is a ModelError whose
// message names the file and the offending field or tensor. Tensors the architecture does not use
// are ignored (as the Python loader does).
#pragma once

#include <array>
#include <cstdint>
#include <map>
#include <optional>
#include <stdexcept>
#include <string>
#include <vector>

#include "insmos/box_filter.hpp"
#include "insmos/decision.hpp"          // DecisionConfig
#include "insmos/nn/dense_conv.hpp"     // Conv2dWeight, ConvTranspose2dWeight
#include "insmos/nn/sparse_conv.hpp"    // ConvWeight
#include "insmos/nn/sparse_tensor.hpp"  // Vec4i
#include "insmos/refinement.hpp"        // RefinementConfig
#include "insmos/scan_window.hpp"       // WindowConfig

namespace insmos {

class ModelError : public std::runtime_error {
 public:
  using std::runtime_error::runtime_error;
};

// ---------------------------------------------------------------- the architecture (config)
/// Where MotionNet's 4D cells are cut (motion_net.frame): "sensor", the window's scans aligned
/// into the current sensor frame; "odometry", each scan's own points through its own pose
/// (scan_window.hpp odometry_cells), relative to a multiple-of-8 anchor near the current sensor.
enum class MotionFrame { kSensor, kOdometry };

struct MotionNetConfig {
  double voxel_size = 0.1;
  Vec4i stem_kernel{5, 5, 5, 1};
  Vec4i block_kernel{3, 3, 3, 3};
  std::array<int, 4> enc_widths{8, 8, 16, 32};  // stem, b1, b2, b3
  std::array<int, 3> dec_widths{32, 16, 8};     // u2, u1, u0
  /// motion_net.causal: every submanifold kernel's t pad is k_t − 1, so a conv at scan t reads
  /// scans t − (k_t − 1) .. t only (motion_net.hpp motion_kernel). Old model files lack the key.
  bool causal = false;
  MotionFrame frame = MotionFrame::kSensor;
  /// Causal and in the odometry frame: a scan's features never change once computed, so the
  /// core can compute each scan once (motion_stream.hpp).
  bool streamable() const { return causal && frame == MotionFrame::kOdometry; }
  /// The voxel size a ScanWindow cuts each pushed scan's odometry cells with (odometry frame), else none.
  std::optional<double> odometry_voxel() const {
    return frame == MotionFrame::kOdometry ? std::optional<double>(voxel_size) : std::nullopt;
  }
};

struct DetectorConfig {
  bool enabled = true;
  std::array<double, 6> point_range{-60, -50, -3, 60, 50, 1};  // x, y, z min, then max (m)
  double voxel_size = 0.1;
  int max_points_per_voxel = 5;
  std::array<int, 5> widths{16, 16, 32, 64, 128};  // conv_input, conv1, conv2, conv3, conv4
  int out_width = 128, bev_width = 128, bev_layers = 5, up_width = 256;
  std::vector<std::string> classes{"Car", "Pedestrian", "Cyclist"};
  double score_threshold = 0.1;
  int peak_kernel = 0;  // <= 1: no peak extraction; else odd
  int pre_max = 4096;
  double nms_iou = 0.01;
  int post_max = 500;

  /// Voxel grid (x, y, z) of the point range: round((max − min) / voxel_size).
  Vec4i grid_shape() const;
  /// Cells along z after the encoder (three k3 s2 p1 stages, then conv_out k3 s2 p0).
  int bev_height() const;
  /// Heatmap cell (m): voxel_size · 8 / 2.
  double bev_cell() const { return voxel_size * 8 / 2; }
  int n_classes() const { return static_cast<int>(classes.size()); }
  /// Bytes of the largest dense BEV tensor a scan allocates (float32); the loader rejects a
  /// model above kMaxBevMapBytes with a clear error instead of letting a scan exhaust memory.
  double largest_bev_map_bytes() const;
  static constexpr double kMaxBevMapBytes = 1024.0 * 1024 * 1024;  // 1 GiB: the shipped lite needs 14 MiB
};

struct FusionConfig {
  bool enabled = true;
  std::vector<int> instance_levels{8, 4, 2, 1};
  bool has_level(int stride) const;
};

struct BnEps {
  double motion_net = 1e-5, detector = 1e-3, fusion = 1e-3;
};

struct ModelConfig {
  MotionNetConfig motion_net;
  DetectorConfig detector;
  FusionConfig fusion;
};

/// Name -> shape of every tensor the architecture of `config` needs (the names of the PyTorch
/// state dict: "motion_net.stem.conv.weight" …).
std::map<std::string, std::vector<int64_t>> expected_tensors(const ModelConfig& config);

// ---------------------------------------------------------------- safetensors
/// A whole .safetensors file in memory: 8-byte little-endian header length, JSON header
/// {name: {dtype, shape, data_offsets}}, raw data. The constructor checks the header and that
/// every entry's data lies inside the file; errors are ModelErrors naming the file and tensor.
class SafetensorsFile {
 public:
  struct Entry {
    std::string dtype;  // "F32", "I32", "I64", "U8", ...
    std::vector<int64_t> shape;
    uint64_t begin = 0, end = 0;  // byte offsets into the data
    int64_t numel() const;
  };

  explicit SafetensorsFile(const std::string& path);
  const std::string& path() const { return path_; }
  const std::map<std::string, Entry>& entries() const { return entries_; }
  bool has(const std::string& name) const { return entries_.count(name) != 0; }
  const Entry& entry(const std::string& name) const;  // ModelError when absent
  const unsigned char* data(const Entry& e) const { return bytes_.data() + data_start_ + e.begin; }
  /// F32 tensor values (ModelError for another dtype or a size that does not match the shape).
  std::vector<float> floats(const std::string& name) const;
  /// I32, I64 (range-checked), U8 or BOOL values as int32.
  std::vector<int32_t> ints(const std::string& name) const;

 private:
  std::string path_;
  std::vector<unsigned char> bytes_;
  uint64_t data_start_ = 0;
  std::map<std::string, Entry> entries_;
};

// ---------------------------------------------------------------- the model
/// What the loaded model is (from NAME.json).
struct ModelInfo {
  std::string path;                       // the .json
  std::string name;                       // config name ("lite", "paper", ...)
  WindowConfig window;                    // N, delta_t, max_range the model was trained with
  std::vector<std::string> class_names;   // detection classes, index = Box::cls
  RefinementConfig refinement;            // the model's refinement defaults
  DecisionConfig decision;                // how logits become moving labels (argmax if the model has none)
  /// config.detector.min_box_score (per class; optional: a model without it answers every box).
  MinBoxScore min_box_score{};
};

struct Tensor {
  std::vector<int64_t> shape;
  std::vector<float> data;
  int64_t numel() const { return static_cast<int64_t>(data.size()); }
};

class Model {
 public:
  /// Loads NAME.json and the safetensors file it names (beside it). Throws ModelError.
  explicit Model(const std::string& json_path);

  const ModelInfo& info() const { return info_; }
  const ModelConfig& config() const { return config_; }
  const BnEps& bn_eps() const { return bn_eps_; }
  const std::string& path() const { return info_.path; }

  bool has_tensor(const std::string& name) const { return tensors_.count(name) != 0; }
  /// A checked tensor; ModelError naming it when the model has none of that name.
  const Tensor& tensor(const std::string& name) const;
  const std::map<std::string, Tensor>& tensors() const { return tensors_; }

  // Layer weights, BatchNorm folded (eps from bn_eps):
  /// PREFIX.conv.weight [K, c_in, c_out] + PREFIX.bn.{weight, bias, running_mean, running_var}.
  ConvWeight sparse_conv_bn(const std::string& prefix, double eps) const;
  /// PREFIX.linear.weight [c_out, c_in] + PREFIX.linear.bias as a 1-tap ConvWeight.
  ConvWeight sparse_linear(const std::string& prefix) const;
  /// CONV.weight [c_out, c_in, kh, kw] (+ CONV.bias when `bias`), then BN.* folded when `bn` is
  /// not empty.
  Conv2dWeight conv2d(const std::string& conv, bool bias, const std::string& bn = "", double eps = 0) const;
  /// CONV.weight [c_in, c_out, kh, kw], BN.* folded.
  ConvTranspose2dWeight conv_transpose2d_bn(const std::string& conv, const std::string& bn, double eps) const;

 private:
  std::vector<float> vector_of(const std::string& name) const;

  ModelInfo info_;
  ModelConfig config_;
  BnEps bn_eps_;
  std::map<std::string, Tensor> tensors_;  // the ones the architecture needs, checked
};

}  // namespace insmos
