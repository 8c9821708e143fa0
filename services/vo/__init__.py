"""Frame-to-frame visual odometry and looming service (publishes `vo`, `looming`); lands with issue #5."""
