// IntensityRange (include/insmos/intensity.hpp), as training/insmos_train/intensity.py.
#include "insmos/intensity.hpp"

#include <algorithm>
#include <cmath>
#include <vector>

namespace insmos {

namespace {
constexpr float kRanges[] = {1.0f, 255.0f, 65535.0f};
}  // namespace

float intensity_divisor_for(float p99) {
  for (float r : kRanges)
    if (p99 <= r) return r;
  return kRanges[std::size(kRanges) - 1];
}

std::optional<float> intensity_p99(const PointsXYZI& points) {
  std::vector<float> v;
  v.reserve(static_cast<size_t>(points.rows()));
  for (Eigen::Index i = 0; i < points.rows(); ++i)
    if (std::isfinite(points(i, 3))) v.push_back(points(i, 3));
  if (v.empty()) return std::nullopt;
  const size_t k = static_cast<size_t>(std::floor(0.99 * static_cast<double>(v.size() - 1)));
  std::nth_element(v.begin(), v.begin() + static_cast<std::ptrdiff_t>(k), v.end());
  return v[k];
}

IntensityRange::IntensityRange(IntensityConfig config) : config_(config) {
  if (!config_.auto_range) divisor_ = 1.0f;
}

bool IntensityRange::normalise(PointsXYZI& points) {
  bool decided = false;
  if (!divisor_) {
    const std::optional<float> p99 = intensity_p99(points);
    if (!p99) return false;
    divisor_ = intensity_divisor_for(*p99);
    decided = true;
  }
  const float d = *divisor_;
  for (Eigen::Index i = 0; i < points.rows(); ++i) {
    float& v = points(i, 3);
    if (std::isfinite(v)) v = std::clamp(v / d, 0.0f, 1.0f);
  }
  return decided;
}

}  // namespace insmos
