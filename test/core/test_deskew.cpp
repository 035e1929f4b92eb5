// De-skewing (insmos/deskew.hpp): a static wall seen by a moving, turning sensor during its sweep
// is straight again; no motion changes nothing; bad times and points are left alone and counted.
#include "insmos/deskew.hpp"

#include <cmath>
#include <functional>
#include <limits>
#include <stdexcept>
#include <vector>

#include <gtest/gtest.h>

namespace insmos {
namespace {

constexpr double kPi = 3.14159265358979323846;
constexpr double kWallX = 12.0;  // the static wall: the plane x = 12 of the fixed frame
constexpr double kNaN = std::numeric_limits<double>::quiet_NaN();

using Trajectory = std::function<Eigen::Isometry3d(double)>;

Eigen::Isometry3d make_pose(const Eigen::Vector3d& translation, double yaw, double pitch = 0) {
  Eigen::Isometry3d pose = Eigen::Isometry3d::Identity();
  pose.linear() = (Eigen::AngleAxisd(yaw, Eigen::Vector3d::UnitZ()) *
                   Eigen::AngleAxisd(pitch, Eigen::Vector3d::UnitY())).toRotationMatrix();
  pose.translation() = translation;
  return pose;
}

// Constant rates: linear translation, rotation about one fixed axis at a constant rate. Slerp and
// linear interpolation between any two of its poses give it back exactly.
Eigen::Isometry3d constant_rates(double t) {
  Eigen::Isometry3d pose = make_pose({2.0 + 15.0 * t, -1.0 + 3.0 * t, 1.7 + 0.5 * t}, 0.2, 0.05);
  pose.linear() = pose.linear() * Eigen::AngleAxisd(2.0 * t, Eigen::Vector3d(0.1, 0.2, 1.0).normalized()).toRotationMatrix();
  return pose;
}

// A car on a circle: 10 m/s with a yaw rate of 1 rad/s (radius 10 m). The translation is an arc,
// which linear interpolation only approximates.
Eigen::Isometry3d turning_car(double t) {
  const double yaw = 0.3 + 1.0 * t, r = 10.0;
  return make_pose({r * std::sin(yaw) - r * std::sin(0.3) + 1.0, -r * std::cos(yaw) + r * std::cos(0.3), 1.8}, yaw);
}

struct Sweep {
  PointsXYZI points;          // in the sensor frame at each point's time
  std::vector<double> times;  // relative to the stamp
};

// The sensor fires `n` rays from azimuth -60 to +60 degrees (and a few elevations) between
// `start` and `end`, each at its own time, at the wall.
Sweep sweep_of_wall(const Trajectory& trajectory, double start, double end, int n = 600) {
  Sweep sweep;
  sweep.points.resize(n, 4);
  for (int i = 0; i < n; ++i) {
    const double f = double(i) / (n - 1);
    const double t = start * (1 - f) + end * f;  // exactly start and end at the ends
    const double azimuth = (-60.0 + 120.0 * f) * kPi / 180.0;
    const double elevation = (-10.0 + 5.0 * (i % 5)) * kPi / 180.0;
    const Eigen::Vector3d ray(std::cos(azimuth) * std::cos(elevation), std::sin(azimuth) * std::cos(elevation),
                              std::sin(elevation));
    const Eigen::Isometry3d pose = trajectory(t);
    const Eigen::Vector3d origin = pose.translation(), direction = pose.linear() * ray;
    const Eigen::Vector3d hit = origin + direction * ((kWallX - origin.x()) / direction.x());
    const Eigen::Vector3d seen = pose.inverse() * hit;
    sweep.points.row(i) << float(seen.x()), float(seen.y()), float(seen.z()), float(f);
    sweep.times.push_back(t);
  }
  return sweep;
}

// How far the points, placed in the fixed frame with the stamp's pose, lie from the wall (m).
double max_wall_error(const PointsXYZI& points, const Eigen::Isometry3d& stamp_pose) {
  double worst = 0;
  for (Eigen::Index k = 0; k < points.rows(); ++k) {
    const Eigen::Vector3d world = stamp_pose * points.row(k).head<3>().cast<double>().transpose();
    worst = std::max(worst, std::abs(world.x() - kWallX));
  }
  return worst;
}

SweepMotion motion_of(const Trajectory& trajectory, const std::vector<double>& times) {
  std::vector<PoseAtTime> poses;
  for (double t : times) poses.push_back({t, trajectory(t)});
  return SweepMotion(poses);
}

TEST(Deskew, StraightensAWallSeenByASensorMovingAtConstantRates) {
  // The stamp lies inside the sweep (-60 ms ... +40 ms), as with drivers that stamp its middle.
  Sweep sweep = sweep_of_wall(constant_rates, -0.06, 0.04);
  const double skewed = max_wall_error(sweep.points, constant_rates(0.0));
  EXPECT_GT(skewed, 0.5) << "the test sweep must be visibly skewed";
  const PointsXYZI before = sweep.points;

  const DeskewStats stats = deskew(sweep.points, sweep.times, motion_of(constant_rates, {-0.06, 0.04}));
  EXPECT_EQ(stats.moved, 600u);
  EXPECT_EQ(stats.without_time + stats.outside_motion + stats.invalid_points, 0u);
  // Exact for constant rates, up to float rounding of 12 m coordinates.
  EXPECT_LT(max_wall_error(sweep.points, constant_rates(0.0)), 2e-5) << "skewed by " << skewed << " m before";
  EXPECT_TRUE(sweep.points.col(3).isApprox(before.col(3))) << "the intensities stay";
}

TEST(Deskew, StraightensAWallSeenFromATurningCarWithinMillimetres) {
  // Stamped at the sweep's end (times -0.1 ... 0): the translation is an arc of 1 m, approximated
  // by chords between the three poses (start, middle, stamp): sagitta r (1 - cos(0.025)) = 3 mm.
  Sweep sweep = sweep_of_wall(turning_car, -0.1, 0.0);
  const double skewed = max_wall_error(sweep.points, turning_car(0.0));
  EXPECT_GT(skewed, 0.5);
  const DeskewStats stats = deskew(sweep.points, sweep.times, motion_of(turning_car, {-0.1, -0.05, 0.0}));
  EXPECT_EQ(stats.moved, 600u);
  const double error = max_wall_error(sweep.points, turning_car(0.0));
  EXPECT_LT(error, 5e-3) << "skewed by " << skewed << " m before";
  // With the ends only, the chord's error is 4x larger (12.5 mm), still far below the skew.
  Sweep two = sweep_of_wall(turning_car, -0.1, 0.0);
  deskew(two.points, two.times, motion_of(turning_car, {-0.1, 0.0}));
  EXPECT_LT(max_wall_error(two.points, turning_car(0.0)), 2e-2);
  EXPECT_GT(max_wall_error(two.points, turning_car(0.0)), error);
}

TEST(Deskew, NoMotionChangesNothing) {
  Sweep sweep = sweep_of_wall(constant_rates, -0.1, 0.0, 200);
  const PointsXYZI before = sweep.points;
  // Identity poses: bit for bit.
  deskew(sweep.points, sweep.times, SweepMotion({{-0.1, Eigen::Isometry3d::Identity()}, {0.0, Eigen::Isometry3d::Identity()}}));
  EXPECT_EQ(sweep.points, before);
  // The same pose all along (standing still somewhere): float rounding only.
  const Eigen::Isometry3d parked = make_pose({105.0, -40.0, 3.0}, 2.5, 0.1);
  const DeskewStats stats = deskew(sweep.points, sweep.times, SweepMotion({{-0.1, parked}, {0.0, parked}}));
  EXPECT_EQ(stats.moved, 200u);
  EXPECT_LT((sweep.points - before).cwiseAbs().maxCoeff(), 1e-5f);
  // A single pose is a sensor standing still, too.
  deskew(sweep.points, sweep.times, SweepMotion({{0.0, parked}}));
  EXPECT_LT((sweep.points - before).cwiseAbs().maxCoeff(), 1e-5f);
}

TEST(Deskew, TimesOutsideTheSweepAndBadTimesAndPoints) {
  const std::vector<double> known = {-0.05, 0.05};
  const SweepMotion motion = motion_of(constant_rates, known);
  constexpr float kInf = std::numeric_limits<float>::infinity();
  PointsXYZI points(7, 4);
  points << 5, 1, 0, 0.1f,   // t = 0.08: after the last known pose
            5, 1, 0, 0.1f,   // t = -0.2: before the first
            5, 1, 0, 0.1f,   // t = NaN
            5, 1, 0, 0.1f,   // t = 5 s: beyond max_time_offset (1 s)
            NAN, 1, 0, 0.1f, // a NaN point
            kInf, 1, 0, 0.1f,  // an infinite one
            3.4e38f, 3.4e38f, 0, 0.1f;  // a finite one the move takes beyond float's range
  const std::vector<double> times = {0.08, -0.2, kNaN, 5.0, 0.0, 0.0, 0.05};
  const PointsXYZI before = points;
  const DeskewStats stats = deskew(points, times, motion);
  EXPECT_EQ(stats.moved, 2u);
  EXPECT_EQ(stats.outside_motion, 2u);
  EXPECT_EQ(stats.without_time, 2u);
  EXPECT_EQ(stats.invalid_points, 3u);
  // Outside: the pose of the nearest end is held, not extrapolated.
  const Eigen::Vector3d p(5, 1, 0);
  const Eigen::Isometry3d to_stamp = constant_rates(0.0).inverse();
  EXPECT_TRUE(points.row(0).head<3>().cast<double>().transpose().isApprox(to_stamp * constant_rates(0.05) * p, 1e-6));
  EXPECT_TRUE(points.row(1).head<3>().cast<double>().transpose().isApprox(to_stamp * constant_rates(-0.05) * p, 1e-6));
  for (int k : {2, 3, 5, 6}) EXPECT_EQ(points.row(k), before.row(k)) << k;
  EXPECT_TRUE(std::isnan(points(4, 0)));
  EXPECT_TRUE(points.bottomRows(1).allFinite()) << "a finite point never becomes infinite";
}

TEST(Deskew, PoseBetweenKnownPosesAndBeyond) {
  const SweepMotion motion = motion_of(constant_rates, {-0.1, 0.0, 0.1});
  for (double t : {-0.1, -0.07, 0.0, 0.033, 0.1}) {
    EXPECT_TRUE(motion.pose_at(t).isApprox(constant_rates(t), 1e-9)) << t;
  }
  EXPECT_TRUE(motion.pose_at(-3.0).isApprox(constant_rates(-0.1)));
  EXPECT_TRUE(motion.pose_at(3.0).isApprox(constant_rates(0.1)));
  EXPECT_TRUE(motion.pose_at(kNaN).matrix().allFinite());
  EXPECT_DOUBLE_EQ(motion.first_time(), -0.1);
  EXPECT_DOUBLE_EQ(motion.last_time(), 0.1);
}

TEST(Deskew, TheBlendedGridMatchesTheExactMotion) {
  // Points 80 m away at scattered times of a sweep turning at 1 rad/s: each moved as the exact
  // pose(0)^-1 pose(t) would move it, up to float rounding of 80 m coordinates.
  const SweepMotion motion = motion_of(turning_car, {-0.1, -0.05, 0.0});
  const int n = 997;
  PointsXYZI points(n, 4);
  std::vector<double> times;
  for (int k = 0; k < n; ++k) {
    const double a = 0.37 * k;
    points.row(k) << float(80 * std::cos(a)), float(80 * std::sin(a)), float(0.01 * (k % 200) - 1), 0.f;
    times.push_back(-0.1 * std::fmod(0.618034 * k, 1.0));
  }
  const PointsXYZI before = points;
  deskew(points, times, motion);
  const Eigen::Isometry3d to_stamp = motion.pose_at(0.0).inverse();
  double worst = 0;
  for (int k = 0; k < n; ++k) {
    const Eigen::Vector3d exact = to_stamp * motion.pose_at(times[k]) * before.row(k).head<3>().cast<double>().transpose();
    worst = std::max(worst, (points.row(k).head<3>().cast<double>().transpose() - exact).cwiseAbs().maxCoeff());
  }
  EXPECT_LT(worst, 2e-5);
}

TEST(Deskew, UsableTimeSpan) {
  const double inf = std::numeric_limits<double>::infinity();
  const auto span = usable_time_span({kNaN, 0.02, -0.04, inf, 7.0, -inf, 0.09});
  ASSERT_TRUE(span);
  EXPECT_DOUBLE_EQ(span->first, -0.04);
  EXPECT_DOUBLE_EQ(span->last, 0.09);
  EXPECT_EQ(span->usable, 3u);
  EXPECT_FALSE(usable_time_span({kNaN, inf, 2.0}));
  EXPECT_FALSE(usable_time_span({}));
  DeskewConfig wide;
  wide.max_time_offset = 10.0;
  EXPECT_EQ(usable_time_span({kNaN, 7.0}, wide)->usable, 1u);
}

TEST(Deskew, BadMotionAndSizesAreErrors) {
  const Eigen::Isometry3d id = Eigen::Isometry3d::Identity();
  EXPECT_THROW(SweepMotion({}), std::invalid_argument);
  EXPECT_THROW(SweepMotion({{0.0, id}, {0.0, id}}), std::invalid_argument);
  EXPECT_THROW(SweepMotion({{0.1, id}, {0.0, id}}), std::invalid_argument);
  EXPECT_THROW(SweepMotion({{kNaN, id}}), std::invalid_argument);
  Eigen::Isometry3d bad = id;
  bad.translation().x() = kNaN;
  EXPECT_THROW(SweepMotion({{0.0, bad}}), std::invalid_argument);
  Eigen::Isometry3d slightly_off = id;  // R 0.1 % too long (tf2 accepts quaternions 1 % off unit length)
  slightly_off.linear() *= 1.001;
  const SweepMotion accepted({{0.0, slightly_off}});
  EXPECT_LT((accepted.pose_at(0.0).linear() - Eigen::Matrix3d::Identity()).cwiseAbs().maxCoeff(), 1e-12)
      << "made an exact rotation";
  Eigen::Isometry3d mirrored = id;
  mirrored.linear().diagonal() << 1, 1, -1;
  EXPECT_THROW(SweepMotion({{0.0, mirrored}}), std::invalid_argument);
  Eigen::Isometry3d scaled = id;
  scaled.linear() *= 1.1;
  try {
    SweepMotion motion({{0.0, id}, {0.1, scaled}});
    FAIL() << "a scaled rotation was accepted";
  } catch (const std::invalid_argument& e) {
    EXPECT_NE(std::string(e.what()).find("sweep pose 1"), std::string::npos) << e.what();
  }
  PointsXYZI points = PointsXYZI::Zero(3, 4);
  EXPECT_THROW(deskew(points, {0.0, 0.0}, SweepMotion({{0.0, id}})), std::invalid_argument);
}

}  // namespace
}  // namespace insmos
