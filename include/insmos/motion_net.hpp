// MotionNet: the 4D sparse U-Net over the aligned scan window (DESIGN §3.1), from an exported
// model. Mirrors training/insmos_train/motion_net.py. ROS-free.
#pragma once

#include <array>
#include <optional>
#include <vector>

#include "insmos/nn/padded_conv.hpp"
#include "insmos/nn/sparse_conv.hpp"
#include "insmos/trace.hpp"  // NetworkTrace, StageMarks

namespace insmos {

class Model;
struct MotionNetConfig;  // model.hpp
class MotionStream;      // motion_stream.hpp

/// The constant input feature of every 4D voxel.
constexpr float kMotionInputFeature = 0.5f;

/// The MotionNet input: the unique 4D sites (V × 4, x, y, z, t) with the constant feature.
SparseTensor window_tensor(CoordinateManager& manager, std::vector<int32_t> coords4d);

/// How many past scans each tensor of MotionNet's U-Net must cover so that its output covers
/// `depth` past scans (t >= −depth), as motion_net.plan_depths in Python: level[i] the encoder
/// level i (stem, down.0–2), up[i] up.i's block output, up_in[i] up.i's input. No depth: all.
/// The stem's input is sliced by MotionNet::forward; the plan covers the U-Net.
struct PruningPlan {
  std::array<std::optional<int32_t>, 4> level;
  std::array<std::optional<int32_t>, 3> up, up_in;
};
PruningPlan plan_depths(std::optional<int32_t> depth, int block_reach);

/// A MotionNet submanifold kernel (motion_net.kernel_pad in Python): pads centred in x, y, z
/// ((k − 1) / 2); in t centred, or, causal, k_t − 1, so that a conv at scan t reads scans
/// t − (k_t − 1) .. t (a conv reads in[o + off], off = tap − pad). An even k_t without causal
/// has no centre: std::invalid_argument.
Kernel motion_kernel(const Vec4i& size, bool causal);

/// How many scans before a site a submanifold conv with this kernel reads (its t pad); a centred
/// kernel reads as many after it, a causal one none.
inline int temporal_reach(const Kernel& k) { return k.pad[3]; }

/// How many scans before the current one the current scan's logits can depend on
/// (motion_net.past_reach): the pruning plan's stem level plus the stem's own reach.
int past_reach(const MotionNetConfig& cfg);

/// A causal MotionNet must see every scan its current logits depend on: n_scans >= past_reach + 1
/// (motion_net.check_window). std::invalid_argument saying so otherwise; nothing for a centred one.
void check_window(const MotionNetConfig& cfg, int n_scans);

class MotionNet {
 public:
  /// Reads motion_net.* from the model, BatchNorm folded (eps bn_eps.motion_net).
  explicit MotionNet(const Model& model);

  /// The 3 logits (unlabeled, static, moving) per stride-1 site of x with t >= −depth (every
  /// site without a depth). Exact pruning: each layer is computed only on the time slice its
  /// consumers read (motion_net.py's module doc), so the logits equal the unpruned pass's.
  /// Records motion_net.stem, motion_net.down.{0,1,2}, motion_net.up.{0,1,2} and motion_net.out
  /// in `trace`, and their times in `marks` (building each level's sets and maps apart: NAME.maps).
  SparseTensor forward(const SparseTensor& x, std::optional<int32_t> depth = std::nullopt,
                       NetworkTrace* trace = nullptr, StageMarks* marks = nullptr) const;

 private:
  friend class MotionStream;  // runs these layers scan by scan (motion_stream.hpp)
  struct Block {
    PaddedConv conv;  // the strided (down) or transposed (up) k2 conv
    PaddedConv conv1, conv2, shortcut;
    bool has_shortcut = false;
  };
  Kernel stem_kernel_, block_kernel_, down_kernel_;
  PaddedConv stem_;
  std::array<Block, 3> down_, up_;
  PaddedConv out_;
};

}  // namespace insmos
