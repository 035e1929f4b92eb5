// The whole network (include/insmos/network.hpp), as training/insmos_train/network.py.
#include "insmos/network.hpp"

#include <algorithm>
#include <array>
#include <chrono>
#include <cmath>
#include <optional>

#include "insmos/detector.hpp"
#include "insmos/fusion.hpp"
#include "insmos/model.hpp"
#include "insmos/motion_net.hpp"
#include "insmos/motion_stream.hpp"
#include "insmos/nn/thread_pool.hpp"

namespace insmos {

namespace {

using Clock = std::chrono::steady_clock;
double ms_since(Clock::time_point t0) { return std::chrono::duration<double, std::milli>(Clock::now() - t0).count(); }

Box to_box(const BoxParams& b, int label, double score) {
  Box box;
  box.cls = static_cast<ObjectClass>(label);
  box.score = score;
  box.moving = false;
  box.center = Eigen::Vector3d(b[0], b[1], b[2]);
  box.size = Eigen::Vector3d(b[3], b[4], b[5]);
  box.yaw = b[6];
  return box;
}

}  // namespace

// ---------------------------------------------------------------- the input
namespace {

// A cell as int32; beyond the packable range it is clamped to ±1e9, which voxelize() reports
// (out_of_range) instead of a silent wrap.
int32_t clamp_cell(int64_t c) {
  constexpr int64_t kFar = 1000000000;
  return static_cast<int32_t>(std::max(-kFar, std::min(kFar, c)));
}

// Voxelises 4D cells (n × 4) made of runs: run r is rows [run_begin[r], run_begin[r + 1]) with
// time run_t[r]. The first n_current rows are the current scan's points.
NetworkInput voxelize_runs(const std::vector<int32_t>& cells, const std::vector<int64_t>& run_begin,
                           const std::vector<int32_t>& run_t, int64_t n_current, ThreadPool* pool) {
  // Sites of different t never coincide: when every run has its own t, the sites in order of
  // first appearance over the window are the runs' own, run after run. Voxelising run by run
  // gives the same sites and order, is faster (smaller sorts) and runs in parallel. Any other
  // layout (a t in two runs) is voxelised whole.
  std::vector<int32_t> sorted_t = run_t;
  std::sort(sorted_t.begin(), sorted_t.end());
  const bool disjoint = std::adjacent_find(sorted_t.begin(), sorted_t.end()) == sorted_t.end();
  NetworkInput in;
  if (!disjoint || run_t.size() <= 1) {
    Voxelization v = voxelize(cells, 4);
    in.coords4d = std::move(v.sites);
    in.point_site4d.assign(v.point_to_site.begin(), v.point_to_site.begin() + n_current);
    return in;
  }
  const size_t runs = run_t.size();
  std::vector<Voxelization> parts(runs);
  auto one = [&](int64_t r, int) {
    const int64_t b = run_begin[static_cast<size_t>(r)], e = run_begin[static_cast<size_t>(r) + 1];
    parts[static_cast<size_t>(r)] = voxelize(cells.data() + 4 * b, e - b, 4);
  };
  if (pool)
    pool->parallel_for(static_cast<int64_t>(runs), one);
  else
    for (size_t r = 0; r < runs; ++r) one(static_cast<int64_t>(r), 0);
  size_t total = 0;
  for (const Voxelization& v : parts) total += v.sites.size();
  in.coords4d.reserve(total);
  std::vector<int32_t> offset(runs + 1, 0);
  for (size_t r = 0; r < runs; ++r) {
    offset[r + 1] = offset[r] + static_cast<int32_t>(parts[r].num_sites());
    in.coords4d.insert(in.coords4d.end(), parts[r].sites.begin(), parts[r].sites.end());
  }
  // the sites of the first n_current points (the current scan: normally the first run)
  in.point_site4d.resize(static_cast<size_t>(n_current));
  for (size_t r = 0; r < runs && run_begin[r] < n_current; ++r)
    for (int64_t i = run_begin[r]; i < std::min<int64_t>(run_begin[r + 1], n_current); ++i)
      in.point_site4d[static_cast<size_t>(i)] = offset[r] + parts[r].point_to_site[static_cast<size_t>(i - run_begin[r])];
  return in;
}

// Odometry windows: every scan's cells minus the current scan's anchor, time −j.
NetworkInput odometry_input(const Window& window, double voxel_size, ThreadPool* pool) {
  if (window.cells.size() != window.offsets.size())
    throw std::invalid_argument("make_network_input: an odometry window needs the cells of every scan");
  const std::array<int64_t, 3> anchor = odometry_anchor(window.pose, voxel_size);
  std::vector<int64_t> run_begin{0};
  std::vector<int32_t> run_t;
  for (size_t r = 0; r < window.cells.size(); ++r) {
    if (!window.cells[r]) throw std::invalid_argument("make_network_input: a window scan has no odometry cells");
    run_begin.push_back(run_begin.back() + static_cast<int64_t>(window.cells[r]->size() / 3));
    run_t.push_back(-window.offsets[r]);
  }
  if (run_begin[1] != window.n_current)
    throw std::invalid_argument("make_network_input: the current scan's cells do not match its points");
  const int64_t n = run_begin.back();
  std::vector<int32_t> cells(static_cast<size_t>(4 * n));
  auto one = [&](int64_t r, int) {
    const int64_t* src = window.cells[static_cast<size_t>(r)]->data();
    const int32_t t = run_t[static_cast<size_t>(r)];
    for (int64_t i = run_begin[static_cast<size_t>(r)]; i < run_begin[static_cast<size_t>(r) + 1]; ++i, src += 3) {
      int32_t* c = cells.data() + 4 * i;
      for (int d = 0; d < 3; ++d) c[d] = clamp_cell(src[d] - anchor[static_cast<size_t>(d)]);
      c[3] = t;
    }
  };
  if (pool)
    pool->parallel_for(static_cast<int64_t>(run_t.size()), one);
  else
    for (size_t r = 0; r < run_t.size(); ++r) one(static_cast<int64_t>(r), 0);
  NetworkInput in = voxelize_runs(cells, run_begin, run_t, window.n_current, pool);
  in.points = window.points.topRows(window.n_current);
  return in;
}

}  // namespace

NetworkInput make_network_input(const Window& window, double voxel_size, ThreadPool* pool) {
  const int64_t n = window.points.rows();
  if (static_cast<int64_t>(window.t.size()) != n)
    throw std::invalid_argument("make_network_input: the window needs one t per point");
  if (window.n_current < 0 || window.n_current > n)
    throw std::invalid_argument("make_network_input: n_current exceeds the window's points");
  if (window.odometry()) return odometry_input(window, voxel_size, pool);
  const float vs = static_cast<float>(voxel_size);
  std::vector<int32_t> cells(static_cast<size_t>(4 * n));
  parallel_ranges(pool, n, 65536, [&](int64_t begin, int64_t end, int) {
    for (int64_t i = begin; i < end; ++i) {
      int32_t* c = cells.data() + 4 * i;
      for (int d = 0; d < 3; ++d) {
        // np.floor(points / np.float32(voxel_size)): float32 division (never a multiplication)
        const float f = std::floor(window.points(i, d) / vs);
        // beyond the packable range: voxelize() reports it (out_of_range)
        c[d] = std::abs(f) < 1e9f ? static_cast<int32_t>(f) : (f > 0 ? 1000000000 : -1000000000);
      }
      c[3] = window.t[static_cast<size_t>(i)];
    }
  });
  // the window's scans: contiguous runs of one t each
  std::vector<int64_t> run_begin;
  std::vector<int32_t> run_t;
  for (int64_t i = 0; i < n; ++i)
    if (i == 0 || window.t[static_cast<size_t>(i)] != window.t[static_cast<size_t>(i - 1)]) {
      run_begin.push_back(i);
      run_t.push_back(window.t[static_cast<size_t>(i)]);
    }
  run_begin.push_back(n);
  NetworkInput in = voxelize_runs(cells, run_begin, run_t, window.n_current, pool);
  in.points = window.points.topRows(window.n_current);
  return in;
}

// ---------------------------------------------------------------- the network
namespace {
/// For every row of set `set_id`: its row in `slice_id` (a time slice of it), −1 where cut.
std::vector<int32_t> row_in_slice(const CoordinateManager& m, int slice_id, int set_id) {
  std::vector<int32_t> out(static_cast<size_t>(m.set(set_id).size()), -1);
  const std::vector<int32_t> rows = m.rows_within(slice_id, set_id);
  for (size_t k = 0; k < rows.size(); ++k) out[static_cast<size_t>(rows[k])] = static_cast<int32_t>(k);
  return out;
}
}  // namespace

struct Network::Impl {
  ThreadPool* pool;
  double motion_voxel;
  MotionNet motion_net;
  bool prune = true;
  std::optional<MotionStream> stream;  // streamable models (MotionNetConfig::streamable)
  bool streaming = true;
  bool odometry_frame;  // motion_net.frame = "odometry": windows must carry each scan's cells
  std::optional<Detector> detector;
  std::optional<Fusion> fusion;

