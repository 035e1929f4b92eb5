#include "box_outputs.hpp"

#include <array>
#include <cmath>
#include <cstdio>
#include <utility>

#include <geometry_msgs/Point.h>
#include <geometry_msgs/Pose.h>

namespace insmos::ros1 {
namespace {

geometry_msgs::Pose box_pose(const Box& box) {
  geometry_msgs::Pose pose;
  pose.position.x = box.center.x();
  pose.position.y = box.center.y();
  pose.position.z = box.center.z();
  pose.orientation.z = std::sin(box.yaw / 2);  // rotation about z by yaw
  pose.orientation.w = std::cos(box.yaw / 2);
  return pose;
}

bool selected(const Box& box, BoxSelection selection) {
  switch (selection) {
    case BoxSelection::kMoving: return box.moving;
    case BoxSelection::kStatic: return !box.moving;
    default: return true;
  }
}

std::string class_label(const std::vector<std::string>& class_names, ObjectClass cls) {
  const auto index = static_cast<std::size_t>(cls);
  return index < class_names.size() ? class_names[index] : class_name(cls);
}

std_msgs::ColorRGBA rgb(float r, float g, float b) {
  std_msgs::ColorRGBA color;
  color.r = r;
  color.g = g;
  color.b = b;
  color.a = 1.0f;
  return color;
}

// The static points' colour of config/insmos.rviz (Min Color 170; 170; 170).
constexpr float kStaticPointGrey = 170.0f / 255.0f;

visualization_msgs::Marker text_marker(const std_msgs::Header& header, const std::string& ns, int id,
                                       const std::string& text, const std_msgs::ColorRGBA& color, double height) {
  visualization_msgs::Marker marker;
  marker.header = header;
  marker.ns = ns;
  marker.id = id;
  marker.type = visualization_msgs::Marker::TEXT_VIEW_FACING;
  marker.action = visualization_msgs::Marker::ADD;
  marker.pose.orientation.w = 1.0;
  marker.scale.z = height;  // rviz reads only scale.z of a text: its height (m)
  marker.color = color;
  marker.text = text;
  return marker;
}

// The 12 edges of the box as 24 line-list points in the box's own frame (marker pose).
std::vector<geometry_msgs::Point> outline(const Box& box) {
  const double hl = box.size.x() / 2, hw = box.size.y() / 2, hh = box.size.z() / 2;
  std::array<geometry_msgs::Point, 8> corner;
  for (int k = 0; k < 8; ++k) {
    corner[k].x = (k & 1) ? hl : -hl;
    corner[k].y = (k & 2) ? hw : -hw;
    corner[k].z = (k & 4) ? hh : -hh;
  }
  std::vector<geometry_msgs::Point> points;
  for (int a = 0; a < 8; ++a) {
    for (int bit : {1, 2, 4}) {
      if (!(a & bit)) {  // each edge once: from the corner with the bit clear
        points.push_back(corner[a]);
        points.push_back(corner[a | bit]);
      }
    }
  }
  return points;
}

// The legend: a column of texts behind and left of the sensor (the default view looks along +x
// from behind it, so +y is the screen's left), far enough out not to hide the near boxes.
void add_legend(visualization_msgs::MarkerArray& array, const std_msgs::Header& header, double height) {
  const std::pair<const char*, std_msgs::ColorRGBA> lines[kLegendLines] = {
      {"moving: points and boxes", state_color(true)},
      {"static boxes", state_color(false)},
      {"static points", rgb(kStaticPointGrey, kStaticPointGrey, kStaticPointGrey)},
      {"label: class number state score", rgb(1, 1, 1)},
      {"Car", class_color(ObjectClass::kCar)},
      {"Pedestrian", class_color(ObjectClass::kPedestrian)},
      {"Cyclist", class_color(ObjectClass::kCyclist)}};
  for (int k = 0; k < kLegendLines; ++k) {
    visualization_msgs::Marker line = text_marker(header, "legend", k, lines[k].first, lines[k].second, height);
    line.pose.position.x = -8.0;
    line.pose.position.y = 12.0;
    line.pose.position.z = (kLegendLines - k) * 1.5 * height;  // first line on top
    array.markers.push_back(line);
  }
}

}  // namespace

double marker_text_height(double view_distance) {
  return kTextPixels * 2.0 * view_distance * std::tan(kViewFieldOfView / 2) / kViewPixels;
}

std_msgs::ColorRGBA state_color(bool moving) {
  return moving ? rgb(1, 0, 0) : rgb(0, 1, 1);  // moving red, static cyan
}

std_msgs::ColorRGBA class_color(ObjectClass cls) {
  switch (cls) {
    case ObjectClass::kCar: return rgb(1.0f, 0.85f, 0.2f);
    case ObjectClass::kPedestrian: return rgb(0.4f, 1.0f, 0.4f);
    case ObjectClass::kCyclist: return rgb(1.0f, 0.45f, 1.0f);
  }
  return rgb(1, 1, 1);
}

BoundingBoxArrayMsg boxes_message(const std_msgs::Header& header, const std::vector<Box>& boxes,
                                  BoxSelection selection) {
  BoundingBoxArrayMsg array;
  array.header = header;
  for (const Box& box : boxes) {
    if (!selected(box, selection)) continue;
    BoundingBoxMsg msg;
    msg.header = header;
    msg.pose = box_pose(box);
    msg.dimensions.x = box.size.x();
    msg.dimensions.y = box.size.y();
    msg.dimensions.z = box.size.z();
    msg.value = static_cast<float>(box.score);
    msg.label = static_cast<std::uint32_t>(box.cls);
    array.boxes.push_back(msg);
  }
  return array;
}

visualization_msgs::MarkerArray box_markers(const std_msgs::Header& header, const std::vector<Box>& boxes,
                                            const std::vector<std::string>& class_names, double view_distance) {
  const double text_height = marker_text_height(view_distance);
  visualization_msgs::MarkerArray array;
  visualization_msgs::Marker clear;
  clear.header = header;
  clear.action = visualization_msgs::Marker::DELETEALL;
  array.markers.push_back(clear);

  for (std::size_t k = 0; k < boxes.size(); ++k) {
    const Box& box = boxes[k];
    visualization_msgs::Marker lines;
    lines.header = header;
    lines.ns = "boxes";
    lines.id = static_cast<int>(k);
    lines.type = visualization_msgs::Marker::LINE_LIST;
    lines.action = visualization_msgs::Marker::ADD;
    lines.pose = box_pose(box);
    lines.scale.x = 0.05;  // line width (m)
    lines.color = state_color(box.moving);
    lines.points = outline(box);
    array.markers.push_back(lines);

    char caption[96];
    std::snprintf(caption, sizeof caption, "%s %zu %s %.2f", class_label(class_names, box.cls).c_str(), k + 1,
                  box.moving ? "moving" : "static", box.score);
    visualization_msgs::Marker text =
        text_marker(header, "labels", static_cast<int>(k), caption, class_color(box.cls), text_height);
    text.pose.position = lines.pose.position;
    text.pose.position.z += box.size.z() / 2 + 0.6 * text_height;  // the text's centre, clear of the box
    array.markers.push_back(text);
  }
  add_legend(array, header, text_height);
  return array;
}

}  // namespace insmos::ros1
