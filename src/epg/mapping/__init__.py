"""The 5-D (x, y, z, pitch, yaw) grid and the streaming EPG builder."""
