<library path="lib/libinsmos_nodelet">
  <class name="insmos/InsMOSNodelet" type="insmos::ros1::InsMOSNodelet" base_class_type="nodelet::Nodelet">
    <description>
      InsMOS moving-object segmentation and detection: subscribes to a PointCloud2 and tf,
      publishes moving/static/labeled clouds, bounding boxes and markers.
    </description>
  </class>
</library>
