"""A straight drive with a seeded, varying speed, as a KITTI poses file (cam0: z forward) for `dvlo simulate
--trajectory`: the simulator builds tunnels only along straight replayed paths, and its own tunnel drives keep one
cruise speed per stretch, so a network can learn a tunnel's speed instead of measuring the motion.

    python scripts/straight_trajectory.py OUT.txt --frames 150 --seed 1 [--min 0.3 --max 2.0 --accel 3.0]

Every 20-40 frames a new target speed is drawn uniformly in [min, max] m/frame, and the speed moves towards it
with at most `accel` m/s² (10 Hz).
"""

from __future__ import annotations

import argparse

import numpy as np


def speed_profile(frames: int, seed: int, lo: float, hi: float, accel: float) -> np.ndarray:
    """Per-frame step length (m) of `frames − 1` steps."""
    rng = np.random.default_rng(seed)
    dv = accel / 100.0  # m/frame per frame at 10 Hz: a·Δt², Δt = 0.1 s
    v, target, left, out = rng.uniform(lo, hi), rng.uniform(lo, hi), int(rng.integers(20, 41)), []
    for _ in range(frames - 1):
        if left == 0:
            target, left = rng.uniform(lo, hi), int(rng.integers(20, 41))
        v += float(np.clip(target - v, -dv, dv))
        out.append(v)
        left -= 1
    return np.asarray(out)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("out")
    ap.add_argument("--frames", type=int, default=150)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--min", type=float, default=0.3)
    ap.add_argument("--max", type=float, default=2.0)
    ap.add_argument("--accel", type=float, default=3.0)
    a = ap.parse_args()
    z = np.r_[0.0, np.cumsum(speed_profile(a.frames, a.seed, a.min, a.max, a.accel))]
    poses = np.zeros((a.frames, 12))
    poses[:, [0, 5, 10]] = 1.0  # identity rotation
    poses[:, 11] = z  # cam0 z is forward
    np.savetxt(a.out, poses, fmt="%.6e")


if __name__ == "__main__":
    main()
