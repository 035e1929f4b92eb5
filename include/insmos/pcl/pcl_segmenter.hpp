// insmos on PCL clouds: run the Segmenter on a pcl::PointCloud<PointT> of any point type with x,
// y, z (and intensity, where PointT has one; else 0), and get the labels, the moving and static
// points as clouds of the same type, and the boxes as oriented boxes in PCL's convention.
//
// Its own target, insmos_pcl (built where PCL is installed, `libpcl-dev`); the core stays PCL-free.
// The nodelet does not use it: it reads any PointCloud2 layout directly (src/ros/cloud_conversion).
//
//   insmos::Segmenter segmenter({"models/default.json"});
//   const auto r = insmos::segment_cloud(segmenter, cloud, pose, stamp);  // pose: sensor in odom
//   r.moving->size(); r.boxes[0].position; r.labels[i];
#pragma once

#include <cstdint>
#include <vector>

#include <Eigen/Geometry>
#include <pcl/PointIndices.h>
#include <pcl/point_cloud.h>
#include <pcl/point_types.h>

#include "insmos/segmenter.hpp"

namespace insmos {

/// A detected box as PCL draws oriented boxes (pcl::visualization::PCLVisualizer::addCube(position,
/// rotation, dimensions.x(), dimensions.y(), dimensions.z())): centre, rotation about z by the
/// heading, and the sizes along the box's own x (length), y (width), z (height). Sensor frame.
struct PclBox {
  ObjectClass cls = ObjectClass::kCar;
  float score = 0.0f;
  bool moving = false;
  Eigen::Vector3f position = Eigen::Vector3f::Zero();
  Eigen::Quaternionf rotation = Eigen::Quaternionf::Identity();
  Eigen::Vector3f dimensions = Eigen::Vector3f::Zero();  // l, w, h
  /// The 8 corners (bottom four counter-clockwise from (+l/2, +w/2), then the top four).
  pcl::PointCloud<pcl::PointXYZ> corners() const;
};

PclBox to_pcl_box(const Box& box);

template <typename PointT>
struct PclSegmentation {
  std::vector<std::uint8_t> labels;                 // per input point: 1 = moving
  pcl::PointIndices moving_indices, static_indices;  // into the input cloud
  typename pcl::PointCloud<PointT>::Ptr moving, static_points;  // the input points by label, its header
  std::vector<PclBox> boxes;
  SegmentationResult result;                         // everything else (probability, instance, timings)
};

/// The cloud as the core's points: x, y, z, and intensity · intensity_scale where PointT has an
/// intensity field (0 otherwise). NaN points stay (the core answers them static).
template <typename PointT>
PointsXYZI to_points(const pcl::PointCloud<PointT>& cloud, float intensity_scale = 1.0f) {
  static_assert(pcl::traits::has_xyz_v<PointT>, "insmos::to_points needs a point type with x, y, z");
  PointsXYZI points(static_cast<Eigen::Index>(cloud.size()), 4);
  for (std::size_t i = 0; i < cloud.size(); ++i) {
    const PointT& p = cloud[i];
    float intensity = 0.0f;
    if constexpr (pcl::traits::has_intensity_v<PointT>) intensity = p.intensity * intensity_scale;
    points.row(static_cast<Eigen::Index>(i)) << p.x, p.y, p.z, intensity;
  }
  return points;
}

/// One scan through `segmenter` (Segmenter::process: pose = the sensor in a fixed odometry frame,
/// stamp in seconds, increasing); every point of `cloud` is answered.
template <typename PointT>
PclSegmentation<PointT> segment_cloud(Segmenter& segmenter, const pcl::PointCloud<PointT>& cloud,
                                      const Eigen::Isometry3d& pose, double stamp, float intensity_scale = 1.0f) {
  PclSegmentation<PointT> out;
  out.result = segmenter.process(to_points(cloud, intensity_scale), pose, stamp);
  out.labels = out.result.moving;
  out.moving.reset(new pcl::PointCloud<PointT>);
  out.static_points.reset(new pcl::PointCloud<PointT>);
  out.moving->header = out.static_points->header = out.moving_indices.header = out.static_indices.header =
      cloud.header;
  for (std::size_t i = 0; i < cloud.size(); ++i) {
    const bool moving = out.labels[i] != 0;
    (moving ? out.moving_indices : out.static_indices).indices.push_back(static_cast<int>(i));
    (moving ? out.moving : out.static_points)->push_back(cloud[i]);
  }
  out.boxes.reserve(out.result.boxes.size());
  for (const Box& b : out.result.boxes) out.boxes.push_back(to_pcl_box(b));
  return out;
}

/// The same with the stamp of the cloud's header (PCL keeps microseconds).
template <typename PointT>
PclSegmentation<PointT> segment_cloud(Segmenter& segmenter, const pcl::PointCloud<PointT>& cloud,
                                      const Eigen::Isometry3d& pose, float intensity_scale = 1.0f) {
  return segment_cloud(segmenter, cloud, pose, static_cast<double>(cloud.header.stamp) * 1e-6, intensity_scale);
}

}  // namespace insmos
