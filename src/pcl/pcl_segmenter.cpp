#include "insmos/pcl/pcl_segmenter.hpp"

namespace insmos {

PclBox to_pcl_box(const Box& box) {
  PclBox b;
  b.cls = box.cls;
  b.score = static_cast<float>(box.score);
  b.moving = box.moving;
  b.position = box.center.cast<float>();
  b.rotation = Eigen::Quaternionf(Eigen::AngleAxisf(static_cast<float>(box.yaw), Eigen::Vector3f::UnitZ()));
  b.dimensions = box.size.cast<float>();
  return b;
}

pcl::PointCloud<pcl::PointXYZ> PclBox::corners() const {
  pcl::PointCloud<pcl::PointXYZ> out;
  const Eigen::Vector3f h = dimensions / 2;
  const float xs[4] = {h.x(), -h.x(), -h.x(), h.x()}, ys[4] = {h.y(), h.y(), -h.y(), -h.y()};
  for (float z : {-h.z(), h.z()}) {
    for (int k = 0; k < 4; ++k) {
      const Eigen::Vector3f p = position + rotation * Eigen::Vector3f(xs[k], ys[k], z);
      out.push_back(pcl::PointXYZ(p.x(), p.y(), p.z()));
    }
  }
  return out;
}

}  // namespace insmos
