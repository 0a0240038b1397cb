"""Yaw gain by turn rate: does an odometry under-turn only in sharp turns (a saturation) or in every turn?

    .venv/bin/python scripts/yaw_gain.py GT.txt EST.txt [EST2.txt ...]

GT and EST are KITTI pose files (cam0). For each bin of the true per-frame yaw (the rotation-vector component about
camera 0's y axis, |°| per frame) it prints the number of frame pairs, the gain Σ est·true / Σ true² (the share of
the true turn the estimate recovers: 1 is right, below 1 under-turns; through the origin, because a bin of |yaw|
holds turns of one size and either sign; "-" where the bin's true yaw has an RMS under 0.05°/frame) and the mean
absolute yaw error in °/frame.
"""

from __future__ import annotations

import argparse
import sys

import numpy as np

from dvlo.errors import DvloInputError
from dvlo.metrics.trajectory import relative_motions, rotation_vectors
from dvlo.trajectory import read_kitti_poses

BINS = (0.0, 0.25, 0.5, 1.0, 2.0, 5.0, 180.0)  # |yaw| °/frame
MIN_RMS = 0.05  # °/frame


def yaw_per_frame(poses: np.ndarray) -> np.ndarray:
    """[n, 4, 4] cam0 poses -> [n-1] yaw of each frame-to-frame motion, degrees."""
    return np.degrees(rotation_vectors(relative_motions(poses)[:, :3, :3]))[:, 1]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("gt")
    ap.add_argument("est", nargs="+")
    args = ap.parse_args()
    try:  # a missing or malformed pose file, or one of another length: one line, exit 2
        true = yaw_per_frame(read_kitti_poses(args.gt))
        ests = [yaw_per_frame(read_kitti_poses(path)) for path in args.est]
        for path, est in zip(args.est, ests):
            if len(est) != len(true):
                raise DvloInputError(path, f"{len(est) + 1} poses, the ground truth has {len(true) + 1}")
    except DvloInputError as e:
        print(f"error: {e}", file=sys.stderr)
        sys.exit(2)
    print("| estimate | |yaw| °/frame | pairs | gain | mean |error| °/frame |")
    print("|---|---|---|---|---|")
    for path, est in zip(args.est, ests):
        for lo, hi in zip(BINS[:-1], BINS[1:]):
            m = (np.abs(true) >= lo) & (np.abs(true) < hi)
            if m.sum() < 2:
                continue
            # As rpe_axes' r_gain: no gain where the car barely turns (RMS under 0.05°/frame), it would fit noise.
            rms = float(np.sqrt((true[m] ** 2).mean()))
            gain = f"{(est[m] * true[m]).sum() / (true[m] ** 2).sum():.2f}" if rms >= MIN_RMS else "-"
            print(f"| {path} | {lo:g}-{hi:g} | {m.sum()} | {gain} | {np.abs(est[m] - true[m]).mean():.3f} |")


if __name__ == "__main__":
    main()
