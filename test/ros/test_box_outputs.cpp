#include "box_outputs.hpp"

#include <cmath>

#include <gtest/gtest.h>
#include <ros/message_traits.h>

namespace insmos::ros1 {
namespace {

std_msgs::Header cloud_header() {
  std_msgs::Header header;
  header.frame_id = "velodyne";
  header.stamp.fromSec(3.25);
  return header;
}

std::vector<Box> two_boxes() {
  Box car;
  car.cls = ObjectClass::kCar;
  car.score = 0.8;
  car.moving = true;
  car.center = {10, -2, -0.5};
  car.size = {4.2, 1.8, 1.5};
  car.yaw = M_PI / 2;
  Box walker;
  walker.cls = ObjectClass::kPedestrian;
  walker.score = 0.4;
  walker.center = {3, 4, -0.9};
  walker.size = {0.6, 0.6, 1.7};
  return {car, walker};
}

TEST(BoxOutputs, JskMd5sums) {
  // The package's messages must stay interchangeable with jsk_recognition_msgs.
  EXPECT_STREQ(ros::message_traits::md5sum<BoundingBoxMsg>(), "f4b35de043f6031fe29bcfe43eeb9dca");
  EXPECT_STREQ(ros::message_traits::md5sum<BoundingBoxArrayMsg>(), "c8f4a8bb1acd18ce778d183912bb472d");
}

TEST(BoxOutputs, BoxesMessage) {
  const auto header = cloud_header();
  const auto all = boxes_message(header, two_boxes(), BoxSelection::kAll);
  ASSERT_EQ(all.boxes.size(), 2u);
  EXPECT_EQ(all.header.frame_id, "velodyne");
  const auto& car = all.boxes[0];
  EXPECT_EQ(car.header.frame_id, "velodyne");
  EXPECT_EQ(car.header.stamp, header.stamp);
  EXPECT_EQ(car.label, 0u);
  EXPECT_FLOAT_EQ(car.value, 0.8f);
  EXPECT_DOUBLE_EQ(car.pose.position.x, 10);
  EXPECT_DOUBLE_EQ(car.dimensions.x, 4.2);
  EXPECT_DOUBLE_EQ(car.dimensions.y, 1.8);
  EXPECT_DOUBLE_EQ(car.dimensions.z, 1.5);
  EXPECT_NEAR(car.pose.orientation.z, std::sqrt(0.5), 1e-12);  // yaw 90 degrees
  EXPECT_NEAR(car.pose.orientation.w, std::sqrt(0.5), 1e-12);
  EXPECT_EQ(all.boxes[1].label, 1u);

  const auto moving = boxes_message(header, two_boxes(), BoxSelection::kMoving);
  const auto still = boxes_message(header, two_boxes(), BoxSelection::kStatic);
  ASSERT_EQ(moving.boxes.size(), 1u);
  ASSERT_EQ(still.boxes.size(), 1u);
  EXPECT_EQ(moving.boxes[0].label, 0u);
  EXPECT_EQ(still.boxes[0].label, 1u);
}

TEST(BoxOutputs, MarkersStartWithDeleteAll) {
  const auto markers = box_markers(cloud_header(), two_boxes(), {"Car", "Pedestrian", "Cyclist"});
  ASSERT_EQ(markers.markers.size(), 1u + 2u * 2u);
  EXPECT_EQ(markers.markers[0].action, visualization_msgs::Marker::DELETEALL);
  const auto& outline = markers.markers[1];
  EXPECT_EQ(outline.type, visualization_msgs::Marker::LINE_LIST);
  EXPECT_EQ(outline.header.frame_id, "velodyne");
  EXPECT_EQ(outline.points.size(), 24u);  // 12 edges
  EXPECT_FLOAT_EQ(outline.color.r, 1.0f);  // moving: red
  for (const auto& p : outline.points) {
    EXPECT_NEAR(std::abs(p.x), 2.1, 1e-12);
    EXPECT_NEAR(std::abs(p.y), 0.9, 1e-12);
    EXPECT_NEAR(std::abs(p.z), 0.75, 1e-12);
  }
  const auto& caption = markers.markers[2];
  EXPECT_EQ(caption.type, visualization_msgs::Marker::TEXT_VIEW_FACING);
  EXPECT_EQ(caption.text, "Car 1 moving 0.80");
  const auto& walker = markers.markers[3];
  EXPECT_FLOAT_EQ(walker.color.r, 0.0f);  // static: cyan
  EXPECT_FLOAT_EQ(walker.color.g, 1.0f);
  EXPECT_FLOAT_EQ(walker.color.b, 1.0f);
  EXPECT_EQ(markers.markers[4].text, "Pedestrian 2 static 0.40");
  EXPECT_NE(markers.markers[1].id == markers.markers[3].id, true);

  // No boxes: only the DELETEALL, so the previous scan's markers vanish.
  EXPECT_EQ(box_markers(cloud_header(), {}, {}).markers.size(), 1u);
}

}  // namespace
}  // namespace insmos::ros1
