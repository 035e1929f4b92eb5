#include "box_outputs.hpp"

#include <array>
#include <cmath>
#include <cstdio>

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

std_msgs::ColorRGBA state_color(bool moving) {
  std_msgs::ColorRGBA color;
  color.r = moving ? 1.0f : 0.0f;  // moving red, static cyan
  color.g = moving ? 0.0f : 1.0f;
  color.b = moving ? 0.0f : 1.0f;
  color.a = 1.0f;
  return color;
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

}  // namespace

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
                                            const std::vector<std::string>& class_names) {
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

    visualization_msgs::Marker text = lines;
    text.ns = "labels";
    text.type = visualization_msgs::Marker::TEXT_VIEW_FACING;
    text.points.clear();
    text.pose.position.z += box.size.z() / 2 + 0.3;
    text.pose.orientation = geometry_msgs::Quaternion();
    text.pose.orientation.w = 1.0;
    text.scale.x = text.scale.y = 0.0;
    text.scale.z = 0.5;  // text height (m)
    char caption[96];
    std::snprintf(caption, sizeof caption, "%s %zu %s %.2f", class_label(class_names, box.cls).c_str(), k + 1,
                  box.moving ? "moving" : "static", box.score);
    text.text = caption;
    array.markers.push_back(text);
  }
  return array;
}

}  // namespace insmos::ros1