  Impl(const Model& model, ThreadPool* p)
      : pool(p),
        motion_voxel(model.config().motion_net.voxel_size),
        motion_net(model),
        odometry_frame(model.config().motion_net.frame == MotionFrame::kOdometry) {
    if (model.config().motion_net.streamable()) stream.emplace(motion_net, model.info().window.delta_t);
    if (model.config().detector.enabled) detector.emplace(model);
    if (model.config().fusion.enabled) fusion.emplace(model);
  }

  // The windowed pass: MotionNet over the whole window's input.
  NetworkOutput forward(const NetworkInput& in, NetworkTrace* trace) {
    NetworkOutput out;
    const int64_t n = in.points.rows();
    if (static_cast<int64_t>(in.point_site4d.size()) != n)
      throw std::invalid_argument("Network::forward: one 4D site per current point expected");
    if (trace) {
      trace->add_ints("input.coords4d", in.coords4d, {static_cast<int64_t>(in.coords4d.size() / 4), 4});
      trace->add_ints("input.point_site4d", in.point_site4d, {n});
      trace->add_matrix("input.points", in.points.data(), n, 4);
    }
    StageMarks marks(&out.stage_ms, &out.stage_cpu_ms);
    // ---- MotionNet (its coordinate sets and maps are dropped before the detector runs)
    auto t0 = Clock::now();
    out.motion_logits.resize(n, 3);
    {
      CoordinateManager m4(pool);
      const SparseTensor x = window_tensor(m4, in.coords4d);
      marks.mark("motion_net.input");
      // Depth 0: only the current scan's sites are computed (exact pruning, motion_net.hpp).
      const SparseTensor logits = motion_net.forward(x, prune ? std::optional<int32_t>(0) : std::nullopt, trace, &marks);
      const std::vector<int32_t> slice_row = row_in_slice(m4, logits.set_id, x.set_id);
      for (int64_t i = 0; i < n; ++i) {
        const int32_t s = in.point_site4d[static_cast<size_t>(i)];
        const int32_t r = s >= 0 && s < x.size() ? slice_row[static_cast<size_t>(s)] : -1;
        if (r < 0) throw std::out_of_range("Network::forward: point_site4d out of range");
        out.motion_logits.row(i) = logits.feats.row(r);
      }
    }  // the 4D sets and maps are freed here
    marks.mark("motion_net.gather+free");
    out.motion_net_ms = ms_since(t0);
    heads(in.points, out, trace, marks);
    return out;
  }

