// The scan window: past scans by timestamp, alignment, reset on time jumps, invalid points.
// Mirrors training/tests/test_scan_window.py case by case (plus C++-only edge cases at the end).
#include "insmos/scan_window.hpp"

#include <cmath>
#include <limits>
#include <random>

#include <gtest/gtest.h>

#include "insmos/nn/thread_pool.hpp"

namespace insmos {
namespace {

Eigen::Isometry3d pose_x(double x) {
  Eigen::Isometry3d p = Eigen::Isometry3d::Identity();
  p.translation().x() = x;
  return p;
}

PointsXYZI scan(float value, int n = 5) { return PointsXYZI::Constant(n, 4, value); }

std::vector<int> offsets(const Window& w) { return w.offsets; }

// The first point of each scan of the window, x coordinate.
std::vector<float> first_x(const Window& w) {
  std::vector<float> xs;
  int64_t row = 0;
  for (std::size_t s = 0; s < w.offsets.size(); ++s) {
    xs.push_back(w.points(row, 0));
    while (row < w.points.rows() && w.t[static_cast<std::size_t>(row)] == -w.offsets[s]) ++row;
  }
  return xs;
}

TEST(ScanWindow, OnlineWindowPicksScansClosestToJDeltaTAgo) {
  ScanWindow w({3, 0.1, 100});
  for (int k = 0; k < 5; ++k) w.push(scan(static_cast<float>(k)), pose_x(0), 0.05 * k);  // a 20 Hz sensor
  const Window win = w.window();
  EXPECT_EQ(offsets(win), (std::vector<int>{0, 1, 2}));
  EXPECT_EQ(first_x(win), (std::vector<float>{4.0f, 2.0f, 0.0f}));  // stamps 0.2, 0.1, 0.0
  EXPECT_EQ(win.scans, 3);
  EXPECT_EQ(win.n_current, 5);
}

TEST(ScanWindow, MissingPastScansAreSkippedNotSubstituted) {
  ScanWindow w({4, 0.1, 100});
  w.push(scan(0), pose_x(0), 0.0);
  w.push(scan(1), pose_x(0), 0.3);  // 0.1 and 0.2 s ago are missing
  EXPECT_EQ(offsets(w.window()), (std::vector<int>{0, 3}));
}

TEST(ScanWindow, BackwardTimeJumpResetsTheHistory) {
  ScanWindow w({3, 0.1, 100});
  for (int k = 0; k < 3; ++k) w.push(scan(static_cast<float>(k)), pose_x(0), 10 + 0.1 * k);
  w.push(scan(9), pose_x(0), 5.0);  // a looped bag
  EXPECT_EQ(w.reset_count(), 1);
  EXPECT_EQ(offsets(w.window()), (std::vector<int>{0}));
}

TEST(ScanWindow, PastScansAreAlignedIntoTheCurrentFrame) {
  ScanWindow w({2, 0.1, 100});
  PointsXYZI a(1, 4), b(1, 4);
  a << 10, 0, 0, 1;
  b << 7, 0, 0, 1;
  w.push(a, pose_x(0), 0.0);
  w.push(b, pose_x(3), 0.1);  // the ego moved 3 m forward
  const Window win = w.window();
  ASSERT_EQ(win.points.rows(), 2);
  EXPECT_NEAR(win.points(1, 0), 7.0f, 1e-6);  // the static point is where the current scan sees it
  EXPECT_NEAR(win.points(1, 1), 0.0f, 1e-6);
  EXPECT_NEAR(win.points(1, 2), 0.0f, 1e-6);
  EXPECT_EQ(win.points(1, 3), 1.0f);
  const PointsXYZI back = align_points(win.points.bottomRows(1), pose_x(3), pose_x(0));
  EXPECT_NEAR(back(0, 0), 10.0f, 1e-6);
}

TEST(ScanWindow, InvalidPointsNeverEnterTheWindow) {
  ScanWindow w({2, 0.1, 50});
  const float nan = std::numeric_limits<float>::quiet_NaN(), inf = std::numeric_limits<float>::infinity();
  PointsXYZI pts(5, 4);
  pts << 1, 1, 1, 0,  //
      nan, 0, 0, 0,   //
      inf, 0, 0, 0,   //
      60, 0, 0, 0,    //
      0, 0, 0, nan;
  const std::vector<uint8_t> mask = w.push(pts, pose_x(0), 0.0);
  EXPECT_EQ(mask, (std::vector<uint8_t>{1, 0, 0, 0, 0}));
  EXPECT_EQ(w.window().n_current, 1);
}

TEST(ScanWindow, TimeCoordinateIsMinusJ) {
  // test_4d_quantisation_and_time_coordinate: the quantisation belongs to the network (Python's
  // quantize_4d); the window's part is the time coordinate and the order.
  ScanWindow w({3, 0.1, 100});
  PointsXYZI a(1, 4), b(2, 4);
  a << 1.0f, 0, 0, 0;
  b << 0.05f, -0.05f, 0.19f, 0, 0.5f, 0, 0, 0;
  w.push(a, pose_x(0), 0.0);
  w.push(scan(3, 0), pose_x(0), 0.1);  // an empty scan still takes part (j = 1, no points)
  w.push(b, pose_x(0), 0.2);
  const Window win = w.window();
  EXPECT_EQ(offsets(win), (std::vector<int>{0, 1, 2}));
  EXPECT_EQ(win.t, (std::vector<int32_t>{0, 0, -2}));
  EXPECT_EQ(win.points(0, 2), 0.19f);
  EXPECT_EQ(win.points(2, 0), 1.0f);
}

// ---------------------------------------------------------------- C++ only
TEST(ScanWindow, RangeIsComparedInFloat32) {
  // x² + y² + z² in float32 against float(max_range)²: a point just past the range in double
  // that float rounding puts on the boundary is valid, as in valid_mask.
  const float r = 50.0f;
  PointsXYZI p(3, 4);
  p << r, 0, 0, 0,                                        // exactly on the sphere: valid (<=)
      std::nextafter(r, 100.0f), 0, 0, 0,                 // one ulp out
      30.0f, 40.0f, 0.0f, 0;                              // 900 + 1600 = 2500 exactly
  EXPECT_EQ(valid_points(p, 50.0), (std::vector<uint8_t>{1, 0, 1}));
  // huge finite coordinates overflow to inf in float32: invalid, not a crash; with a max_range
  // whose float32 square overflows too, inf <= inf keeps them (numpy's valid_mask does the same)
  PointsXYZI big(1, 4);
  big << 3e38f, 0, 0, 0;
  EXPECT_EQ(valid_points(big, 1e6), (std::vector<uint8_t>{0}));
  EXPECT_EQ(valid_points(big, 1e30), (std::vector<uint8_t>{1}));
}

TEST(ScanWindow, HorizonDropsOldScans) {
  ScanWindow w({3, 0.1, 100});
  for (int k = 0; k < 10; ++k) w.push(scan(static_cast<float>(k)), pose_x(0), 0.1 * k);
  // horizon = 2 * 0.1 + 0.05 = 0.25 s: stamps 0.7, 0.8, 0.9 remain
  EXPECT_EQ(w.stored_scans(), 3u);
  EXPECT_EQ(first_x(w.window()), (std::vector<float>{9.0f, 8.0f, 7.0f}));
}

TEST(ScanWindow, GapMustBeBelowHalfDeltaTAndTiesGoToTheOlderScan) {
  // Binary-exact stamps (delta_t = 0.5): target 1.5 for j = 1.
  ScanWindow tie({2, 0.5, 100});
  tie.push(scan(1), pose_x(0), 1.375);
  tie.push(scan(2), pose_x(0), 1.625);  // both 0.125 from the target: the older one (strict <)
  tie.push(scan(3), pose_x(0), 2.0);
  EXPECT_EQ(first_x(tie.window()), (std::vector<float>{3.0f, 1.0f}));
  ScanWindow edge({2, 0.5, 100});
  edge.push(scan(1), pose_x(0), 1.25);  // gap exactly delta_t / 2: not taken (but still stored:
  edge.push(scan(3), pose_x(0), 2.0);   // 2.0 - 1.25 = 0.75 <= the horizon 0.5 + 0.25)
  EXPECT_EQ(edge.stored_scans(), 2u);
  EXPECT_EQ(offsets(edge.window()), (std::vector<int>{0}));
}

TEST(ScanWindow, EqualStampIsAReset) {
  ScanWindow w({3, 0.1, 100});
  w.push(scan(0), pose_x(0), 1.0);
  w.push(scan(1), pose_x(0), 1.0);
  EXPECT_EQ(w.reset_count(), 1);
  EXPECT_EQ(w.stored_scans(), 1u);
}

TEST(ScanWindow, EmptyBeforeFirstPushAndBadInputsRejected) {
  ScanWindow w({3, 0.1, 100});
  const Window empty = w.window();
  EXPECT_EQ(empty.scans, 0);
  EXPECT_EQ(empty.points.rows(), 0);
  EXPECT_THROW(w.push(scan(0), pose_x(0), std::nan("")), std::invalid_argument);
  Eigen::Isometry3d bad = pose_x(0);
  bad.translation().y() = std::numeric_limits<double>::infinity();
  EXPECT_THROW(w.push(scan(0), bad, 0.0), std::invalid_argument);
  EXPECT_EQ(w.stored_scans(), 0u);
  EXPECT_THROW(ScanWindow({0, 0.1, 100}), std::invalid_argument);
  EXPECT_THROW(ScanWindow({3, 0.0, 100}), std::invalid_argument);
}

TEST(ScanWindow, AlignmentUsesTheGeneralInverseAndDoesNotDependOnThreads) {
  // A slightly non-orthonormal pose (as read from a 7-digit poses.txt): the general inverse.
  Eigen::Isometry3d a = Eigen::Isometry3d::Identity(), b = Eigen::Isometry3d::Identity();
  a.linear() = Eigen::AngleAxisd(0.3, Eigen::Vector3d::UnitZ()).toRotationMatrix();
  a.linear()(0, 1) += 1e-7;
  a.translation() << 1.5, -2.0, 0.25;
  b.linear() = Eigen::AngleAxisd(0.35, Eigen::Vector3d(0.1, 0.0, 1.0).normalized()).toRotationMatrix();
  b.translation() << 3.0, -1.0, 0.3;
  std::mt19937 rng(3);
  std::uniform_real_distribution<float> u(-80.0f, 80.0f);
  PointsXYZI p(50000, 4);
  for (int64_t i = 0; i < p.rows(); ++i) p.row(i) << u(rng), u(rng), u(rng) / 20, u(rng);
  const PointsXYZI one = align_points(p, a, b);
  ThreadPool pool(2);
  const PointsXYZI two = align_points(p, a, b, &pool);
  EXPECT_TRUE((one.array() == two.array()).all());
  const Eigen::Matrix4d T = b.matrix().inverse() * a.matrix();
  for (int64_t i = 0; i < p.rows(); i += 997) {
    const Eigen::Vector4d h(p(i, 0), p(i, 1), p(i, 2), 1.0);
    const Eigen::Vector4d q = T * h;
    EXPECT_NEAR(one(i, 0), q.x(), 1e-5);
    EXPECT_NEAR(one(i, 1), q.y(), 1e-5);
    EXPECT_NEAR(one(i, 2), q.z(), 1e-5);
    EXPECT_EQ(one(i, 3), p(i, 3));
  }
}

}  // namespace
}  // namespace insmos
