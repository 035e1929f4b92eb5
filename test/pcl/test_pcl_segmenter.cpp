// The PCL adapter: any point type with x, y, z (intensity where it has one), the same labels and
// boxes as Segmenter::process on the same points, clouds split by label, boxes in PCL's convention.
#include "insmos/pcl/pcl_segmenter.hpp"

#include <cmath>
#include <random>
#include <string>

#include <gtest/gtest.h>

namespace insmos {
namespace {

// A point type of a user's own, without intensity.
struct EIGEN_ALIGN16 MyPoint {
  PCL_ADD_POINT4D;
  float range;
  PCL_MAKE_ALIGNED_OPERATOR_NEW
};

}  // namespace
}  // namespace insmos

POINT_CLOUD_REGISTER_POINT_STRUCT(insmos::MyPoint, (float, x, x)(float, y, y)(float, z, z)(float, range, range))

namespace insmos {
namespace {

const std::string kModel = std::string(INSMOS_SOURCE_DIR) + "/models/default.json";

// Ground, a wall, and a car-sized cluster that moves 1 m a scan: a few thousand points.
pcl::PointCloud<pcl::PointXYZI> scene(int scan) {
  std::mt19937 rng(17u + static_cast<unsigned>(scan));
  std::uniform_real_distribution<float> u(0.0f, 1.0f);
  pcl::PointCloud<pcl::PointXYZI> cloud;
  auto add = [&](float x, float y, float z) {
    pcl::PointXYZI p;
    p.x = x, p.y = y, p.z = z, p.intensity = 0.3f * u(rng);
    cloud.push_back(p);
  };
  for (int i = 0; i < 3000; ++i) add(-30 + 60 * u(rng), -20 + 40 * u(rng), -1.7f + 0.02f * u(rng));
  for (int i = 0; i < 1000; ++i) add(-30 + 60 * u(rng), 8.0f + 0.1f * u(rng), -1.7f + 3 * u(rng));
  const float cx = 6.0f + 1.0f * static_cast<float>(scan);
  for (int i = 0; i < 800; ++i) add(cx - 2 + 4 * u(rng), 2 - 0.9f + 1.8f * u(rng), -1.7f + 1.5f * u(rng));
  pcl::PointXYZI nan_point;
  nan_point.x = nan_point.y = nan_point.z = std::nanf("");
  nan_point.intensity = 0;
  cloud.push_back(nan_point);
  cloud.header.frame_id = "velodyne";
  cloud.header.stamp = static_cast<std::uint64_t>(scan) * 100000;  // 0.1 s
  return cloud;
}

TEST(PclSegmenter, PointsOfAnyTypeWithAndWithoutIntensity) {
  pcl::PointCloud<pcl::PointXYZI> with;
  pcl::PointXYZI p;
  p.x = 1, p.y = 2, p.z = 3, p.intensity = 0.5f;
  with.push_back(p);
  PointsXYZI a = to_points(with, 2.0f);
  EXPECT_EQ(a.rows(), 1);
  EXPECT_FLOAT_EQ(a(0, 0), 1);
  EXPECT_FLOAT_EQ(a(0, 2), 3);
  EXPECT_FLOAT_EQ(a(0, 3), 1.0f);  // scaled
  pcl::PointCloud<pcl::PointXYZ> without;
  without.push_back(pcl::PointXYZ(4, 5, 6));
  EXPECT_FLOAT_EQ(to_points(without)(0, 3), 0.0f);
  pcl::PointCloud<MyPoint> mine;
  MyPoint m;
  m.x = 7, m.y = 8, m.z = 9, m.range = 12;
  mine.push_back(m);
  const PointsXYZI c = to_points(mine);
  EXPECT_FLOAT_EQ(c(0, 1), 8);
  EXPECT_FLOAT_EQ(c(0, 3), 0.0f);
}

TEST(PclSegmenter, BoxesInPclsConvention) {
  Box b;
  b.cls = ObjectClass::kCyclist;
  b.score = 0.75;
  b.moving = true;
  b.center = {10, -2, 0.5};
  b.size = {4, 2, 1.5};
  b.yaw = M_PI / 2;
  const PclBox p = to_pcl_box(b);
  EXPECT_EQ(p.cls, ObjectClass::kCyclist);
  EXPECT_FLOAT_EQ(p.score, 0.75f);
  EXPECT_TRUE(p.moving);
  EXPECT_FLOAT_EQ(p.dimensions.x(), 4);
  const Eigen::Vector3f heading = p.rotation * Eigen::Vector3f::UnitX();
  EXPECT_NEAR(heading.y(), 1.0f, 1e-6);
  const auto corners = p.corners();
  ASSERT_EQ(corners.size(), 8u);
  EXPECT_NEAR(corners[0].x, 10 - 1, 1e-5);  // (+l/2, +w/2) rotated by 90 degrees
  EXPECT_NEAR(corners[0].y, -2 + 2, 1e-5);
  EXPECT_NEAR(corners[0].z, -0.25, 1e-5);
  EXPECT_NEAR(corners[4].z, 1.25, 1e-5);
}

TEST(PclSegmenter, SameAnswersAsTheCoreAndCloudsSplitByLabel) {
  SegmenterConfig config;
  config.model_path = kModel;
  config.num_threads = 1;
  Segmenter direct(config), through_pcl(config);
  for (int scan = 0; scan < 3; ++scan) {
    const pcl::PointCloud<pcl::PointXYZI> cloud = scene(scan);
    Eigen::Isometry3d pose = Eigen::Isometry3d::Identity();
    pose.translation().x() = 0.5 * scan;
    const SegmentationResult expected = direct.process(to_points(cloud), pose, 0.1 * scan);
    const PclSegmentation<pcl::PointXYZI> r = segment_cloud(through_pcl, cloud, pose);  // the header's stamp
    EXPECT_EQ(r.labels, expected.moving) << scan;
    EXPECT_EQ(r.result.instance, expected.instance) << scan;
    ASSERT_EQ(r.boxes.size(), expected.boxes.size()) << scan;
    for (std::size_t k = 0; k < r.boxes.size(); ++k) {
      EXPECT_EQ(r.boxes[k].moving, expected.boxes[k].moving);
      EXPECT_FLOAT_EQ(r.boxes[k].position.x(), static_cast<float>(expected.boxes[k].center.x()));
    }
    ASSERT_EQ(r.moving->size() + r.static_points->size(), cloud.size());
    ASSERT_EQ(r.moving_indices.indices.size(), r.moving->size());
    for (std::size_t j = 0; j < r.moving->size(); ++j) {
      const int i = r.moving_indices.indices[j];
      EXPECT_EQ(r.labels[static_cast<std::size_t>(i)], 1);
      EXPECT_EQ((*r.moving)[j].x, cloud[static_cast<std::size_t>(i)].x);
    }
    for (int i : r.static_indices.indices) EXPECT_EQ(r.labels[static_cast<std::size_t>(i)], 0);
    EXPECT_EQ(r.moving->header.frame_id, "velodyne");
    EXPECT_EQ(r.result.invalid_points, 1u);  // the NaN point, answered static
  }
}

}  // namespace
}  // namespace insmos