  // The streamed pass: the current scan's odometry cells through MotionStream.
  NetworkOutput forward_stream(const Window& w, NetworkTrace* trace) {
    NetworkOutput out;
    StageMarks marks(&out.stage_ms, &out.stage_cpu_ms);
    stream_motion(w, out, marks);
    if (trace) trace->add_matrix("input.points", w.points.data(), w.n_current, 4);
    heads(w.points.topRows(w.n_current), out, trace, marks);
    return out;
  }

  // MotionNet's part of the streamed pass: the current scan's slice through every layer (cached
  // by the stream), its logits into out.motion_logits.
  void stream_motion(const Window& w, NetworkOutput& out, StageMarks& marks) {
    auto t0 = Clock::now();
    if (w.cells.empty() || !w.cells[0] || w.ids.size() != w.offsets.size())
      throw std::invalid_argument("Network::forward: a streamed window needs its scans' ids and odometry cells");
    const OdometryCells& cells = *w.cells[0];
    const int64_t n = w.n_current;
    if (static_cast<int64_t>(cells.size()) != 3 * n)
      throw std::invalid_argument("Network::forward: the current scan's cells do not match its points");
    const std::array<int64_t, 3> anchor = stream->anchor_for(odometry_anchor(w.pose, motion_voxel));
    std::vector<int32_t> c4(static_cast<size_t>(4 * n));
    for (int64_t i = 0; i < n; ++i) {
      for (int d = 0; d < 3; ++d) c4[static_cast<size_t>(4 * i + d)] = clamp_cell(cells[static_cast<size_t>(3 * i + d)] - anchor[static_cast<size_t>(d)]);
      c4[static_cast<size_t>(4 * i + 3)] = 0;
    }
    Voxelization v = voxelize(c4, 4);
    out.input_ms = ms_since(t0);
    marks.mark("input");
    std::vector<MotionStream::Past> past;
    for (size_t r = 1; r < w.offsets.size(); ++r) past.push_back({w.offsets[r], w.ids[r]});
    const auto t1 = Clock::now();
    const FeatureMatrix logits = stream->push(w.ids[0], w.stamps[0], std::move(v.sites), past, pool, &marks);
    out.motion_logits.resize(n, 3);
    for (int64_t i = 0; i < n; ++i) out.motion_logits.row(i) = logits.row(v.point_to_site[static_cast<size_t>(i)]);
    marks.mark("motion_net.gather+free");
    out.motion_net_ms = ms_since(t1);
  }

