#include "box_outputs.hpp"
#include "params.hpp"  // NodeOptions

#include <cmath>
#include <fstream>
#include <map>
#include <string>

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
  const auto markers = box_markers(cloud_header(), two_boxes(), {"Car", "Pedestrian", "Cyclist"}, 60.0);
  ASSERT_EQ(markers.markers.size(), 1u + 2u * 2u + kLegendLines);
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

  // No boxes: the DELETEALL, so the previous scan's markers vanish, and the legend.
  const auto none = box_markers(cloud_header(), {}, {}, 60.0);
  ASSERT_EQ(none.markers.size(), 1u + kLegendLines);
  EXPECT_EQ(none.markers[0].action, visualization_msgs::Marker::DELETEALL);
  EXPECT_EQ(none.markers[1].ns, "legend");
}

// The value of "  KEY: VALUE" in the first block of config/insmos.rviz under "Current:" (the view).
double rviz_view_value(const std::string& key) {
  std::ifstream in(std::string(INSMOS_SOURCE_DIR) + "/config/insmos.rviz");
  EXPECT_TRUE(in.good()) << "config/insmos.rviz not found under " << INSMOS_SOURCE_DIR;
  std::string line;
  bool in_view = false;
  while (std::getline(in, line)) {
    if (line.find("Current:") != std::string::npos) in_view = true;
    const std::size_t at = line.find(key + ": ");
    if (in_view && at != std::string::npos && line.find_first_not_of(' ') == at)
      return std::stod(line.substr(at + key.size() + 2));
  }
  ADD_FAILURE() << key << " not in the view of config/insmos.rviz";
  return NAN;
}

TEST(BoxOutputs, TextIsReadableAtTheDefaultRvizView) {
  // The node's default view distance is the rviz config's, whose field of view the text is sized
  // for; at that view a label is kTextPixels high, 18 px; the 0.5 m labels of before were 8.
  const double distance = rviz_view_value("Distance"), fov = rviz_view_value("Field of View");
  EXPECT_DOUBLE_EQ(NodeOptions{}.marker_view_distance, distance);
  EXPECT_NEAR(fov, kViewFieldOfView, 1e-6);
  const auto markers = box_markers(cloud_header(), two_boxes(), {"Car", "Pedestrian", "Cyclist"}, distance);
  for (const auto& m : markers.markers) {
    if (m.type != visualization_msgs::Marker::TEXT_VIEW_FACING) continue;
    const double pixels = m.scale.z / (2 * distance * std::tan(fov / 2)) * kViewPixels;
    EXPECT_GE(pixels, 14.0) << m.ns << " " << m.text;
    EXPECT_LE(pixels, 30.0) << m.ns << " " << m.text;
  }
  // Relative to the view: twice as far, twice as high.
  EXPECT_DOUBLE_EQ(marker_text_height(2 * distance), 2 * marker_text_height(distance));
  // A label sits above its box, clear of it.
  const auto& caption = markers.markers[2];
  EXPECT_GT(caption.pose.position.z - caption.scale.z / 2, -0.5 + 1.5 / 2);
}

TEST(BoxOutputs, LabelsAreColouredByClassAndTheLegendSaysWhat) {
  const auto markers = box_markers(cloud_header(), two_boxes(), {"Car", "Pedestrian", "Cyclist"}, 60.0);
  const auto same = [](const std_msgs::ColorRGBA& a, const std_msgs::ColorRGBA& b) {
    return a.r == b.r && a.g == b.g && a.b == b.b && a.a == b.a;
  };
  EXPECT_TRUE(same(markers.markers[2].color, class_color(ObjectClass::kCar)));
  EXPECT_TRUE(same(markers.markers[4].color, class_color(ObjectClass::kPedestrian)));
  EXPECT_FALSE(same(class_color(ObjectClass::kCar), class_color(ObjectClass::kCyclist)));
  std::vector<const visualization_msgs::Marker*> legend;
  for (const auto& m : markers.markers)
    if (m.ns == "legend") legend.push_back(&m);
  ASSERT_EQ(legend.size(), static_cast<std::size_t>(kLegendLines));
  std::map<std::string, std_msgs::ColorRGBA> colour_of;
  for (std::size_t k = 0; k < legend.size(); ++k) {
    const auto& line = *legend[k];
    EXPECT_EQ(line.id, static_cast<int>(k));
    EXPECT_EQ(line.type, visualization_msgs::Marker::TEXT_VIEW_FACING);
    EXPECT_EQ(line.header.frame_id, "velodyne");  // anchored to the sensor: it follows the ego
    EXPECT_EQ(line.action, visualization_msgs::Marker::ADD);
    EXPECT_LT(std::hypot(line.pose.position.x, line.pose.position.y), 20.0);  // near the ego
    if (k > 0) {
      EXPECT_LT(line.pose.position.z, legend[k - 1]->pose.position.z);  // top to bottom
    }
    colour_of[line.text] = line.color;
  }
  ASSERT_TRUE(colour_of.count("moving: points and boxes"));
  EXPECT_TRUE(same(colour_of["moving: points and boxes"], state_color(true)));
  EXPECT_TRUE(same(colour_of["static boxes"], state_color(false)));
  EXPECT_NEAR(colour_of["static points"].r, 170.0 / 255.0, 1e-6);  // insmos.rviz's Min Color
  for (ObjectClass cls : {ObjectClass::kCar, ObjectClass::kPedestrian, ObjectClass::kCyclist}) {
    ASSERT_TRUE(colour_of.count(class_name(cls))) << class_name(cls);
    EXPECT_TRUE(same(colour_of[class_name(cls)], class_color(cls))) << class_name(cls);
  }
}

}  // namespace
}  // namespace insmos::ros1
