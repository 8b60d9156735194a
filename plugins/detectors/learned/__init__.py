"""The learned detector: an anchor-free YOLO-style network in plain torch (no torchvision)."""
