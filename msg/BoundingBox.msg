# BoundingBox represents a oriented bounding box.
# Field for field the same definition as jsk_recognition_msgs/BoundingBox
# (md5sum f4b35de043f6031fe29bcfe43eeb9dca); do not change it.
Header header
geometry_msgs/Pose pose
geometry_msgs/Vector3 dimensions  # size of bounding box (x, y, z)
# You can use this field to hold value such as likelihood
float32 value
uint32 label
