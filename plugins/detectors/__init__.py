"""Object detectors: a learned anchor-free detector and a classical OpenCV one (the ODM, issue 5)."""
