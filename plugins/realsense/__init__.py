"""The RealSense D435 scene and demo source (issue 5); pyrealsense2 is an optional extra."""
