"""Benchmark of the simulator: speed (full resolution, 1 and 2 workers), peak memory, and how close simulated
scans come to real KITTI (points per scan, cylindrical-grid fill, share of points inside image_2).

    .venv/bin/python benchmarks/simulate.py [--frames 12] [--preset urban] [--with-flow]

Prints one table; the real-KITTI row uses the five frames of drive 0013 in data/kitti/raw-mini.
"""

from __future__ import annotations

import argparse
import os
import platform
import resource
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

REPO = Path(__file__).resolve().parents[1]
RAW_DATE = REPO / "data" / "kitti" / "raw-mini" / "2011_09_26"


def scan_stats(scan: np.ndarray, P2: np.ndarray, Tr: np.ndarray, hw: tuple[int, int]) -> tuple[int, float, float]:
    """(points, share of 64x1800 cylindrical pixels filled, share of points inside the image) of one scan."""
    from dvlo.geometry import CylindricalGrid, cylindrical_index, fusion_mask, project_to_image

    xyz = torch.from_numpy(scan[:, :3]).double()
    valid = xyz.norm(dim=-1) > 0
    fill = float((cylindrical_index(xyz[None], valid[None], CylindricalGrid()) >= 0).float().mean())
    uv, depth, cam = project_to_image(xyz, torch.from_numpy(P2), torch.from_numpy(Tr))
    inside = float(fusion_mask(uv, depth, cam, hw, box=None).float().mean())
    return len(scan), fill, inside


def real_kitti() -> dict[str, float]:
    from dvlo.data.kitti_raw import KittiRawDrive

    drive = KittiRawDrive(RAW_DATE, "2011_09_26_drive_0013_sync")
    rows = [scan_stats(drive.scan(i), drive.calib.P2, drive.calib.Tr, drive.image(i).shape[:2]) for i in range(len(drive))]
    arr = np.asarray(rows, dtype=np.float64)
    return {"points": arr[:, 0].mean(), "fill": arr[:, 1].mean(), "in_image": arr[:, 2].mean(), "frames": len(rows)}


def simulated(root: Path, seq: str) -> dict[str, float]:
    from dvlo.data.kitti import KittiOdometrySequence

    s = KittiOdometrySequence(root, seq)
    rows = [scan_stats(s.scan(i), s.calib.P2, s.calib.Tr, s.image_size) for i in range(len(s))]
    arr = np.asarray(rows, dtype=np.float64)
    return {"points": arr[:, 0].mean(), "fill": arr[:, 1].mean(), "in_image": arr[:, 2].mean(), "frames": len(rows)}


def _cpu_seconds() -> float:
    me, kids = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return me.ru_utime + me.ru_stime + kids.ru_utime + kids.ru_stime


def run(frames: int, preset: str, workers: int, with_flow: bool, root: Path) -> tuple[float, float]:
    """(frames per second, CPU seconds per frame) of one `simulate` call, world building included.

    CPU seconds do not depend on what else runs on the machine: 2 / (CPU s per frame) is what 2 workers reach
    on an idle 2-core machine.
    """
    from dvlo.sim import SimConfig, simulate

    cfg = SimConfig.for_preset(preset, seed=0, frames=frames)
    t0, c0 = time.perf_counter(), _cpu_seconds()
    simulate(root, ["00"], cfg, None, with_flow, workers, progress=False)
    return frames / (time.perf_counter() - t0), (_cpu_seconds() - c0) / frames


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=12)
    ap.add_argument("--presets", default="urban,suburban,highway,tunnel")
    ap.add_argument("--with-flow", action="store_true")
    args = ap.parse_args()

    print(f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, "
          f"torch threads {torch.get_num_threads()}, python {sys.version.split()[0]}")  # fmt: skip
    print(f"frames per run: {args.frames} at 1241x376 + 64x2000 rays, flow extras: {args.with_flow}")
    print("(timings on a shared machine are noisy; world building is included)\n")
    print("| data | fps, 1 worker | fps, 2 workers | CPU s / frame | points / scan | grid fill 64x1800 | "
          "points in image_2 |")  # fmt: skip
    print("|---|---|---|---|---|---|---|")
    with tempfile.TemporaryDirectory() as tmp:
        for preset in args.presets.split(","):
            f1, c1 = run(args.frames, preset, 1, args.with_flow, Path(tmp) / f"{preset}1")
            f2, c2 = run(args.frames, preset, 2, args.with_flow, Path(tmp) / f"{preset}2")
            st = simulated(Path(tmp) / f"{preset}2", "00")
            print(f"| sim {preset} | {f1:.2f} | {f2:.2f} | {c1:.2f} / {c2:.2f} | {st['points']:.0f} | "
                  f"{100 * st['fill']:.1f} % | "
                  f"{100 * st['in_image']:.1f} % |", flush=True)  # fmt: skip
    real = real_kitti()
    print(f"| real KITTI raw 2011_09_26_drive_0013 ({real['frames']:.0f} frames) | - | - | - | {real['points']:.0f} | "
          f"{100 * real['fill']:.1f} % | {100 * real['in_image']:.1f} % |")  # fmt: skip
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    child = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024
    print(f"\npeak resident memory: main process {peak:.0f} MiB, largest worker {child:.0f} MiB")
    print(f"load average at the end: {os.getloadavg()[0]:.1f} (other jobs on the machine slow the fps columns)")


if __name__ == "__main__":
    main()
