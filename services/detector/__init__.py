"""The YOLOv8 lumen detector and SORT tracker service (publishes `lumens`)."""
