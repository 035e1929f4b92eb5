// Causal, odometry-frame MotionNet models (issue 15, lever 4): the loader's new keys and checks,
// the odometry cells, pruning on a causal model, and streaming (motion_stream.hpp) against the
// windowed pass, bit for bit, over a sequence with partial windows, a dropped scan, a reset and
// a re-anchor. The model is the tiny test model (tiny_model.hpp) made causal with 3x3x3x2 blocks
// in the odometry frame, like training/configs/tiny-stream.json.
#include <gtest/gtest.h>

#include <cmath>
#include <filesystem>
#include <random>
#include <string>

#include <unistd.h>

#include "insmos/model.hpp"
#include "insmos/motion_net.hpp"
#include "insmos/motion_stream.hpp"
#include "insmos/network.hpp"
#include "insmos/nn/thread_pool.hpp"
#include "insmos/scan_window.hpp"
#include "insmos/segmenter.hpp"
#include "tiny_model.hpp"

namespace insmos {
namespace {

namespace fs = std::filesystem;
using test::json;
using test::TinyModel;

json stream_config() {
  json c = test::tiny_config();
  c["window"]["n_scans"] = 13;
  c["motion_net"]["block_kernel"] = {3, 3, 3, 2};
  c["motion_net"]["causal"] = true;
  c["motion_net"]["frame"] = "odometry";
  return c;
}

class StreamModel : public test::ModelFileTest {};

TEST_F(StreamModel, LoaderReadsCausalAndFrameAndChecksThem) {
  {
    const Model m(TinyModel(stream_config()).write(dir_));
    EXPECT_TRUE(m.config().motion_net.causal);
    EXPECT_EQ(m.config().motion_net.frame, MotionFrame::kOdometry);
    EXPECT_TRUE(m.config().motion_net.streamable());
    EXPECT_EQ(past_reach(m.config().motion_net), 12);  // lite-stream's / tiny-stream's
  }
  {
    const Model old(TinyModel().write(dir_));  // a model file without the keys
    EXPECT_FALSE(old.config().motion_net.causal);
    EXPECT_EQ(old.config().motion_net.frame, MotionFrame::kSensor);
  }
  json c = stream_config();
  c["motion_net"]["frame"] = "world";
  EXPECT_ERROR_HAS(error_of(TinyModel(c).write(dir_)), "config.motion_net.frame: is \"world\", expected");
  c = stream_config();
  c["motion_net"]["causal"] = "yes";
  EXPECT_ERROR_HAS(error_of(TinyModel(c).write(dir_)), "config.motion_net.causal: expected true or false");
  c = stream_config();
  c["window"]["n_scans"] = 12;
  EXPECT_ERROR_HAS(error_of(TinyModel(c).write(dir_)),
                   "config.window.n_scans: a causal motion_net reaches 12 scans back: window.n_scans must be >= 13 (it is 12)");
  c = stream_config();
  c["motion_net"]["causal"] = false;
  EXPECT_ERROR_HAS(error_of(TinyModel(c).write(dir_)),
                   "config.motion_net.block_kernel: motion_net kernel [3, 3, 3, 2]: an even temporal size needs motion_net.causal");
  // The Segmenter checks an n_scans override the same way.
  SegmenterConfig sc;
  sc.model_path = TinyModel(stream_config()).write(dir_);
  sc.n_scans = 5;
  EXPECT_THROW(Segmenter{sc}, std::invalid_argument);
}

TEST(MotionKernel, CausalPadsReachOnlyBack) {
  const Kernel causal = motion_kernel(Vec4i{3, 3, 3, 2}, true);
  EXPECT_EQ(causal.pad, (Vec4i{1, 1, 1, 1}));
  EXPECT_EQ(temporal_reach(causal), 1);
  EXPECT_EQ(motion_kernel(Vec4i{3, 3, 3, 3}, true).pad[3], 2);
  EXPECT_EQ(temporal_reach(motion_kernel(Vec4i{3, 3, 3, 3}, false)), 1);
  EXPECT_EQ(temporal_reach(motion_kernel(Vec4i{5, 5, 5, 1}, true)), 0);
  EXPECT_THROW(motion_kernel(Vec4i{3, 3, 3, 2}, false), std::invalid_argument);
}

TEST(OdometryCells, FloorOfTheDoubleTransformAndAnAnchorOfWholeSteps) {
  PointsXYZI p(2, 4);
  p << 1.05f, -0.05f, 0.0f, 0.5f,  //
      -3.3f, 2.0f, -1.0f, 0.5f;
  Eigen::Isometry3d pose = Eigen::Isometry3d::Identity();
  pose.translation() = Eigen::Vector3d(-10.0, 0.25, 3.0);
  // numpy's scan_window.odometry_cells on the same input gives these (float32 points, float64 sums)
  EXPECT_EQ(odometry_cells(p, pose, 0.2), (OdometryCells{-45, 0, 15, -67, 11, 10}));
  const std::array<int64_t, 3> a = odometry_anchor(pose, 0.2);  // cells −50, 1, 15
  EXPECT_EQ(a, (std::array<int64_t, 3>{-56, 0, 8}));
}

// A small world: a ground patch, a wall, a parked box and a box driving +1.2 m a scan, seen from
// an ego driving +0.7 m a scan (turning slightly), in the sensor frame; ~3000 points.
struct Scene {
  static Eigen::Isometry3d pose(int k, double jump = 0) {
    Eigen::Isometry3d p = Eigen::Isometry3d::Identity();
    p.rotate(Eigen::AngleAxisd(0.01 * k, Eigen::Vector3d::UnitZ()));
    p.translation() = Eigen::Vector3d(0.7 * k + jump, 0.1 * k, 0.02 * k);
    return p;
  }
  static PointsXYZI scan(int k, const Eigen::Isometry3d& pose) {
    std::mt19937 rng(17 + 31 * static_cast<unsigned>(k));
    std::uniform_real_distribution<double> u(-1, 1);
    const int n = 3000;
    PointsXYZI pts(n, 4);
    const Eigen::Vector3d ego = pose.translation();
    for (int i = 0; i < n; ++i) {
      Eigen::Vector3d w;
      switch (i % 4) {
        case 0: w = Eigen::Vector3d(ego.x() + 12 * u(rng), ego.y() + 12 * u(rng), -1.7); break;   // ground
        case 1: w = Eigen::Vector3d(ego.x() + 12 * u(rng), 6.0, -1.5 + 1.5 * (u(rng) + 1)); break;  // wall
        case 2: w = Eigen::Vector3d(5 + u(rng), -3 + 0.5 * u(rng), -1 + 0.7 * u(rng)); break;     // parked
        default: w = Eigen::Vector3d(1.2 * k + u(rng), 2 + 0.5 * u(rng), -1 + 0.7 * u(rng));      // moving
      }
      const Eigen::Vector3d s = pose.inverse() * w;
      pts.row(i) << static_cast<float>(s.x()), static_cast<float>(s.y()), static_cast<float>(s.z()), 0.5f;
    }
    return pts;
  }
};

TEST_F(StreamModel, PruningGivesTheLogitsOfTheWholeCausalWindow) {
  const Model m(TinyModel(stream_config()).write(dir_));
  ThreadPool pool(2);
  Network pruned(m, &pool), full(m, &pool);
  pruned.set_streaming(false);
  full.set_streaming(false);
  full.set_pruning(false);
  ScanWindow window(m.info().window, m.config().motion_net.voxel_size);
  for (int k = 0; k < 16; ++k) {
    window.push(Scene::scan(k, Scene::pose(k)), Scene::pose(k), 0.1 * k);
    const Window w = window.window(&pool);
    const NetworkOutput a = pruned.forward(w), b = full.forward(w);
    ASSERT_EQ(a.motion_logits.rows(), w.n_current);
    EXPECT_EQ(a.motion_logits, b.motion_logits) << "scan " << k;
    EXPECT_EQ(a.logits, b.logits) << "scan " << k;
  }
}

// Streaming gives the windowed pass's logits bit for bit: partial windows at the start, a scan
// that never reaches the core (k = 7), a reset (the stamp goes back at k = 20), and an ego jump
// far enough for the stream to re-anchor (k >= 30); with 1 thread as with 2.
TEST_F(StreamModel, StreamingGivesTheWindowedLogitsAndStaysBounded) {
  const Model m(TinyModel(stream_config()).write(dir_));
  ThreadPool pool(2), one(1);
  Network streamed(m, &pool), windowed(m, &pool), streamed_one(m, &one);  // ~threads changes nothing
  windowed.set_streaming(false);
  ASSERT_TRUE(streamed.streams());
  ASSERT_FALSE(windowed.streams());
  const double jump = 0.2 * (MotionStream::kReanchorCells + 100);  // cells of 0.2 m
  ScanWindow window(m.info().window, m.config().motion_net.voxel_size);
  size_t most_cached = 0;
  int compared = 0;
  for (int k = 0; k < 44; ++k) {
    if (k == 7) continue;  // dropped before the core: never pushed
    const double stamp = k < 20 ? 0.1 * k : 0.1 * (k - 18);  // back to 0.2 s at k = 20
    const Eigen::Isometry3d pose = Scene::pose(k, k >= 30 ? jump : 0);
    window.push(Scene::scan(k, pose), pose, stamp, &pool);
    const Window w = window.window(&pool);
    const NetworkOutput a = streamed.forward(w), b = windowed.forward(w), c = streamed_one.forward(w);
    ASSERT_EQ(a.motion_logits.rows(), w.n_current);
    EXPECT_EQ(a.motion_logits, b.motion_logits) << "scan " << k << " (" << w.scans << " scans)";
    EXPECT_EQ(a.motion_logits, c.motion_logits) << "scan " << k << ", 1 thread";
    EXPECT_EQ(a.logits, b.logits) << "scan " << k;
    ++compared;
    most_cached = std::max(most_cached, streamed.stream()->cached_scans());
  }
  EXPECT_EQ(compared, 43);
  // reach 1: the current scan and the one before it, plus at most one more on the margin
  EXPECT_LE(most_cached, 3u);
  EXPECT_GT(streamed.stream()->cached_bytes(), 0);
}

TEST_F(StreamModel, SegmenterStreamsByDefaultWithTheLabelsOfTheWindowedPass) {
  SegmenterConfig c;
  c.model_path = TinyModel(stream_config()).write(dir_);
  c.num_threads = 2;
  SegmenterConfig off = c;
  off.stream = false;
  Segmenter streamed(c), windowed(off);
  for (int k = 0; k < 16; ++k) {
    const Eigen::Isometry3d pose = Scene::pose(k);
    const PointsXYZI pts = Scene::scan(k, pose);
    if (k == 9) {  // a reset of the whole segmenter
      streamed.reset();
      windowed.reset();
    }
    const SegmentationResult a = streamed.process(pts, pose, 0.1 * k);
    const SegmentationResult b = windowed.process(pts, pose, 0.1 * k);
    EXPECT_EQ(a.network_moving, b.network_moving) << "scan " << k;
    EXPECT_EQ(a.probability, b.probability) << "scan " << k;
    EXPECT_EQ(a.moving, b.moving) << "scan " << k;
    EXPECT_EQ(a.window_scans, b.window_scans) << "scan " << k;
  }
}

// A front end that skips scans (the node when it cannot keep up) remembers them: the scans it
// answers then get the network output of a run that answered every scan (the same window; a
// streaming model has the remembered scans' slices), bit for bit, while skipping them outright
// leaves holes in the window that change the output. For a streaming and a windowed model.
TEST_F(StreamModel, ARememberedScanJoinsTheWindowAsIfItHadBeenAnswered) {
  json windowed_config = test::tiny_config();
  windowed_config["window"]["n_scans"] = 5;
  for (const json& config : {stream_config(), windowed_config}) {
    SegmenterConfig c;
    c.model_path = TinyModel(config).write(dir_);
    c.num_threads = 2;
    Segmenter every(c), remembering(c), skipping(c);
    int compared = 0, differ_when_skipped = 0;
    for (int k = 0; k < 20; ++k) {
      const Eigen::Isometry3d pose = Scene::pose(k);
      const PointsXYZI pts = Scene::scan(k, pose);
      const SegmentationResult a = every.process(pts, pose, 0.1 * k);
      if (k % 3 != 0) {  // answered one scan in three
        const RememberedScan r = remembering.remember(pts, pose, 0.1 * k);
        EXPECT_FALSE(r.history_reset);
        EXPECT_EQ(r.invalid_points, a.invalid_points);
        continue;
      }
      const SegmentationResult b = remembering.process(pts, pose, 0.1 * k);
      const SegmentationResult skipped = skipping.process(pts, pose, 0.1 * k);
      EXPECT_EQ(b.window_scans, a.window_scans) << "scan " << k;
      EXPECT_EQ(b.probability, a.probability) << "scan " << k;
      EXPECT_EQ(b.network_moving, a.network_moving) << "scan " << k;
      differ_when_skipped += skipped.probability != a.probability;
      ++compared;
    }
    EXPECT_EQ(compared, 7);
    EXPECT_GE(differ_when_skipped, 5) << "the holes should change the network's output";
    // remember() takes a scan as process() does: a bad stamp is an error and changes nothing
    EXPECT_THROW(remembering.remember(Scene::scan(20, Scene::pose(20)), Scene::pose(20), std::nan("")),
                 std::invalid_argument);
    const Eigen::Isometry3d pose = Scene::pose(20);
    EXPECT_EQ(remembering.process(Scene::scan(20, pose), pose, 2.0).probability,
              every.process(Scene::scan(20, pose), pose, 2.0).probability);
    // a stamp that goes back resets the window, as in process()
    EXPECT_TRUE(remembering.remember(Scene::scan(21, pose), pose, 1.0).history_reset);
  }
}

TEST_F(StreamModel, AWindowOfTheWrongFrameIsAnError) {
  const Model m(TinyModel(stream_config()).write(dir_));
  ThreadPool pool(1);
  Network net(m, &pool);
  ScanWindow sensor(m.info().window);  // no odometry voxel: aligned points, no cells
  sensor.push(Scene::scan(0, Scene::pose(0)), Scene::pose(0), 0.0);
  EXPECT_THROW(net.forward(sensor.window()), std::invalid_argument);
}

}  // namespace
}  // namespace insmos
