// The Segmenter end to end (window -> network -> refinement -> per-point answers), on synthetic
// scans. It needs an exported model: the env var INSMOS_TEST_MODEL names its .json, e.g. one made by
//
//   python training/train.py init --config tiny --out M/tiny.json
//
// Without it every test here is skipped, saying so. test/e2e_core/test_core_gtests.py (run by
// scripts/test.sh's pytest stage) makes such a model and runs these tests with it.
#include "insmos/segmenter.hpp"

#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstdlib>
#include <filesystem>
#include <limits>
#include <random>
#include <stdexcept>
#include <string>

#include <gtest/gtest.h>

#include "insmos/box_ops.hpp"  // inside_box

namespace insmos {
namespace {

namespace fs = std::filesystem;

std::string test_model() {
  const char* env = std::getenv("INSMOS_TEST_MODEL");
  return env && *env ? env : "";
}

#define REQUIRE_MODEL()                                                                               \
  const std::string model_path = test_model();                                                        \
  if (model_path.empty()) {                                                                           \
    GTEST_SKIP() << "no test model: set INSMOS_TEST_MODEL to an exported .json (python "              \
                    "training/train.py init --config tiny --out M/tiny.json); "                       \
                    "test/e2e_core/test_core_gtests.py does this";                                    \
  }                                                                                                   \
  if (!fs::exists(model_path)) GTEST_SKIP() << "INSMOS_TEST_MODEL=" << model_path << " does not exist"

SegmenterConfig config_for(const std::string& path, int threads = 1, bool refine = true) {
  SegmenterConfig c;
  c.model_path = path;
  c.num_threads = threads;
  c.refine = refine;
  return c;
}

Eigen::Isometry3d pose_x(double x) {
  Eigen::Isometry3d p = Eigen::Isometry3d::Identity();
  p.translation().x() = x;
  return p;
}

// A street-like scan in the sensor frame of an ego at x = ego_x: a ground patch, two walls, a parked
// car and a car that drives 1.5 m a scan in the world frame. About n points.
PointsXYZI street_scan(int scan, double ego_x, int n = 20000, unsigned seed = 1) {
  std::mt19937 rng(seed + 7919u * static_cast<unsigned>(scan));
  std::uniform_real_distribution<double> u(0.0, 1.0);
  PointsXYZI p(n, 4);
  const double mover_x = 5.0 + 1.5 * scan;
  for (int i = 0; i < n; ++i) {
    double x, y, z;
    const double r = u(rng);
    if (r < 0.5) {  // ground
      x = -30 + 60 * u(rng), y = -15 + 30 * u(rng), z = -1.7;
    } else if (r < 0.75) {  // walls at y = +-12
      x = -30 + 60 * u(rng), y = u(rng) < 0.5 ? -12.0 : 12.0, z = -1.7 + 6 * u(rng);
    } else if (r < 0.875) {  // parked car at (12, -5)
      x = 12 + 4 * (u(rng) - 0.5), y = -5 + 1.8 * (u(rng) - 0.5), z = -1.7 + 1.5 * u(rng);
    } else {  // moving car
      x = mover_x + 4 * (u(rng) - 0.5), y = 4 + 1.8 * (u(rng) - 0.5), z = -1.7 + 1.5 * u(rng);
    }
    p.row(i) << static_cast<float>(x - ego_x), static_cast<float>(y), static_cast<float>(z),
        static_cast<float>(u(rng));
  }
  return p;
}

void expect_answered(const SegmentationResult& r, std::size_t n) {
  EXPECT_EQ(r.moving.size(), n);
  EXPECT_EQ(r.network_moving.size(), n);
  EXPECT_EQ(r.probability.size(), n);
  EXPECT_EQ(r.instance.size(), n);
  EXPECT_EQ(r.valid.size(), n);
  std::size_t invalid = 0;
  for (std::size_t i = 0; i < n; ++i) {
    if (!r.valid[i]) {
      ++invalid;
      EXPECT_EQ(r.moving[i], 0) << i;
      EXPECT_EQ(r.probability[i], 0.0f) << i;
      EXPECT_EQ(r.instance[i], 0) << i;
    }
    EXPECT_GE(r.probability[i], 0.0f);
    EXPECT_LE(r.probability[i], 1.0f);
    EXPECT_GE(r.instance[i], 0);
    EXPECT_LE(r.instance[i], static_cast<int32_t>(r.boxes.size()));
  }
  EXPECT_EQ(r.invalid_points, invalid);
  EXPECT_GE(r.timings.total, 0.0);
}

TEST(Segmenter, StreetSequenceAnswersEveryPointConsistently) {
  REQUIRE_MODEL();
  Segmenter seg(config_for(model_path));
  const ModelInfo& info = seg.model_info();
  EXPECT_EQ(info.path, model_path);
  EXPECT_GE(info.window.n_scans, 1);
  EXPECT_EQ(seg.n_scans(), info.window.n_scans);
  std::size_t boxes_seen = 0;
  for (int k = 0; k < info.window.n_scans + 2; ++k) {
    const PointsXYZI pts = street_scan(k, 1.0 * k);
    const SegmentationResult r = seg.process(pts, pose_x(1.0 * k), 0.1 * k);
    expect_answered(r, static_cast<std::size_t>(pts.rows()));
    EXPECT_EQ(r.window_scans, std::min(k + 1, info.window.n_scans));
    EXPECT_FALSE(r.history_reset);
    EXPECT_EQ(r.invalid_points, 0u);
    boxes_seen += r.boxes.size();
    const double z_lift = seg.refinement().z_lift;
    for (std::size_t i = 0; i < r.moving.size(); ++i) {
      // the label is the argmax: a moving point has the largest of the three probabilities
      // (and refinement only ever adds moving points)
      if (r.network_moving[i]) {
        EXPECT_GT(r.probability[i], 1.0f / 3.0f - 1e-6f) << i;
        EXPECT_EQ(r.moving[i], 1) << i;
      }
      const Eigen::Vector3d p = pts.row(static_cast<Eigen::Index>(i)).head<3>().cast<double>().transpose();
      const int32_t inst = r.instance[i];
      if (inst > 0) {
        EXPECT_TRUE(inside_box(p, r.boxes[static_cast<std::size_t>(inst - 1)], z_lift)) << i;
      }
      for (int32_t b = 0; b < (inst > 0 ? inst - 1 : static_cast<int32_t>(r.boxes.size())); ++b) {
        EXPECT_FALSE(inside_box(p, r.boxes[static_cast<std::size_t>(b)], z_lift)) << "point " << i << " box " << b;
      }
      // a point that moves only after refinement lies in a moving box
      if (r.moving[i] && !r.network_moving[i]) {
        bool in_moving_box = false;
        for (const Box& b : r.boxes) in_moving_box = in_moving_box || (b.moving && inside_box(p, b, z_lift));
        EXPECT_TRUE(in_moving_box) << i;
      }
    }
    const StageTimings& t = r.timings;
    EXPECT_GE(t.window, t.network_input);
    EXPECT_LE(t.window + t.network() + t.refinement, t.total * 1.01 + 0.5);
  }
  std::printf("[ INFO     ] %zu boxes over the sequence (model %s)\n", boxes_seen, model_path.c_str());
}

TEST(Segmenter, EmptyScansOnePointAndScansOutOfRange) {
  REQUIRE_MODEL();
  Segmenter seg(config_for(model_path));
  double stamp = 0.0;
  // an empty scan first, then a normal one, then an empty one again (with past scans)
  SegmentationResult r = seg.process(PointsXYZI(0, 4), pose_x(0), stamp += 0.1);
  expect_answered(r, 0);
  EXPECT_EQ(r.window_scans, 1);
  EXPECT_TRUE(r.boxes.empty());
  r = seg.process(street_scan(0, 0), pose_x(0), stamp += 0.1);
  expect_answered(r, 20000);
  r = seg.process(PointsXYZI(0, 4), pose_x(0), stamp += 0.1);
  expect_answered(r, 0);
  EXPECT_GE(r.window_scans, std::min(3, seg.n_scans()));
  // one point
  PointsXYZI one(1, 4);
  one << 5.0f, 1.0f, -1.0f, 0.5f;
  r = seg.process(one, pose_x(0), stamp += 0.1);
  expect_answered(r, 1);
  EXPECT_EQ(r.valid[0], 1);
  // every point beyond max_range
  const double far = seg.model_info().window.max_range * 1.5;
  PointsXYZI out = street_scan(1, 0, 500);
  out.col(0).array() += static_cast<float>(far);
  r = seg.process(out, pose_x(0), stamp += 0.1);
  expect_answered(r, 500);
  EXPECT_EQ(r.invalid_points, 500u);
  for (uint8_t m : r.moving) EXPECT_EQ(m, 0);
}

TEST(Segmenter, NonFiniteCoordinatesAreAnsweredStatic) {
  REQUIRE_MODEL();
  Segmenter seg(config_for(model_path));
  PointsXYZI pts = street_scan(0, 0, 5000);
  const float nan = std::numeric_limits<float>::quiet_NaN(), inf = std::numeric_limits<float>::infinity();
  const std::vector<std::pair<int, int>> bad{{0, 0}, {10, 1}, {20, 2}, {30, 3}};  // x, y, z NaN; intensity NaN
  for (const auto& [row, col] : bad) pts(row, col) = nan;
  pts(40, 0) = inf;
  pts(50, 2) = -inf;
  const SegmentationResult r = seg.process(pts, pose_x(0), 1.0);
  expect_answered(r, 5000);
  EXPECT_EQ(r.invalid_points, 6u);
  for (int row : {0, 10, 20, 30, 40, 50}) EXPECT_EQ(r.valid[static_cast<std::size_t>(row)], 0) << row;
  // the same scan without the bad points gives the same answers on the good ones
  Segmenter clean(config_for(model_path));
  PointsXYZI good(5000 - 6, 4);
  std::vector<int> rows;
  for (int i = 0, k = 0; i < 5000; ++i) {
    if (!r.valid[static_cast<std::size_t>(i)]) continue;
    good.row(k++) = pts.row(i);
    rows.push_back(i);
  }
  const SegmentationResult g = clean.process(good, pose_x(0), 1.0);
  ASSERT_EQ(g.boxes.size(), r.boxes.size());
  for (std::size_t k = 0; k < rows.size(); ++k) {
    const std::size_t i = static_cast<std::size_t>(rows[k]);
    ASSERT_EQ(g.moving[k], r.moving[i]) << i;
    ASSERT_EQ(g.probability[k], r.probability[i]) << i;
    ASSERT_EQ(g.instance[k], r.instance[i]) << i;
  }
}

// Issue 18: intensities of 1e6 ... 3e38 on part of the points made the network decode boxes with
// NaN/Inf fields. Whatever the input, every box answered is finite with a positive size.
TEST(Segmenter, BoxesAreFiniteWithPositiveSizeEvenForHugeIntensities) {
  REQUIRE_MODEL();
  Segmenter segmenter(config_for(model_path));
  const float huge[] = {1e6f, 1e12f, 1e20f, 3e38f, std::numeric_limits<float>::infinity()};
  for (int scan = 0; scan < 6; ++scan) {
    PointsXYZI p = street_scan(scan, 0.5 * scan, 8000);
    for (Eigen::Index i = 0; i < p.rows(); i += 3) p(i, 3) = huge[(i / 3) % 5];
    const SegmentationResult r = segmenter.process(p, pose_x(0.5 * scan), 0.1 * scan);
    // Every point is answered. (The core also normalises intensities, insmos/intensity.hpp, and
    // the node clamps them first; the boxes must be sane whatever reaches the network.)
    ASSERT_EQ(r.moving.size(), static_cast<std::size_t>(p.rows()));
    for (const Box& b : r.boxes) {
      ASSERT_TRUE(b.center.allFinite() && b.size.allFinite() && std::isfinite(b.yaw) && std::isfinite(b.score))
          << "scan " << scan << ": box at " << b.center.transpose() << " size " << b.size.transpose();
      ASSERT_TRUE((b.size.array() > 0).all()) << "scan " << scan << ": size " << b.size.transpose();
    }
    for (std::int32_t owner : r.instance) ASSERT_LE(owner, static_cast<std::int32_t>(r.boxes.size()));
  }
}

TEST(Segmenter, MoreThanAMillionPoints) {
  REQUIRE_MODEL();
  Segmenter seg(config_for(model_path, 2));
  const int n = 1'100'000;
  PointsXYZI pts = street_scan(0, 0, n, 5);
  const auto t0 = std::chrono::steady_clock::now();
  const SegmentationResult r = seg.process(pts, pose_x(0), 0.0);
  const double s = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
  expect_answered(r, static_cast<std::size_t>(n));
  EXPECT_EQ(r.invalid_points, 0u);
  std::printf("[ INFO     ] %d points: %.2f s, %zu boxes\n", n, s, r.boxes.size());
}

TEST(Segmenter, TimeJumpResetsTheWindowAndTheHistory) {
  REQUIRE_MODEL();
  Segmenter seg(config_for(model_path));
  Segmenter fresh(config_for(model_path));
  const int n = seg.n_scans();
  for (int k = 0; k < n + 1; ++k) seg.process(street_scan(k, k), pose_x(k), 10.0 + 0.1 * k);
  // a looped bag: the stamp goes back; the answer must equal a fresh segmenter's first answer
  const PointsXYZI pts = street_scan(0, 0);
  const SegmentationResult r = seg.process(pts, pose_x(0), 10.0);
  EXPECT_TRUE(r.history_reset);
  EXPECT_EQ(r.window_scans, 1);
  const SegmentationResult f = fresh.process(pts, pose_x(0), 10.0);
  EXPECT_FALSE(f.history_reset);
  EXPECT_EQ(r.moving, f.moving);
  EXPECT_EQ(r.probability, f.probability);
  EXPECT_EQ(r.instance, f.instance);
  ASSERT_EQ(r.boxes.size(), f.boxes.size());
  for (std::size_t k = 0; k < r.boxes.size(); ++k) EXPECT_EQ(r.boxes[k].moving, f.boxes[k].moving);
  // the next scan follows on
  EXPECT_FALSE(seg.process(street_scan(1, 1), pose_x(1), 10.1).history_reset);
  // reset() forgets everything too
  seg.reset();
  EXPECT_EQ(seg.process(pts, pose_x(0), 10.2).window_scans, 1);
}

TEST(Segmenter, OnlyFullWindowsJoinTheRefinementHistory) {
  // Partial windows (a start, a reset) are answered but never feed rule 3 (refinement.hpp).
  REQUIRE_MODEL();
  Segmenter seg(config_for(model_path));
  const int n = seg.n_scans();
  const std::size_t theta0 = static_cast<std::size_t>(seg.refinement().theta0);
  ASSERT_GT(n, 1);
  for (int k = 0; k < 2 * n; ++k) {
    const SegmentationResult r = seg.process(street_scan(k, k), pose_x(k), 10.0 + 0.1 * k);
    EXPECT_EQ(r.window_scans, std::min(k + 1, n));
    EXPECT_EQ(seg.refinement_history_size(), k < n - 1 ? 0u : std::min<std::size_t>(k - n + 2, theta0)) << k;
  }
  seg.process(street_scan(0, 0), pose_x(0), 10.0);  // a stamp back in time: reset, a partial window again
  EXPECT_EQ(seg.refinement_history_size(), 0u);
}

TEST(Segmenter, ResultsDoNotDependOnTheThreadCount) {
  REQUIRE_MODEL();
  Segmenter one(config_for(model_path, 1));
  Segmenter two(config_for(model_path, 2));
  EXPECT_EQ(one.num_threads(), 1);
  EXPECT_EQ(two.num_threads(), 2);
  for (int k = 0; k < 3; ++k) {
    const PointsXYZI pts = street_scan(k, 0.8 * k);
    const SegmentationResult a = one.process(pts, pose_x(0.8 * k), 0.1 * k);
    const SegmentationResult b = two.process(pts, pose_x(0.8 * k), 0.1 * k);
    EXPECT_EQ(a.moving, b.moving);
    EXPECT_EQ(a.probability, b.probability);
    EXPECT_EQ(a.instance, b.instance);
    ASSERT_EQ(a.boxes.size(), b.boxes.size());
    for (std::size_t q = 0; q < a.boxes.size(); ++q) {
      EXPECT_EQ(a.boxes[q].center, b.boxes[q].center);
      EXPECT_EQ(a.boxes[q].score, b.boxes[q].score);
      EXPECT_EQ(a.boxes[q].moving, b.boxes[q].moving);
    }
  }
}

TEST(Segmenter, PruningGivesTheLabelsOfTheFullWindow) {
  REQUIRE_MODEL();
  SegmenterConfig full_config = config_for(model_path, 2);
  full_config.prune = false;
  Segmenter pruned(config_for(model_path, 2)), full(full_config);
  for (int k = 0; k < pruned.n_scans() + 2; ++k) {  // warm-up windows and full ones
    const PointsXYZI pts = street_scan(k, 0.8 * k);
    const SegmentationResult a = pruned.process(pts, pose_x(0.8 * k), 0.1 * k);
    const SegmentationResult b = full.process(pts, pose_x(0.8 * k), 0.1 * k);
    EXPECT_EQ(a.network_moving, b.network_moving) << "scan " << k;
    EXPECT_EQ(a.moving, b.moving) << "scan " << k;
    EXPECT_EQ(a.probability, b.probability) << "scan " << k;  // the SIMD path: bit-identical
    EXPECT_EQ(a.instance, b.instance) << "scan " << k;
  }
}

TEST(Segmenter, VelodyneIntensitiesGiveTheLabelsOfUnitOnes) {
  REQUIRE_MODEL();
  Segmenter unit(config_for(model_path, 2)), velodyne(config_for(model_path, 2));
  std::size_t same = 0, total = 0;
  for (int k = 0; k < 4; ++k) {
    const PointsXYZI pts = street_scan(k, 0.8 * k);
    PointsXYZI scaled = pts;
    scaled.col(3) *= 255.0f;
    const SegmentationResult a = unit.process(pts, pose_x(0.8 * k), 0.1 * k);
    const SegmentationResult b = velodyne.process(scaled, pose_x(0.8 * k), 0.1 * k);
    EXPECT_EQ(b.intensity_divisor_decided.has_value(), k == 0);
    if (k == 0) {
      EXPECT_EQ(*a.intensity_divisor_decided, 1.0f);
      EXPECT_EQ(*b.intensity_divisor_decided, 255.0f);
    }
    for (std::size_t i = 0; i < a.moving.size(); ++i) same += a.moving[i] == b.moving[i];
    total += a.moving.size();
  }
  EXPECT_GE(static_cast<double>(same), 0.999 * static_cast<double>(total));  // x * 255 / 255 may round
}

TEST(Segmenter, WithoutRefinementTheNetworkLabelsStand) {
  REQUIRE_MODEL();
  Segmenter seg(config_for(model_path, 1, /*refine=*/false));
  for (int k = 0; k < 3; ++k) {
    const SegmentationResult r = seg.process(street_scan(k, k), pose_x(k), 0.1 * k);
    EXPECT_EQ(r.moving, r.network_moving);
    for (const Box& b : r.boxes) EXPECT_FALSE(b.moving);
  }
}

TEST(Segmenter, MinBoxScoreFiltersTheAnsweredBoxesNotTheLabels) {
  REQUIRE_MODEL();
  SegmenterConfig every = config_for(model_path);
  for (auto& v : every.min_box_score) v = 0.0;  // every box
  Segmenter all(every);
  const int scans = all.n_scans() + 2;
  std::vector<SegmentationResult> before;
  std::vector<double> scores[kNumObjectClasses];
  for (int k = 0; k < scans; ++k) {
    before.push_back(all.process(street_scan(k, 1.0 * k), pose_x(1.0 * k), 0.1 * k));
    EXPECT_EQ(before.back().boxes_below_min_score, 0u);
    for (const Box& b : before.back().boxes) scores[static_cast<std::size_t>(b.cls)].push_back(b.score);
  }
  // Per class a threshold equal to a box's score (its median one): that box is at it, answered.
  SegmenterConfig some = config_for(model_path);
  MinBoxScore thresholds{};
  std::size_t classes_split = 0;
  for (std::size_t c = 0; c < kNumObjectClasses; ++c) {
    if (scores[c].empty()) {
      some.min_box_score[c] = 1.0;  // none to keep: a class nothing passes
      thresholds[c] = 1.0;
      continue;
    }
    std::sort(scores[c].begin(), scores[c].end());
    thresholds[c] = scores[c][scores[c].size() / 2];
    some.min_box_score[c] = thresholds[c];
    classes_split += scores[c].front() < thresholds[c];
  }
  if (classes_split == 0) {
    // An untrained model finds no box (test/e2e_core runs this with the tiny and a lively model):
    // a threshold of 1 everywhere then must still leave every label as it was.
    std::printf("[ INFO     ] no class with boxes of two scores: only the labels are compared\n");
    thresholds = {1.0, 1.0, 1.0};
    for (std::size_t c = 0; c < kNumObjectClasses; ++c) some.min_box_score[c] = 1.0;
  }
  Segmenter filtered(some);
  EXPECT_EQ(filtered.min_box_score(), thresholds);
  const double z_lift = filtered.refinement().z_lift;
  std::size_t kept_total = 0, dropped_total = 0;
  for (int k = 0; k < scans; ++k) {
    const PointsXYZI pts = street_scan(k, 1.0 * k);
    const SegmentationResult r = filtered.process(pts, pose_x(1.0 * k), 0.1 * k);
    const SegmentationResult& b = before[static_cast<std::size_t>(k)];
    // The refinement saw every box: the labels and probabilities are those of `all`.
    EXPECT_EQ(r.moving, b.moving) << "scan " << k;
    EXPECT_EQ(r.network_moving, b.network_moving) << "scan " << k;
    EXPECT_EQ(r.probability, b.probability) << "scan " << k;
    // The boxes answered: exactly those at or above their class's threshold, in order, states kept.
    std::vector<Box> expected;
    for (const Box& box : b.boxes)
      if (box.score >= thresholds[static_cast<std::size_t>(box.cls)]) expected.push_back(box);
    ASSERT_EQ(r.boxes.size(), expected.size()) << "scan " << k;
    EXPECT_EQ(r.boxes_below_min_score, b.boxes.size() - expected.size());
    for (std::size_t j = 0; j < expected.size(); ++j) {
      EXPECT_EQ(r.boxes[j].score, expected[j].score);
      EXPECT_EQ(r.boxes[j].cls, expected[j].cls);
      EXPECT_EQ(r.boxes[j].moving, expected[j].moving);
      EXPECT_EQ(r.boxes[j].center, expected[j].center);
    }
    kept_total += r.boxes.size();
    dropped_total += r.boxes_below_min_score;
    // Instances refer to the answered boxes: the first answered box holding the point.
    for (std::size_t i = 0; i < r.instance.size(); ++i) {
      const Eigen::Vector3d p = pts.row(static_cast<Eigen::Index>(i)).head<3>().cast<double>().transpose();
      int32_t owner = 0;
      for (std::size_t j = 0; j < r.boxes.size() && owner == 0; ++j)
        if (inside_box(p, r.boxes[j], z_lift)) owner = static_cast<int32_t>(j) + 1;
      ASSERT_EQ(r.instance[i], owner) << "scan " << k << " point " << i;
    }
  }
  if (classes_split > 0) {
    EXPECT_GT(kept_total, 0u);
    EXPECT_GT(dropped_total, 0u);
  }
  std::printf("[ INFO     ] %zu boxes answered, %zu held back\n", kept_total, dropped_total);
  EXPECT_THROW(filtered.set_min_box_score({0.5, 2.0, 0.5}), std::invalid_argument);
  EXPECT_EQ(filtered.min_box_score(), thresholds);  // unchanged by the refused one
  SegmenterConfig bad = config_for(model_path);
  bad.min_box_score[0] = -0.5;
  EXPECT_THROW(Segmenter{bad}, std::invalid_argument);
}

TEST(Segmenter, ConfigurationAndErrors) {
  REQUIRE_MODEL();
  SegmenterConfig c = config_for(model_path);
  c.n_scans = 2;
  RefinementConfig rc;
  rc.alpha0 = 0.9;
  rc.z_lift = 0.1;
  c.refinement = {{"alpha0", rc.alpha0}, {"z_lift", rc.z_lift}};
  Segmenter seg(c);
  EXPECT_EQ(seg.n_scans(), 2);
  EXPECT_EQ(seg.refinement().alpha0, 0.9);
  for (int k = 0; k < 4; ++k) EXPECT_EQ(seg.process(street_scan(k, 0), pose_x(0), 0.1 * k).window_scans, std::min(k + 1, 2));
  rc.theta0 = 1;
  seg.set_refinement(rc);
  EXPECT_EQ(seg.refinement().theta0, 1);
  // a non-finite stamp or pose is refused and changes nothing
  EXPECT_THROW(seg.process(street_scan(0, 0), pose_x(0), std::nan("")), std::invalid_argument);
  Eigen::Isometry3d bad = pose_x(0);
  bad.translation().z() = std::numeric_limits<double>::infinity();
  EXPECT_THROW(seg.process(street_scan(0, 0), bad, 5.0), std::invalid_argument);
  EXPECT_EQ(seg.process(street_scan(4, 0), pose_x(0), 0.4).window_scans, 2);
  c.n_scans = 0;
  EXPECT_THROW(Segmenter{c}, std::invalid_argument);
  // a missing model names the file
  SegmenterConfig missing = config_for("/nonexistent/dir/model.json");
  try {
    Segmenter s(missing);
    FAIL() << "no exception";
  } catch (const std::runtime_error& e) {
    EXPECT_NE(std::string(e.what()).find("/nonexistent/dir/model.json"), std::string::npos) << e.what();
  }
}

}  // namespace
}  // namespace insmos
