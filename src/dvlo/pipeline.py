"""Odometry over a whole sequence, as named steps: load, run, write poses, evaluate, write results.

Used by `dvlo odometry`, `dvlo demo` and the benchmarks, for DVLO and for KISS-ICP alike.
"""

from __future__ import annotations

import json
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from tqdm import tqdm

from dvlo.data.calib import Calib
from dvlo.data.dropouts import dropout_warning, returns
from dvlo.data.kitti import KittiOdometrySequence
from dvlo.deskew import ConstantVelocity, azimuth_times, field_times
from dvlo.errors import FrameError
from dvlo.fileio import write_text_atomic
from dvlo.machine import cpu_counters, machine_description, steal_share
from dvlo.trajectory import write_kitti_poses

if TYPE_CHECKING:  # torch stays unimported until an odometry is made
    from dvlo.direct_alignment import AlignmentConfig


@dataclass
class OdometryRun:
    """What one pass over a sequence produced."""

    sequence: str
    method: str
    poses_cam0: np.ndarray  # [n, 4, 4] cam0 poses in cam0 of frame 0 (KITTI poses/XX.txt convention)
    ms_per_frame: np.ndarray  # [n] wall time of each step
    device: str
    threads: int
    host_steal: float | None = None  # share of the machine's CPU time the hypervisor gave to others (Linux guests)
    dropped_frames: list[int] = field(default_factory=list)  # given the previous motion (dvlo.data.dropouts)

    def timing(self) -> dict:
        ms = self.ms_per_frame[1:] if len(self.ms_per_frame) > 1 else self.ms_per_frame  # frame 0 only primes
        ms = ms[np.isfinite(ms)] if np.isfinite(ms).any() else ms  # dropped frames are not timed
        return {
            "method": self.method,
            "frames": int(len(self.poses_cam0)),
            "dropped_frames": list(self.dropped_frames),
            "ms_per_frame_median": float(np.median(ms)),
            "ms_per_frame_p90": float(np.percentile(ms, 90)),
            "device": self.device,
            "threads": self.threads,
            "machine": machine_description(),
            "host_steal": self.host_steal,
        }


def _stderr(message: str) -> None:
    tqdm.write(message, file=sys.stderr)  # above the progress bar, not through it


# What the demo and benchmarks/odometry.py compare, as (output name, method, direct alignment): the paper's
# network, the same network refined by `dvlo.direct_alignment` (not the paper's), and the LiDAR baseline.
COMPARED = (("dvlo", "dvlo", False), ("dvlo-align", "dvlo", True), ("kiss-icp", "kiss-icp", False))
LABELS = {"dvlo": "DVLO", "dvlo-align": "DVLO + direct alignment", "kiss-icp": "KISS-ICP"}


def make_odometry(method: str, calib: Calib, checkpoint: str | Path | None = None, device: str = "cpu",
                  finest_level: int = 0, align: bool = False, alignment: AlignmentConfig | None = None,
                  compile: bool = False):
    """A streaming odometry with `.step(scan, image) -> 4x4 LiDAR pose in frame 0` (`finest_level`, `compile`
    and `align`, the direct image + LiDAR alignment of `dvlo.direct_alignment` with the settings `alignment`, None:
    its defaults: DVLO only)."""
    if method == "kiss-icp":
        from dvlo.baselines.kiss_icp import KissIcpOdometry

        return KissIcpOdometry()
    if method == "dvlo":
        from dvlo.direct_alignment import AlignmentConfig
        from dvlo.odometry import Odometry

        return Odometry.from_checkpoint(checkpoint, calib=calib, device=device, finest_level=finest_level,
                                        alignment=(alignment or AlignmentConfig()) if align else None,
                                        compile=compile)
    raise ValueError(f"unknown method {method!r}")


def run_sequence(seq: KittiOdometrySequence, odometry, method: str, device: str = "cpu",
                 frames: int | None = None, progress: bool = True, strict: bool = False, deskew: bool = False,
                 warn: Callable[[str], None] = _stderr) -> OdometryRun:
    """Stream every frame through `odometry.step`; a bad frame stops the run with its index and file.

    A dropped scan is not registered: `odometry` gives it the previous frame's motion and registers the next frame
    against the last good one (`dvlo.data.dropouts.DroppedScanGuard`), and `warn` is told, naming the frame, or
    with `strict` the run stops. Dropped frames are not timed.
    `deskew` moves each scan's points to the middle of its sweep first (`dvlo.deskew`), with the velocity of the
    last two poses, for either method alike.
    """
    import torch

    n = len(seq) if frames is None else min(frames, len(seq))
    lidar_poses = np.empty((n, 4, 4))
    ms = np.full(n, np.nan)
    counters = cpu_counters()
    dropped = []
    deskewer = ConstantVelocity() if deskew else None
    # disable=None: a bar on a terminal only, so a log or a caller's pipe gets the error line alone.
    for i in tqdm(range(n), desc=f"{method} {seq.name}", unit="frame", disable=None if progress else True):
        scan, image = seq.scan(i), seq.image(i)
        if deskewer is not None:
            scan = deskewer(scan, sweep_times(seq, i, scan))
        t0, n_dropped = time.perf_counter(), len(odometry.dropped_frames)
        try:
            pose = odometry.step(scan, image)
        except FrameError:
            raise
        except ValueError as e:  # shape problems inside a step: say which frame
            raise FrameError(seq.scan_paths[i], i, str(e)) from None
        if len(odometry.dropped_frames) > n_dropped:
            if strict:
                raise FrameError(seq.scan_paths[i], i, f"a dropped scan ({returns(scan)} returns; --strict)")
            warn(dropout_warning(i, seq.scan_paths[i], returns(scan)))
            dropped.append(i)
        else:
            ms[i] = 1000.0 * (time.perf_counter() - t0)
        lidar_poses[i] = pose
        if deskewer is not None:
            deskewer.update(pose, float(seq.times[i]))
    # LiDAR poses in LiDAR frame 0 -> cam0 poses in cam0 frame 0: W_cam = Tr · W_lidar · Tr⁻¹ (evaluation.md).
    return OdometryRun(seq.name, method, seq.calib.lidar_to_cam(lidar_poses), ms, device, torch.get_num_threads(),
                       steal_share(counters, cpu_counters()), dropped)


def sweep_times(seq, i: int, scan: np.ndarray) -> np.ndarray:
    """[N] s of each point of scan i relative to the middle of its sweep: from the cloud's time field where the
    sequence has one (a bag's `point_times`), else from the azimuth, with the sweep lasting the median frame
    interval (a spinning scanner sweeps once a frame; KITTI: 0.1 s)."""
    field = getattr(seq, "point_times", lambda _: None)(i)
    if field is not None:
        return field_times(field)
    period = float(np.median(np.diff(seq.times))) if len(seq.times) > 1 else 0.1
    return azimuth_times(scan[:, :3], period)


def write_run(run: OdometryRun, out_dir: str | Path) -> Path:
    """DIR/XX.txt (KITTI format, cam0, frame 0 = I) and DIR/timing.json, each written atomically."""
    out_dir = Path(out_dir)
    path = out_dir / f"{run.sequence}.txt"
    write_kitti_poses(path, run.poses_cam0)
    write_text_atomic(out_dir / "timing.json", json.dumps(run.timing(), indent=2) + "\n")
    return path
