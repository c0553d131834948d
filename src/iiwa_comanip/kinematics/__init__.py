"""Platform kinematics (Mecanum IK/FK, saturation, odometry)."""
