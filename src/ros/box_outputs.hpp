// The core's boxes as jsk-style BoundingBoxArray messages and as rviz markers.
#pragma once

#include <string>
#include <vector>

#include <std_msgs/Header.h>
#include <visualization_msgs/MarkerArray.h>

#ifdef INSMOS_HAVE_JSK_MSGS
#include <jsk_recognition_msgs/BoundingBoxArray.h>
#else
#include <insmos/BoundingBoxArray.h>
#endif

#include "insmos/kitti_io.hpp"

namespace insmos::ros1 {

// jsk_recognition_msgs where it was found at build time; otherwise the package's own messages,
// which have the same definition and md5sum, so jsk's rviz plugin and subscribers accept them.
#ifdef INSMOS_HAVE_JSK_MSGS
using BoundingBoxMsg = jsk_recognition_msgs::BoundingBox;
using BoundingBoxArrayMsg = jsk_recognition_msgs::BoundingBoxArray;
#else
using BoundingBoxMsg = insmos::BoundingBox;
using BoundingBoxArrayMsg = insmos::BoundingBoxArray;
#endif

enum class BoxSelection { kAll, kMoving, kStatic };

/// Every box (of the selection) with its own header = `header` (the cloud's), label = class id,
/// value = score, pose = centre + yaw about z, dimensions = l, w, h.
BoundingBoxArrayMsg boxes_message(const std_msgs::Header& header, const std::vector<Box>& boxes,
                                  BoxSelection selection);

/// rviz's view the marker text is sized for: a camera `view_distance` (m) from the sensor (the
/// Orbit view's Distance in config/insmos.rviz), rviz's vertical field of view (Field of View,
/// 0.785398 rad) over a render panel about kViewPixels high (the config's 900-pixel window less
/// its tool and status bars). Text kTextPixels high there is readable at a glance; the 0.5 m text
/// of before was 8 pixels at the default view of 60 m.
constexpr double kViewFieldOfView = 0.785398;  // rad
constexpr double kViewPixels = 800.0;
constexpr double kTextPixels = 18.0;

/// Text height (m; rviz's scale.z) that is kTextPixels high on screen `view_distance` away.
double marker_text_height(double view_distance);

/// Colours: box outlines and points by state (moving red, as the moving points of
/// config/insmos.rviz; static cyan); the label text by class (Car yellow, Pedestrian green,
/// Cyclist magenta; others white).
std_msgs::ColorRGBA state_color(bool moving);
std_msgs::ColorRGBA class_color(ObjectClass cls);

/// The legend's lines (ns "legend", ids 0 ..): what the colours mean, stacked above a point
/// behind and left of the sensor in its frame (the default view looks along +x from behind).
constexpr int kLegendLines = 7;

/// A DELETEALL first (stale boxes vanish), then for box k (id k) an outline (LINE_LIST, ns
/// "boxes", coloured by state) and a text "<class> <k+1> <moving|static> <score>" above it (ns
/// "labels", coloured by class, marker_text_height(view_distance) high); k + 1 is the `instance`
/// value of its points in ~labeled_points. Then the kLegendLines legend texts (ns "legend").
visualization_msgs::MarkerArray box_markers(const std_msgs::Header& header, const std::vector<Box>& boxes,
                                            const std::vector<std::string>& class_names, double view_distance);

}  // namespace insmos::ros1
