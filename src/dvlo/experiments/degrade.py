"""Sensor degradations for the robustness table (issue 6; no published table has it).

Each degradation is deterministic: the same frame always degrades the same way. They come in two forms:
- frame transforms (`Degradation.apply(i, n, scan, image)`) and a `DegradedSequence` view of a
  `KittiOdometrySequence`, so the benchmark degrades frames *before* `odometry.step` is timed;
- `DegradedOdometry`, a wrapper around any `.step(scan, image)` odometry, for streaming use.

Names (`parse_degradation`): "none", "camera-black", "camera-overexposed" (on a stretch of frames: the middle third
by default, or `camera-black@A-B` for frames A..B inclusive), "lidar-32" and "lidar-16" (every 2nd / 4th beam of a
64-beam scan kept, on every frame).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

from dvlo.errors import DvloInputError

DEGRADATIONS = ("none", "camera-black", "camera-overexposed", "lidar-32", "lidar-16")
BEAMS = 64  # the HDL-64E: rings are the rows of the 64-row cylindrical grid (spec architecture.md §1)


@dataclass(frozen=True)
class Degradation:
    """One degradation of the sensor stream."""

    name: str  # as given, e.g. "camera-black" or "camera-black@50-120"
    camera: Literal["black", "overexposed"] | None = None  # what happens to the image on the stretch
    stretch: tuple[int, int] | None = None  # frames A..B (inclusive) of the camera fault; None: middle third
    keep_every: int = 1  # LiDAR: keep rings r with r % keep_every == 0 (2 -> 32 beams, 4 -> 16 beams)
    overexpose_gain: float = 4.0  # over-exposure: out = clip(gain · in + bias), saturating most pixels
    overexpose_bias: float = 150.0

    def camera_frames(self, n: int) -> tuple[int, int]:
        """First and last (inclusive) frame of the camera fault in a sequence of n frames."""
        if self.stretch is not None:
            return self.stretch
        return n // 3, (2 * n) // 3 - 1

    def apply(self, i: int, n: int, scan: np.ndarray, image: np.ndarray | None):
        """Frame i of n -> (scan, image) as the degraded sensors deliver it."""
        return self.apply_scan(scan), self.apply_image(i, n, image)

    def apply_scan(self, scan: np.ndarray) -> np.ndarray:
        return thin_beams(scan, self.keep_every) if self.keep_every > 1 else scan

    def apply_image(self, i: int, n: int, image: np.ndarray | None) -> np.ndarray | None:
        if self.camera is None or image is None:
            return image
        a, b = self.camera_frames(n)
        if not a <= i <= b:
            return image
        if self.camera == "black":
            return black_image(image)
        return overexpose_image(image, self.overexpose_gain, self.overexpose_bias)


def parse_degradation(text: str) -> Degradation:
    """'camera-black', 'camera-overexposed@10-40', 'lidar-32', ... -> Degradation (DvloInputError otherwise)."""
    name = text.strip()
    base, _, rng = name.partition("@")
    if base not in DEGRADATIONS:
        raise DvloInputError(None, f"unknown degradation {base!r}: use one of {', '.join(DEGRADATIONS)}")
    stretch = None
    if rng:
        a, sep, b = rng.partition("-")
        if base not in ("camera-black", "camera-overexposed") or not (sep and a.isdigit() and b.isdigit()) \
                or int(a) > int(b):
            raise DvloInputError(None, f"bad degradation {name!r}: only camera faults take a stretch, as "
                                       "camera-black@A-B with A <= B")
        stretch = (int(a), int(b))
    if base == "camera-black":
        return Degradation(name, camera="black", stretch=stretch)
    if base == "camera-overexposed":
        return Degradation(name, camera="overexposed", stretch=stretch)
    if base == "lidar-32":
        return Degradation(name, keep_every=2)
    if base == "lidar-16":
        return Degradation(name, keep_every=4)
    return Degradation(name)


def black_image(image: np.ndarray) -> np.ndarray:
    """The camera delivers nothing (lens covered, dead sensor): every pixel 0."""
    return np.zeros_like(image)


def overexpose_image(image: np.ndarray, gain: float = 4.0, bias: float = 150.0) -> np.ndarray:
    """Blinding light (tunnel exit, low sun): a high gain and offset, clipped, so most pixels saturate at 255."""
    out = np.asarray(image, dtype=np.float32) * gain + bias
    return np.clip(out, 0.0, 255.0).astype(np.uint8)


def beam_rings(scan: np.ndarray) -> np.ndarray:
    """Ring (row of the 64-row cylindrical grid, 0 = top) of every point: [N, 3|4] -> [N] int64."""
    import torch

    from dvlo.geometry import CylindricalGrid, cylindrical_pixels

    xyz = torch.as_tensor(np.ascontiguousarray(np.asarray(scan)[:, :3], dtype=np.float32))  # [N, 3]
    v, _ = cylindrical_pixels(xyz, CylindricalGrid(height=BEAMS))
    return v.numpy()


def thin_beams(scan: np.ndarray, keep_every: int) -> np.ndarray:
    """A sparser LiDAR: keep the points of every `keep_every`-th ring (2: 32 beams, 4: 16 beams)."""
    if keep_every <= 1:
        return scan
    return scan[beam_rings(scan) % keep_every == 0]


class DegradedSequence:
    """A `KittiOdometrySequence` whose frames arrive degraded; has what `dvlo.pipeline.run_sequence` reads."""

    def __init__(self, seq, degradation: Degradation, frames: int | None = None):
        self.seq, self.degradation = seq, degradation
        self.n = len(seq) if frames is None else min(frames, len(seq))  # the stretch is placed within these
        self.name, self.calib, self.scan_paths, self.poses = seq.name, seq.calib, seq.scan_paths, seq.poses

    def __len__(self) -> int:
        return self.n

    def scan(self, i: int) -> np.ndarray:
        return self.degradation.apply_scan(self.seq.scan(i))

    def image(self, i: int) -> np.ndarray:
        return self.degradation.apply_image(i, self.n, self.seq.image(i))


class DegradedOdometry:
    """Wraps any odometry with `.step(scan, image)`: frame k of the stream (of `n` frames) is degraded first."""

    def __init__(self, odometry, degradation: Degradation, n: int):
        self.odometry, self.degradation, self.n, self.k = odometry, degradation, n, 0

    def step(self, scan: np.ndarray, image: np.ndarray | None = None) -> np.ndarray:
        scan, image = self.degradation.apply(self.k, self.n, scan, image)
        self.k += 1
        return self.odometry.step(scan, image)


__all__ = ["BEAMS", "DEGRADATIONS", "Degradation", "DegradedOdometry", "DegradedSequence", "beam_rings",
           "black_image", "overexpose_image", "parse_degradation", "thin_beams"]
