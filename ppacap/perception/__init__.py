"""Actor perception: detection, ground-plane localization, heading from keypoints, tracking (Sec. V-A)."""
