"""Where frames come from and setpoints go: the drone and camera interfaces and their real backends (MAVLink, RealSense)."""
