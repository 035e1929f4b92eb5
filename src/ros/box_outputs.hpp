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

/// A DELETEALL first (stale boxes vanish), then for box k (id k) an outline (LINE_LIST, ns
/// "boxes") and a text "<class> <k+1> <moving|static> <score>" above it (ns "labels"); k + 1 is
/// the `instance` value of its points in ~labeled_points. Moving red, static cyan.
visualization_msgs::MarkerArray box_markers(const std_msgs::Header& header, const std::vector<Box>& boxes,
                                            const std::vector<std::string>& class_names);

}  // namespace insmos::ros1
