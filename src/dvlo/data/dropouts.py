"""Dropped LiDAR frames: scans with (almost) no returns, which a real drive has now and then (a driver hiccup, a
lost packet burst, a scanner still spinning up).

Odometry on such a scan is meaningless: there is nothing to register, and the network returns a pose that jumps.
`dvlo inspect` lists them. The streaming odometries skip them (`DroppedScanGuard`), and `dvlo odometry` warns,
naming the frame (or stops with `--strict`).

A scan is dropped when it has fewer than `MIN_POINTS` returns, or fewer than `MIN_SHARE` of the median of the last
`WINDOW` good scans: the rule holds for any scanner, from a 16-beam puck (~28k points) to an HDL-64E (~120k).
A return is a point off the origin (drivers write dropped returns as zeros).
"""

from __future__ import annotations

from collections import deque

import numpy as np

MIN_POINTS = 100  # no scanner in use gives a usable scan with fewer
MIN_SHARE = 0.1  # a tenth of the recent scans: far below a scene change (a tunnel, an open field), far above a drop
WINDOW = 10


def returns(scan: np.ndarray) -> int:
    """Points of `scan` `[N, ≥3]` that are off the origin."""
    return int(np.count_nonzero(np.any(np.asarray(scan)[:, :3] != 0, axis=1)))


class DropoutDetector:
    """Call once per frame, in order, with its number of returns; True means the frame is dropped."""

    def __init__(self) -> None:
        self._recent: deque[int] = deque(maxlen=WINDOW)  # returns of the last good frames

    def __call__(self, n_returns: int) -> bool:
        dropped = n_returns < MIN_POINTS or (
            bool(self._recent) and n_returns < MIN_SHARE * float(np.median(self._recent))
        )
        if not dropped:
            self._recent.append(n_returns)
        return dropped


class DroppedScanGuard:
    """The dropped-scan rule of a streaming odometry (`dvlo.Odometry`, `KissIcpOdometry`), in one place.

    A dropped scan is not registered: its pose continues the trajectory by its last frame-to-frame motion, its index
    goes to `frames`, and the odometry registers the next scan against its last good one.
    """

    def __init__(self) -> None:
        self._detect = DropoutDetector()
        self.frames: list[int] = []  # indices of the dropped frames

    def pose_if_dropped(self, scan: np.ndarray, poses: list[np.ndarray]) -> np.ndarray | None:
        """`poses`: the odometry's poses so far (4×4, in frame 0), one a frame. None for a good scan (register it);
        for a dropped one, its pose."""
        if not self._detect(returns(scan)):
            return None
        self.frames.append(len(poses))
        if not poses:
            return np.eye(4)
        motion = np.linalg.inv(poses[-2]) @ poses[-1] if len(poses) > 1 else np.eye(4)  # frame i−1 in frame i−2
        return poses[-1] @ motion


def dropped_frames(n_returns: list[int]) -> list[int]:
    """Indices of the dropped frames of a whole sequence, given each frame's returns in order."""
    detect = DropoutDetector()
    return [i for i, n in enumerate(n_returns) if detect(n)]


def dropout_warning(frame: int, path, n_returns: int) -> str:
    return (f"warning: {path}: frame {frame}: a dropped scan ({n_returns} returns); its motion is the previous "
            "frame's (--strict stops instead)")
