// Instance-based refinement (paper Alg. 1, DESIGN §5), rule by rule. The first eight tests mirror
// training/tests/test_refinement.py case by case (same scenes, same expectations; the clusters'
// random points come from std::mt19937 instead of numpy, inside the same extents); the rest are
// C++-only checks of the comparisons, the point-in-box tests and the history.
#include "insmos/refinement.hpp"

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <random>

#include <gtest/gtest.h>

namespace insmos {
namespace {

const RefinementConfig CFG{};  // DEFAULTS

// 40 points uniform in the box [-0.5, 0.5]^3 * (3.6, 1.6, 1.2) + centre.
PointsXYZd cluster(const Eigen::Vector3d& centre, int n = 40, unsigned seed = 0) {
  std::mt19937 rng(seed);
  std::uniform_real_distribution<double> u(-0.5, 0.5);
  PointsXYZd p(n, 3);
  for (int i = 0; i < n; ++i) {
    p(i, 0) = u(rng) * 3.6 + centre.x();
    p(i, 1) = u(rng) * 1.6 + centre.y();
    p(i, 2) = u(rng) * 1.2 + centre.z();
  }
  return p;
}

Box box_at(const Eigen::Vector3d& centre, ObjectClass cls = ObjectClass::kCar,
           const Eigen::Vector3d& size = Eigen::Vector3d(4.0, 2.0, 1.6)) {
  Box b;
  b.cls = cls;
  b.center = centre;
  b.size = size;
  b.yaw = 0.0;
  return b;
}

struct Scene {
  PointsXYZd xyz;
  std::vector<uint8_t> moving;
  std::vector<double> prob;
  std::vector<Box> boxes;
};

// n_boxes clusters of 40 points; the first moving_share of each cluster's points move.
Scene scene(int n_boxes, const std::vector<double>& moving_share, std::vector<ObjectClass> labels = {}) {
  if (labels.empty()) labels.assign(static_cast<std::size_t>(n_boxes), ObjectClass::kCar);
  Scene s;
  s.xyz.resize(40 * n_boxes, 3);
  for (int k = 0; k < n_boxes; ++k) {
    const Eigen::Vector3d centre(8.0 * k, 0.0, 0.0);
    s.xyz.middleRows(40 * k, 40) = cluster(centre, 40, static_cast<unsigned>(k));
    const int m = static_cast<int>(std::lround(moving_share[static_cast<std::size_t>(k)] * 40));
    for (int i = 0; i < 40; ++i) s.moving.push_back(i < m);
    s.boxes.push_back(box_at(centre, labels[static_cast<std::size_t>(k)]));
  }
  for (uint8_t m : s.moving) s.prob.push_back(m ? 0.9 : 1e-7);
  return s;
}

PointsXYZd shifted(const PointsXYZd& xyz, double dx) {
  PointsXYZd out = xyz;
  out.col(0).array() -= dx;
  return out;
}

std::vector<Box> shifted(std::vector<Box> boxes, double dx) {
  for (Box& b : boxes) b.center.x() -= dx;
  return boxes;
}

Eigen::Matrix4d pose_x(double x) {
  Eigen::Matrix4d p = Eigen::Matrix4d::Identity();
  p(0, 3) = x;
  return p;
}

int64_t count(const std::vector<uint8_t>& v, std::size_t begin = 0, std::size_t end = SIZE_MAX) {
  int64_t c = 0;
  for (std::size_t i = begin; i < std::min(end, v.size()); ++i) c += v[i] != 0;
  return c;
}

PointsXYZd vstack(const PointsXYZd& a, const PointsXYZd& b) {
  PointsXYZd out(a.rows() + b.rows(), 3);
  out << a, b;
  return out;
}

// ---------------------------------------------------------------- the Python cases
TEST(Refinement, Rule1BoxWithMostlyMovingPointsMovesEntirely) {
  const Scene s = scene(2, {0.7, 0.5});
  const RefinementOutput out = refine(s.xyz, s.moving, s.prob, s.boxes, Eigen::Matrix4d::Identity(), {}, CFG);
  EXPECT_EQ(out.box_moving, (std::vector<uint8_t>{1, 0}));
  EXPECT_EQ(count(out.moving, 0, 40), 40);   // every point of box 0 is moving now
  EXPECT_EQ(count(out.moving, 40, 80), 20);  // box 1 keeps the network's labels
}

TEST(Refinement, PointsOutsideBoxesKeepTheirLabel) {
  const Scene s = scene(1, {1.0});
  PointsXYZd extra(2, 3);
  extra << 50.0, 0, 0, 60.0, 0, 0;
  std::vector<uint8_t> moving = s.moving;
  moving.push_back(1);
  moving.push_back(0);
  std::vector<double> prob = s.prob;
  prob.push_back(0.9);
  prob.push_back(0.0);
  const RefinementOutput out =
      refine(vstack(s.xyz, extra), moving, prob, s.boxes, Eigen::Matrix4d::Identity(), {}, CFG);
  EXPECT_EQ(out.moving[40], 1);
  EXPECT_EQ(out.moving[41], 0);
}

TEST(Refinement, Rule2HighlyDynamicScenePromotesCarsWithLowConfidence) {
  // 6 cars with 40 % moving points (> alpha1 = 0.3, < alpha0): more than beta1 = 5 moving cars
  Scene s = scene(7, {0.4, 0.4, 0.4, 0.4, 0.4, 0.4, 0.0});
  std::vector<double> prob(s.moving.size(), 1e-4);  // above beta0 = 1e-5 everywhere
  RefinementOutput out = refine(s.xyz, s.moving, prob, s.boxes, Eigen::Matrix4d::Identity(), {}, CFG);
  EXPECT_EQ(out.box_moving, std::vector<uint8_t>(7, 1));
  // with only 5 such cars the scene is not highly dynamic
  s = scene(6, {0.4, 0.4, 0.4, 0.4, 0.4, 0.0});
  prob.assign(s.moving.size(), 1e-4);
  out = refine(s.xyz, s.moving, prob, s.boxes, Eigen::Matrix4d::Identity(), {}, CFG);
  EXPECT_EQ(out.box_moving, std::vector<uint8_t>(6, 0));
}

TEST(Refinement, Rule2OnlyAppliesToCars) {
  std::vector<ObjectClass> labels(6, ObjectClass::kCar);
  labels.push_back(ObjectClass::kPedestrian);
  const Scene s = scene(7, std::vector<double>(7, 0.4), labels);
  const std::vector<double> prob(s.moving.size(), 1e-4);
  const RefinementOutput out = refine(s.xyz, s.moving, prob, s.boxes, Eigen::Matrix4d::Identity(), {}, CFG);
  EXPECT_EQ(out.box_moving, (std::vector<uint8_t>{1, 1, 1, 1, 1, 1, 0}));
}

TEST(Refinement, Rule3InstancesMovingInPastScansKeepMoving) {
  Refiner refiner(CFG);
  const Scene s = scene(1, {1.0});
  // the ego drives 1 m forward per scan; the car stays in the world frame, so it appears 1 m closer
  for (int k = 0; k < 4; ++k) {
    refiner(shifted(s.xyz, k), s.moving, s.prob, shifted(s.boxes, k), pose_x(k));
  }
  const std::vector<uint8_t> still(s.moving.size(), 0);
  const std::vector<double> zero(s.moving.size(), 0.0);
  const RefinementOutput out = refiner(shifted(s.xyz, 4), still, zero, shifted(s.boxes, 4), pose_x(4));
  EXPECT_EQ(out.box_moving, (std::vector<uint8_t>{1}));  // matched to a moving box in 4 > theta1 = 3 past scans
  EXPECT_EQ(count(out.moving), 40);
}

TEST(Refinement, Rule3NeedsMoreThanTheta1MatchesAndMatchingSizes) {
  const Scene s = scene(1, {1.0});
  const std::vector<uint8_t> still(s.moving.size(), 0);
  const std::vector<double> zero(s.moving.size(), 0.0);
  const Eigen::Matrix4d I = Eigen::Matrix4d::Identity();
  {
    Refiner refiner(CFG);
    for (int k = 0; k < 3; ++k) refiner(s.xyz, s.moving, s.prob, s.boxes, I);  // only three past moving observations
    EXPECT_EQ(refiner(s.xyz, still, zero, s.boxes, I).box_moving, (std::vector<uint8_t>{0}));
  }
  Refiner refiner(CFG);
  for (int k = 0; k < 5; ++k) refiner(s.xyz, s.moving, s.prob, s.boxes, I);
  std::vector<Box> bigger = s.boxes;
  bigger[0].size.x() += 0.5;  // sizes differ by more than 0.3 m: no match
  EXPECT_EQ(refiner(s.xyz, still, zero, bigger, I).box_moving, (std::vector<uint8_t>{0}));
}

// test_rule3_verdicts_join_the_history_so_a_matched_box_stays_moving of test_refinement.py.
TEST(Refinement, Rule3VerdictsJoinTheHistorySoAMatchedBoxStaysMoving) {
  Refiner refiner(CFG);
  const Scene s = scene(1, {1.0});
  const std::vector<uint8_t> still(s.moving.size(), 0);
  const std::vector<double> zero(s.moving.size(), 0.0);
  const Eigen::Matrix4d I = Eigen::Matrix4d::Identity();
  for (int k = 0; k < 4; ++k) refiner(s.xyz, s.moving, s.prob, s.boxes, I);
  for (int k = 0; k < 8; ++k) EXPECT_EQ(refiner(s.xyz, still, zero, s.boxes, I).box_moving, (std::vector<uint8_t>{1}));
  for (const PastInstances& past : refiner.history()) EXPECT_EQ(past.moving, (std::vector<uint8_t>{1}));
  // once the box stops matching (it is gone for theta0 scans) the latch is released
  for (int k = 0; k < CFG.theta0; ++k) refiner(s.xyz, still, zero, std::vector<Box>{}, I);
  EXPECT_EQ(refiner(s.xyz, still, zero, s.boxes, I).box_moving, (std::vector<uint8_t>{0}));
}

TEST(Refinement, AlphaStaticMakesAMostlyStaticBoxStaticAndZeroSwitchesItOff) {
  // box 0: 20 % moving points (below alpha_static 0.3): all static; box 1: 40 % keeps its labels;
  // box 2: 70 % moves by rule 1 whatever alpha_static says; a moving point in no box keeps its label.
  Scene s = scene(3, {0.2, 0.4, 0.7});
  PointsXYZd extra(1, 3);
  extra << 100.0, 0.0, 0.0;
  const PointsXYZd xyz = vstack(s.xyz, extra);
  s.moving.push_back(1);
  s.prob.push_back(0.9);
  RefinementConfig cfg = CFG;
  cfg.alpha_static = 0.3;
  const RefinementOutput out = refine(xyz, s.moving, s.prob, s.boxes, Eigen::Matrix4d::Identity(), {}, cfg);
  EXPECT_EQ(out.box_moving, (std::vector<uint8_t>{0, 0, 1}));
  EXPECT_EQ(count(out.moving, 0, 40), 0);
  EXPECT_EQ(count(out.moving, 40, 80), 16);
  EXPECT_EQ(count(out.moving, 80, 120), 40);
  EXPECT_EQ(out.moving.back(), 1);
  EXPECT_EQ(CFG.alpha_static, 0.0);  // the default: the paper's rules
  EXPECT_EQ(count(refine(xyz, s.moving, s.prob, s.boxes, Eigen::Matrix4d::Identity(), {}, CFG).moving, 0, 40), 8);
}

TEST(Refinement, APointInAMovingAndAStaticBoxStaysMoving) {
  Scene s = scene(1, {1.0});
  const Box inner = box_at({1.0, 0.0, 0.0}, ObjectClass::kCar, {1.6, 2.0, 1.6});  // over the cluster's right part
  const std::vector<int64_t> shared = box_point_sets(s.xyz, {inner}, CFG.z_lift)[0];
  for (int64_t i : shared) s.moving[static_cast<std::size_t>(i)] = 0;  // the inner box: no moving point
  RefinementConfig cfg = CFG;
  cfg.alpha0 = 0.3;
  cfg.alpha_static = 0.2;
  const RefinementOutput out =
      refine(s.xyz, s.moving, s.prob, {s.boxes[0], inner}, Eigen::Matrix4d::Identity(), {}, cfg);
  EXPECT_GT(shared.size(), 0u);
  EXPECT_LT(shared.size(), 28u);
  EXPECT_EQ(out.box_moving, (std::vector<uint8_t>{1, 0}));
  EXPECT_EQ(count(out.moving), 40);  // every point is in the moving box 0
}

TEST(Refinement, ScansNotRememberedDoNotJoinTheHistory) {
  // Segmenter passes remember_scan = false on partial windows: their boxes cannot feed rule 3.
  Refiner refiner(CFG);
  const Scene s = scene(1, {1.0});
  const Eigen::Matrix4d I = Eigen::Matrix4d::Identity();
  for (int k = 0; k < 8; ++k) {
    EXPECT_EQ(refiner(s.xyz, s.moving, s.prob, s.boxes, I, false).box_moving, (std::vector<uint8_t>{1}));
  }
  EXPECT_TRUE(refiner.history().empty());
  const std::vector<uint8_t> still(s.moving.size(), 0);
  const std::vector<double> zero(s.moving.size(), 0.0);
  EXPECT_EQ(refiner(s.xyz, still, zero, s.boxes, I).box_moving, (std::vector<uint8_t>{0}));
}

TEST(Refinement, HistoryIsKeptByValueAndBounded) {
  Refiner refiner(CFG);
  Scene s = scene(1, {1.0});
  for (int k = 0; k < 8; ++k) refiner(s.xyz, s.moving, s.prob, s.boxes, Eigen::Matrix4d::Identity());
  EXPECT_EQ(refiner.history().size(), static_cast<std::size_t>(CFG.theta0));
  s.boxes[0].center.setConstant(1000.0);  // the caller reuses its data: the history must not change
  EXPECT_EQ(refiner.history().front().boxes[0].center.x(), 0.0);
}

TEST(Refinement, GroundPointsUnderABoxAreNotTakenIn) {
  const Scene s = scene(1, {1.0});
  PointsXYZd ground(2, 3);
  ground << 0.0, 0.0, -0.79, 0.5, 0.2, -0.78;  // within 3 cm above the box bottom (-0.8)
  std::vector<uint8_t> moving = s.moving;
  moving.insert(moving.end(), {0, 0});
  std::vector<double> prob = s.prob;
  prob.insert(prob.end(), {0.0, 0.0});
  const RefinementOutput out =
      refine(vstack(s.xyz, ground), moving, prob, s.boxes, Eigen::Matrix4d::Identity(), {}, CFG);
  EXPECT_EQ(out.moving[40], 0);
  EXPECT_EQ(out.moving[41], 0);
}

// ---------------------------------------------------------------- C++ only
TEST(Refinement, ComparisonsAreStrict) {
  // 24 of 40 moving: share 0.6 == alpha0 is not "> alpha0"; 25 of 40 is.
  Scene s = scene(2, {24.0 / 40, 25.0 / 40});
  RefinementOutput out = refine(s.xyz, s.moving, s.prob, s.boxes, Eigen::Matrix4d::Identity(), {}, CFG);
  EXPECT_EQ(out.box_moving, (std::vector<uint8_t>{0, 1}));
  // rule 2: exactly half of the points above beta0 is not "> 0.5"; 6 cars with share 12/40 = 0.3
  // == alpha1 do not count, 13/40 do
  s = scene(7, {13.0 / 40, 13.0 / 40, 13.0 / 40, 13.0 / 40, 13.0 / 40, 13.0 / 40, 0.0});
  std::vector<double> prob(s.moving.size(), 1e-4);
  for (int i = 240; i < 260; ++i) prob[static_cast<std::size_t>(i)] = 1e-5;  // box 6: half at beta0 exactly
  out = refine(s.xyz, s.moving, prob, s.boxes, Eigen::Matrix4d::Identity(), {}, CFG);
  EXPECT_EQ(out.box_moving, (std::vector<uint8_t>{1, 1, 1, 1, 1, 1, 0}));
  prob[240] = 2e-5;  // now 21 of 40
  out = refine(s.xyz, s.moving, prob, s.boxes, Eigen::Matrix4d::Identity(), {}, CFG);
  EXPECT_EQ(out.box_moving, std::vector<uint8_t>(7, 1));
  s = scene(7, {12.0 / 40, 12.0 / 40, 12.0 / 40, 12.0 / 40, 12.0 / 40, 12.0 / 40, 0.0});
  prob.assign(s.moving.size(), 1e-4);
  out = refine(s.xyz, s.moving, prob, s.boxes, Eigen::Matrix4d::Identity(), {}, CFG);
  EXPECT_EQ(out.box_moving, std::vector<uint8_t>(7, 0));
}

TEST(Refinement, Rule3MatchThresholdsAreStrictAndUseTheRelativePose) {
  const Scene s = scene(1, {1.0});
  const std::vector<uint8_t> still(s.moving.size(), 0);
  const std::vector<double> zero(s.moving.size(), 0.0);
  // four past scans with the box 0.75 m to the side (binary exact): |dy| = 0.75 < 1 matches
  auto run = [&](double dy, double dsize) {
    Refiner refiner(CFG);
    std::vector<Box> past = s.boxes;
    past[0].center.y() += dy;
    past[0].size.y() += dsize;
    for (int k = 0; k < 4; ++k) refiner(s.xyz, s.moving, s.prob, past, Eigen::Matrix4d::Identity());
    return refiner(s.xyz, still, zero, s.boxes, Eigen::Matrix4d::Identity()).box_moving[0];
  };
  EXPECT_EQ(run(0.75, 0.0), 1);
  EXPECT_EQ(run(1.0, 0.0), 0);    // |dy| = match_xy: no match
  EXPECT_EQ(run(0.0, 0.25), 1);
  EXPECT_EQ(run(0.0, 0.375), 0);  // size differs by > 0.3
  // the past box is moving only where its refined state says so: 4 static past boxes never match
  Refiner refiner(CFG);
  for (int k = 0; k < 4; ++k) refiner(s.xyz, still, zero, s.boxes, Eigen::Matrix4d::Identity());
  EXPECT_EQ(refiner(s.xyz, still, zero, s.boxes, Eigen::Matrix4d::Identity()).box_moving[0], 0);
}

TEST(Refinement, APointMayBelongToSeveralBoxes) {
  // two overlapping boxes; the shared points move with either box
  PointsXYZd xyz(3, 3);
  xyz << 0.0, 0, 0,  // in both
      -1.5, 0, 0,    // only in box 0
      1.5, 0, 0;     // only in box 1
  std::vector<Box> boxes{box_at({-0.5, 0, 0}, ObjectClass::kPedestrian, {2.5, 1, 1}),
                         box_at({0.5, 0, 0}, ObjectClass::kPedestrian, {2.5, 1, 1})};
  const auto sets = box_point_sets(xyz, boxes, 0.0);
  EXPECT_EQ(sets[0], (std::vector<int64_t>{0, 1}));
  EXPECT_EQ(sets[1], (std::vector<int64_t>{0, 2}));
  EXPECT_EQ(points_in_boxes(xyz, boxes, 0.0), (std::vector<int32_t>{0, 0, 1}));  // the first box wins
  const RefinementOutput out = refine(xyz, {1, 1, 0}, {0.9, 0.9, 0.0}, boxes, Eigen::Matrix4d::Identity(), {}, CFG);
  EXPECT_EQ(out.box_moving, (std::vector<uint8_t>{1, 0}));  // box 1: 1 of 2
  EXPECT_EQ(out.moving, (std::vector<uint8_t>{1, 1, 0}));
}

TEST(Refinement, InsideBoxIsTheRotatedLiftedBox) {
  Box b = box_at({10, 5, 0}, ObjectClass::kCar, {4, 2, 2});
  b.yaw = M_PI / 2;  // length along y
  EXPECT_TRUE(inside_box({10, 6.9, 0}, b));
  EXPECT_FALSE(inside_box({11.1, 5, 0}, b));
  EXPECT_TRUE(inside_box({10, 5, 1.0}, b));       // the top face is inside (<=)
  EXPECT_FALSE(inside_box({10, 5, -0.99}, b, 0.03));  // the lifted bottom is at -0.97
  EXPECT_TRUE(inside_box({10, 5, 1.02}, b, 0.03));
  Box nan_box = b;
  nan_box.center.x() = NAN;
  EXPECT_FALSE(inside_box({10, 5, 0}, nan_box));
}

TEST(Refinement, GridGivesTheBruteForceSets) {
  // Many boxes over many points use the BEV grid: the sets must equal the all-pairs test.
  std::mt19937 rng(11);
  std::uniform_real_distribution<double> u(-60, 60), h(-2, 2), sz(0.3, 6), yaw(-M_PI, M_PI);
  PointsXYZI pts(60000, 4);
  for (int64_t i = 0; i < pts.rows(); ++i) {
    pts.row(i) << static_cast<float>(u(rng)), static_cast<float>(u(rng) * 0.5), static_cast<float>(h(rng)), 0.0f;
  }
  pts(7, 0) = NAN;  // a non-finite point is in no box
  std::vector<Box> boxes;
  for (int k = 0; k < 120; ++k) {
    Box b = box_at({u(rng), u(rng) * 0.5, h(rng) * 0.5}, static_cast<ObjectClass>(k % 3), {sz(rng), sz(rng), sz(rng)});
    b.yaw = yaw(rng);
    boxes.push_back(b);
  }
  // boxes at the edges of the points' extent and beyond
  boxes.push_back(box_at({-60, -30, 0}, ObjectClass::kCar, {5, 5, 5}));
  boxes.push_back(box_at({200, 0, 0}, ObjectClass::kCar, {5, 5, 5}));
  const auto sets = box_point_sets(pts, boxes, 0.03);
  const auto owner = points_in_boxes(pts, boxes, 0.03);
  std::vector<int32_t> brute_owner(static_cast<std::size_t>(pts.rows()), -1);
  int64_t total = 0;
  for (std::size_t k = 0; k < boxes.size(); ++k) {
    std::vector<int64_t> brute;
    for (int64_t i = 0; i < pts.rows(); ++i) {
      const Eigen::Vector3d p = pts.row(i).head<3>().cast<double>().transpose();
      if (inside_box(p, boxes[k], 0.03)) {
        brute.push_back(i);
        if (brute_owner[static_cast<std::size_t>(i)] < 0) brute_owner[static_cast<std::size_t>(i)] = static_cast<int32_t>(k);
      }
    }
    EXPECT_EQ(sets[k], brute) << "box " << k;
    total += static_cast<int64_t>(brute.size());
  }
  EXPECT_GT(total, 1000);
  EXPECT_EQ(owner, brute_owner);
  // the float overload reads the first n rows only
  const auto first = points_in_boxes(pts, boxes, 0.03, 100);
  EXPECT_EQ(first, std::vector<int32_t>(brute_owner.begin(), brute_owner.begin() + 100));
}

TEST(Refinement, FloatAndDoublePointsGiveTheSameAnswer) {
  const Scene s = scene(3, {0.7, 0.2, 0.65});
  PointsXYZI f(s.xyz.rows(), 4);
  PointsXYZd d(s.xyz.rows(), 3);
  for (int64_t i = 0; i < f.rows(); ++i) {
    for (int c = 0; c < 3; ++c) f(i, c) = static_cast<float>(s.xyz(i, c)), d(i, c) = f(i, c);
    f(i, 3) = 0.0f;
  }
  const std::vector<float> pf(s.prob.begin(), s.prob.end());
  std::vector<double> pd(pf.begin(), pf.end());
  const RefinementOutput a = refine(f, s.moving, pf, s.boxes, Eigen::Matrix4d::Identity(), {}, CFG);
  const RefinementOutput b = refine(d, s.moving, pd, s.boxes, Eigen::Matrix4d::Identity(), {}, CFG);
  EXPECT_EQ(a.moving, b.moving);
  EXPECT_EQ(a.box_moving, b.box_moving);
  EXPECT_EQ(a.box_moving, (std::vector<uint8_t>{1, 0, 1}));
}

TEST(Refinement, Theta0BoundsTheHistoryAndEmptyScansJoinIt) {
  const Scene s = scene(1, {1.0});
  Refiner refiner(CFG);
  for (int k = 0; k < 4; ++k) refiner(s.xyz, s.moving, s.prob, s.boxes, Eigen::Matrix4d::Identity());
  // a scan without boxes (and without points) joins the history too, as in Python
  refiner(PointsXYZd(0, 3), {}, std::vector<double>{}, {}, Eigen::Matrix4d::Identity());
  ASSERT_EQ(refiner.history().size(), 5u);
  EXPECT_TRUE(refiner.history().front().boxes.empty());
  EXPECT_EQ(refiner.history().back().moving, (std::vector<uint8_t>{1}));
  EXPECT_TRUE(refiner.history().back().boxes[0].moving);
  RefinementConfig small = CFG;
  small.theta0 = 2;
  refiner.set_config(small);
  EXPECT_EQ(refiner.history().size(), 2u);
  small.theta0 = 0;
  refiner.set_config(small);
  refiner(s.xyz, s.moving, s.prob, s.boxes, Eigen::Matrix4d::Identity());
  EXPECT_TRUE(refiner.history().empty());
  refiner.set_config(CFG);
  refiner(s.xyz, s.moving, s.prob, s.boxes, Eigen::Matrix4d::Identity());
  refiner.reset();
  EXPECT_TRUE(refiner.history().empty());
  EXPECT_THROW(refine(s.xyz, {1, 0}, s.prob, s.boxes, Eigen::Matrix4d::Identity(), {}, CFG), std::invalid_argument);
}

}  // namespace
}  // namespace insmos
