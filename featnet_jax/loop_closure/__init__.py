"""Loop closure for Lidar odometry: pose graph optimisation (GTSAM), trajectory metrics (evo)."""
