# BoundingBoxArray is a list of BoundingBox.
# Field for field the same definition as jsk_recognition_msgs/BoundingBoxArray
# (md5sum c8f4a8bb1acd18ce778d183912bb472d); do not change it.
Header header
BoundingBox[] boxes
