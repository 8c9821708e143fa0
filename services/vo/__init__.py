"""Frame-to-frame visual odometry and the looming speed cue (publishes `vo`, `looming`)."""
