"""Pose conventions and geometric helpers (T_world_cam, OpenCV camera axes, metres)."""
