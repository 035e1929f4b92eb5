"""Data: SemanticKITTI readers, the LiDAR simulator, boxes, windows."""
