"""DVLO: deep visual-LiDAR odometry with local-to-global feature fusion (ECCV 2024), in pure PyTorch."""

__version__ = "0.1.0"
