"""The synthetic cell: rendered demos and RGB-D scenes with full ground truth (issue 3)."""
