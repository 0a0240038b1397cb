"""DVLO: deep visual-LiDAR odometry with local-to-global feature fusion (ECCV 2024), in pure PyTorch."""

__version__ = "0.1.0"


def __getattr__(name: str):
    # Lazy: `import dvlo` (and so the CLI) stays free of torch; `from dvlo import Odometry` loads it on demand.
    if name == "Odometry":
        from dvlo.odometry import Odometry

        return Odometry
    raise AttributeError(f"module 'dvlo' has no attribute {name!r}")
