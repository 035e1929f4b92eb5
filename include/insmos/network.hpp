// The InsMOS network in C++: MotionNet -> instance detection -> upsample fusion, from an exported
// model (model.hpp). Mirrors training/insmos_train/network.py; the stage files are motion_net.hpp,
// detector.hpp and fusion.hpp, the box geometry box_ops.hpp. ROS-free. docs/NETWORK_CPP.md.
#pragma once

#include <cstdint>
#include <map>
#include <memory>
#include <string>
#include <utility>
#include <vector>

#include <Eigen/Core>

#include "insmos/box_ops.hpp"      // Detections
#include "insmos/decision.hpp"     // Logits
#include "insmos/scan_window.hpp"  // Window
#include "insmos/trace.hpp"        // StageTimes, NetworkTrace
#include "insmos/types.hpp"        // Box, PointsXYZI

namespace insmos {

class Model;       // model.hpp: the loaded NAME.json + NAME.safetensors
class ThreadPool;    // thread_pool.hpp
class MotionStream;  // motion_stream.hpp

/// What one forward pass gives for the current scan's valid points.
struct NetworkOutput {
  Logits motion_logits;     // MotionNet's (unlabeled, static, moving) per current point
  Logits logits;            // final logits per current point (0, 0, 0 outside the detection range)
  std::vector<Box> boxes;   // decoded + NMS'd detections (moving = false; the refinement decides)
  Detections detections;    // the same boxes in double precision, labels as ints (NMS order)
  double input_ms = 0;      // 4D quantisation + voxelisation of the window (forward(Window) only)
  double motion_net_ms = 0, detector_ms = 0, fusion_ms = 0;
  /// Finer stages in run order, disjoint ("input", "motion_net.stem", "motion_net.down.0", …,
  /// "detector.voxelize", "detector.encoder", …, "fusion.up8", …), milliseconds. A sparse layer's
  /// time includes building its coordinate sets and kernel maps when it is the first to need them.
  StageTimes stage_ms;
  /// The same stages in process CPU time (every thread of the process; with one thread, the work
  /// of the stage even on a busy machine).
  StageTimes stage_cpu_ms;
};

/// The network's input after quantisation: the unique 4D sites of the window and, for the current
/// scan, each point's site and the points themselves.
struct NetworkInput {
  std::vector<int32_t> coords4d;      // V × 4 (x, y, z, t), in order of their first point
  std::vector<int32_t> point_site4d;  // one per current point: its row in coords4d
  PointsXYZI points;                  // the current scan's points (x, y, z, intensity)
};

/// Quantises the window like scan_window.quantize_4d (floor(p / voxel_size), the division in
/// float32) and voxelises it (sparse.voxelize: sites in order of first appearance). An odometry
/// window (Window::cells) gives each scan's cells minus odometry_anchor(current pose), time −j.
NetworkInput make_network_input(const Window& window, double voxel_size, ThreadPool* pool = nullptr);

class Network {
 public:
  /// Builds the layers from the model's config and tensors (BatchNorm folded here).
  Network(const Model& model, ThreadPool* pool);
  ~Network();
  Network(const Network&) = delete;
  Network& operator=(const Network&) = delete;

  /// A streamable model (causal, odometry frame: MotionNetConfig::streamable) with streaming on
  /// computes MotionNet on the current scan's slice only, from the cached slices of the scans
  /// before it (motion_stream.hpp): call it on every window of the stream, in order.
  NetworkOutput forward(const Window& window);
  /// The same, recording the intermediate tensors into `trace` when it is not null (streamed:
  /// MotionNet's inner layers are not recorded).
  NetworkOutput forward(const Window& window, NetworkTrace* trace);
  /// From an already quantised input (the parity tests feed the Python side's).
  NetworkOutput forward(const NetworkInput& input, NetworkTrace* trace = nullptr);

  /// A scan that joins the window without being answered (Segmenter::remember): a streaming
  /// network computes and caches its MotionNet slice, so that the later scans' windows read it as
  /// if it had been answered; the windowed pass keeps nothing between scans (the window itself
  /// holds the scan), so there it does nothing. Call it in stream order, like forward().
  void remember(const Window& window);

  /// On (the default): MotionNet computes only the current scan's sites and what they depend on
  /// (exact pruning, motion_net.hpp); off: every site of the window (for checks and benchmarks).
  void set_pruning(bool on);
  /// On (the default): a streamable model streams (forward(Window)); off: the windowed pass.
  /// Either switch starts the stream afresh.
  void set_streaming(bool on);
  /// True when forward(Window) streams (a streamable model, streaming on).
  bool streams() const;
  /// Forgets the cached slices (a window reset; the stream also restarts on a stamp that does
  /// not increase).
  void reset_stream();
  /// The stream's state (cache size), null for a model that cannot stream.
  const MotionStream* stream() const;

 private:
  struct Impl;
  std::unique_ptr<Impl> impl_;
};

}  // namespace insmos