  // The detector and the fusion on the current scan's points and MotionNet's logits.
  void heads(const PointsXYZI& points, NetworkOutput& out, NetworkTrace* trace, StageMarks& marks) {
    const int64_t n = points.rows();
    if (trace) trace->add_matrix("motion.point_logits", out.motion_logits.data(), n, 3);
    if (!detector) {
      out.logits = out.motion_logits;
      return;
    }
    // ---- detector
    auto t0 = Clock::now();
    CoordinateManager m3(pool);
    DetectorInput din = detector->voxelize(m3, points, out.motion_logits, pool);
    if (trace) {
      trace->add_sparse("detector.input", din.x);
      trace->add_ints("detector.point_voxel", din.point_voxel, {n});
    }
    marks.mark("detector.voxelize");
    DetectorOutput dout = detector->forward(din.x, trace, &marks);
    out.detections = std::move(dout.detections);
    for (size_t k = 0; k < out.detections.size(); ++k)
      out.boxes.push_back(to_box(out.detections.boxes[k], out.detections.labels[k], out.detections.scores[k]));
    out.detector_ms = ms_since(t0);
    if (!fusion) {
      out.logits = out.motion_logits;
      return;
    }
    // ---- fusion
    t0 = Clock::now();
    const SparseTensor voxel_logits = fusion->forward(dout.levels, out.detections, trace, &marks);
    out.logits = Logits::Zero(n, 3);
    for (int64_t i = 0; i < n; ++i) {
      const int32_t v = din.point_voxel[static_cast<size_t>(i)];
      if (v >= 0) out.logits.row(i) = voxel_logits.feats.row(v);
    }
    marks.mark("fusion.gather");
    out.fusion_ms = ms_since(t0);
  }
};

Network::Network(const Model& model, ThreadPool* pool) : impl_(std::make_unique<Impl>(model, pool)) {}
Network::~Network() = default;

NetworkOutput Network::forward(const Window& window) { return forward(window, nullptr); }

namespace {
// Cells of the wrong frame would run silently with other semantics.
void check_frame(bool odometry_model, const Window& window, const char* who) {
  if (odometry_model == window.odometry() || window.scans == 0) return;
  throw std::invalid_argument(std::string(who) +
                              (odometry_model ? ": an odometry-frame model needs an odometry window (a ScanWindow "
                                                "made with MotionNetConfig::odometry_voxel())"
                                              : ": a sensor-frame model got an odometry window"));
}
}  // namespace

NetworkOutput Network::forward(const Window& window, NetworkTrace* trace) {
  check_frame(impl_->odometry_frame, window, "Network::forward");
  if (impl_->stream && impl_->streaming && window.odometry()) return impl_->forward_stream(window, trace);
  const auto t0 = Clock::now();
  const double c0 = process_cpu_ms();
  const NetworkInput in = make_network_input(window, impl_->motion_voxel, impl_->pool);
  const double input_ms = ms_since(t0), input_cpu = process_cpu_ms() - c0;
  NetworkOutput out = impl_->forward(in, trace);
  out.input_ms = input_ms;
  out.stage_ms.insert(out.stage_ms.begin(), {"input", input_ms});
  out.stage_cpu_ms.insert(out.stage_cpu_ms.begin(), {"input", input_cpu});
  return out;
}

NetworkOutput Network::forward(const NetworkInput& input, NetworkTrace* trace) { return impl_->forward(input, trace); }

void Network::remember(const Window& window) {
  check_frame(impl_->odometry_frame, window, "Network::remember");
  if (!(impl_->stream && impl_->streaming && window.odometry())) return;  // the windowed pass keeps nothing
  NetworkOutput unused;
  StageMarks marks(nullptr, nullptr);
  impl_->stream_motion(window, unused, marks);
}

void Network::set_pruning(bool on) { impl_->prune = on; }

void Network::set_streaming(bool on) {
  impl_->streaming = on;
  if (impl_->stream) impl_->stream->clear();  // its slices would miss the scans run windowed
}

bool Network::streams() const { return impl_->stream && impl_->streaming; }

void Network::reset_stream() {
  if (impl_->stream) impl_->stream->clear();
}

const MotionStream* Network::stream() const { return impl_->stream ? &*impl_->stream : nullptr; }

}  // namespace insmos
