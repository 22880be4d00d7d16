"""The window graph: keyframes, window, odometry calibration and gyro bias in one GTSAM graph."""
