// bench_deskew: how long insmos::deskew takes on one scan (docs/ROS.md §1, "Per-point time and
// de-skew").
//
//   bench_deskew SCAN.bin [--reps 21]
//
// The scan is a KITTI .bin (x, y, z, intensity float32). Its points get the times of a 10 Hz
// sweep stamped at its end (-0.1 s at azimuth -180 degrees ... 0 at +180), and the sensor moves
// 2 m and turns 0.05 rad during it (20 m/s, 0.5 rad/s). Prints the fastest and the median time of
// the reps, the load of the machine before and after, and the command.
#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <string>
#include <vector>

#include "insmos/deskew.hpp"
#include "insmos/kitti_io.hpp"
#include "bench_args.hpp"

int main(int argc, char** argv) {
  if (argc < 2 || std::string(argv[1]) == "--help") {
    std::fprintf(stderr, "usage: bench_deskew SCAN.bin [--reps N]\n");
    return 2;
  }
  int reps = 21;
  for (int k = 2; k + 1 < argc; k += 2) {
    if (std::string(argv[k]) == "--reps") reps = std::max(1, std::stoi(argv[k + 1]));
  }
  std::string command;
  for (int k = 0; k < argc; ++k) command += std::string(k ? " " : "") + argv[k];
  const std::string load_before = insmos::tools::load_average();

  const insmos::PointsXYZI points = insmos::read_scan(argv[1]);
  constexpr double kPi = 3.14159265358979323846;
  std::vector<double> times(static_cast<std::size_t>(points.rows()));
  for (Eigen::Index k = 0; k < points.rows(); ++k) {
    times[static_cast<std::size_t>(k)] = -0.1 * (1.0 - (std::atan2(points(k, 1), points(k, 0)) + kPi) / (2 * kPi));
  }
  Eigen::Isometry3d start = Eigen::Isometry3d::Identity();
  start.translation() << -2.0, 0.0, 0.0;
  start.linear() = Eigen::AngleAxisd(-0.05, Eigen::Vector3d::UnitZ()).toRotationMatrix();
  const insmos::SweepMotion motion({{-0.1, start}, {0.0, Eigen::Isometry3d::Identity()}});

  std::vector<double> ms;
  std::size_t moved = 0;
  for (int r = 0; r < reps; ++r) {
    insmos::PointsXYZI copy = points;
    const auto t0 = std::chrono::steady_clock::now();
    moved = insmos::deskew(copy, times, motion).moved;
    ms.push_back(std::chrono::duration<double, std::milli>(std::chrono::steady_clock::now() - t0).count());
  }
  std::sort(ms.begin(), ms.end());
  std::printf("bench_deskew: %ld points (%zu moved): fastest %.2f ms, median %.2f ms over %d reps\n",
              static_cast<long>(points.rows()), moved, ms.front(), ms[ms.size() / 2], reps);
  std::printf("load average before: %s; after: %s\ncommand: %s\n", load_before.c_str(), insmos::tools::load_average().c_str(),
              command.c_str());
  return 0;
}
