// The input intensities in the model's range (mirrors training/insmos_train/intensity.py). ROS-free.
//
// The model was trained on intensities in [0, 1] (KITTI's remission, the simulator). Drivers send
// other ranges — Velodyne's 0–255, 16-bit 0–65535 — which break the labels (on the real KITTI
// scans, 0–255 values gave ~2,400 false moving points a scan instead of ~300). IntensityRange
// decides once, on the first scan with finite intensities, which range the sensor uses: the
// smallest of 1, 255 and 65535 that holds the scan's 99th-percentile value (so a few hostile
// outliers do not decide it). From then on every intensity is divided by it and clamped into
// [0, 1]; non-finite values stay as they are (those points are invalid anyway).
#pragma once

#include <optional>

#include "insmos/types.hpp"

namespace insmos {

struct IntensityConfig {
  bool auto_range = true;  // false: divisor 1 (values as given, clamped into [0, 1])
};

/// The divisor for a scan whose 99th-percentile finite intensity is `p99`.
float intensity_divisor_for(float p99);
/// The k-th smallest finite intensity, k = floor(0.99 (n − 1)); nullopt without finite values.
std::optional<float> intensity_p99(const PointsXYZI& points);

class IntensityRange {
 public:
  explicit IntensityRange(IntensityConfig config = {});

  /// Brings column 3 into [0, 1] in place. Returns true on the scan that decided the divisor.
  bool normalise(PointsXYZI& points);
  /// The divisor in use, once decided.
  std::optional<float> divisor() const { return divisor_; }

 private:
  IntensityConfig config_;
  std::optional<float> divisor_;
};

}  // namespace insmos
