// Streaming MotionNet (issue 15, lever 4; docs/DESIGN.md "Streaming MotionNet", docs/NETWORK_CPP.md).
// ROS-free.
//
// With causal kernels (motion_net.causal) and odometry-frame cells (motion_net.frame = "odometry")
// a scan's sites and features at every layer are the same in every window that holds it, so the
// current scan's logits need, per layer, only the current scan's slice, computed from the
// current scan and the cached slices of the k_t − 1 scans before it that the layer's temporal
// convs read. MotionStream computes that one slice through every layer, per scan, and keeps it:
//   * the input of every temporal conv (the stem when its k_t > 1; per BasicBlock the input of
//     conv1 and conv2, which share the block's sites) is cached per scan;
//   * which past scans a conv reads is the window's: the scan at offset j (the ScanWindow stamp
//     rule) sits at time −j; a scan that never reached the core has no slice (as the windowed
//     pass has no sites there);
//   * the down/up convs (k_t = 1), the shortcuts and the output layer read the current slice only.
// The result is the windowed causal pass's (MotionNet::forward) on regularly timed data, bit
// for bit: each conv sums the same pairs in the same tap order (the engine's per-row arithmetic
// does not depend on the other sites of the set). Cached slices are dropped once no later scan's
// window can place them within reach; a stamp that does not increase clears the cache.
#pragma once

#include <array>
#include <cstdint>
#include <deque>
#include <optional>
#include <utility>
#include <vector>

#include "insmos/motion_net.hpp"

namespace insmos {

class MotionStream {
 public:
  /// A past scan of the current window: its offset j (time −j) and its push id (Window::ids).
  struct Past {
    int j;
    uint64_t id;
  };

  /// Runs `net`'s layers (kept by reference: it must outlive the stream); delta_t: the window's
  /// scan period (s), for dropping slices no later window can read.
  MotionStream(const MotionNet& net, double delta_t);

  /// The 3 logits per site of the current scan: `sites` (n × 4, t = 0, distinct, relative to
  /// anchor()) of scan `id` with `stamp`; `past`: the window's earlier scans. Caches the scan's
  /// slices. Records motion_net.stem, .down.i, .up.i, .out times in `marks`.
  FeatureMatrix push(uint64_t id, double stamp, std::vector<int32_t> sites, const std::vector<Past>& past,
                     ThreadPool* pool, StageMarks* marks = nullptr);

  /// The stream's anchor cell for a scan whose own anchor (odometry_anchor) is `scan_anchor`:
  /// the first scan's, kept while the scans stay within kReanchorCells of it, else moved to
  /// scan_anchor with every cached slice shifted by the difference (a multiple of
  /// kOdometryAnchorStep, so no feature changes). Call it before push().
  std::array<int64_t, 3> anchor_for(const std::array<int64_t, 3>& scan_anchor);
  /// Beyond this many cells from the anchor (any axis) the stream re-anchors: the sites of a scan
  /// within max_range stay packable (|c| <= 32767) for any voxel size >= 0.01 m at 150 m.
  static constexpr int64_t kReanchorCells = 8192;

  void clear();
  /// Scans whose slices are cached, and the bytes their sites and features hold.
  size_t cached_scans() const { return cache_.size(); }
  int64_t cached_bytes() const;

 private:
  // A temporal conv's input on one scan: the sites (n × 4, t = 0) and the features of each conv
  // that reads them (a block: conv1's input, conv2's input).
  struct Layer {
    std::vector<int32_t> sites;
    std::vector<FeatureMatrix> feats;
  };
  struct Scan {
    uint64_t id;
    double stamp;
    Layer stem;  // only when the stem's k_t > 1
    std::array<Layer, 3> down, up;
  };
  // The cached slices a conv reads: (j, the layer on scan j) for the window scans j <= its reach.
  using PastLayers = std::vector<std::pair<int, const Layer*>>;
  // A BasicBlock on the current slice x, reading the past slices of its input; keeps x's sites
  // and its two convs' inputs in `keep`. `sets`: the stacked set and its current slice, made
  // here when −1 (a block on the same sites and past scans may pass them on).
  SparseTensor block(const SparseTensor& x, const PastLayers& past, const MotionNet::Block& b, Layer& keep,
                     std::pair<int, int>& sets) const;
  void drop_unreachable(double stamp);

  const MotionNet& net_;
  double delta_t_;
  int reach_;  // the largest t pad of the stem and the blocks
  std::deque<Scan> cache_;  // oldest first
  std::optional<std::array<int64_t, 3>> anchor_;
  std::optional<double> last_stamp_;
};

}  // namespace insmos
