"""Simulate whole sequences into the KITTI odometry layout (spec simulator.md, "Output" and "Qualities").

Per sequence: build the trajectory and world from (seed, sequence), render the frames in parallel (`workers`
processes, a tqdm bar), write every file into a temporary tree and move it into ROOT only when the whole
sequence succeeded (`dvlo.fileio.atomic_dir`): a failure leaves nothing half-written. Output bytes depend only on
the seed and the arguments, never on the number of workers.
"""

from __future__ import annotations

import io
import multiprocessing as mp
import shutil
import time
import zlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from PIL import Image
from tqdm import tqdm

from dvlo.data.kitti import KittiOdometryWriter, write_scan
from dvlo.fileio import atomic_dir, write_bytes_atomic
from dvlo.sim.camera import kitti_calib
from dvlo.sim.config import SimConfig
from dvlo.sim.render import FrameData, FrameRenderer
from dvlo.sim.trajectory import Trajectory, generate_trajectory, replay_trajectory
from dvlo.sim.world import World, build_world


def sequence_key(name: str) -> int:
    """Integer that seeds a sequence: its number for KITTI-style names, a CRC of the name otherwise."""
    return int(name) if name.isdigit() else zlib.crc32(name.encode())


def build_sequence(cfg: SimConfig, sequence: str, trajectory: str | Path | None = None) -> World:
    """The trajectory and world of one sequence, derived from (seed, sequence) only."""
    key = sequence_key(sequence)
    traj_seed = np.random.SeedSequence([cfg.seed, key, 1])
    traj: Trajectory = (
        replay_trajectory(cfg, trajectory, traj_seed) if trajectory is not None else generate_trajectory(cfg, traj_seed)
    )
    return build_world(cfg, traj, np.random.SeedSequence([cfg.seed, key, 2]))


def _npy_bytes(a: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, a, allow_pickle=False)
    return buf.getvalue()


def _png_gray(a: np.ndarray) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(a).save(buf, format="PNG", compress_level=1)
    return buf.getvalue()


def _png_fast(image: np.ndarray) -> bytes:
    """PNG at zlib level 1: a noisy 1241x376 frame encodes ~4x faster than at the default level 6, ~15 % larger."""
    buf = io.BytesIO()
    Image.fromarray(image).save(buf, format="PNG", compress_level=1)
    return buf.getvalue()


def write_frame(root: Path, sequence: str, i: int, data: FrameData, with_flow: bool) -> None:
    writer = KittiOdometryWriter(root, sequence)  # the KITTI layout: sequences/XX/{velodyne,image_2}
    name = f"{i:06d}"
    write_scan(writer.dir / "velodyne" / f"{name}.bin", data.scan)
    # PNG encoding was the largest single cost of a frame: write image_2 with fast compression.
    write_bytes_atomic(writer.dir / "image_2" / f"{name}.png", _png_fast(data.image))
    ex = root / "extras" / sequence
    if with_flow:
        write_bytes_atomic(ex / "depth_2" / f"{name}.npy", _npy_bytes(data.depth))
    if data.flow is not None:
        write_bytes_atomic(ex / "flow_2" / f"{name}.npy", _npy_bytes(data.flow))
        write_bytes_atomic(ex / "flow_occ_2" / f"{name}.png", _png_gray(data.flow_occ))
        write_bytes_atomic(ex / "scene_flow" / f"{name}.npy", _npy_bytes(data.scene_flow))
        write_bytes_atomic(ex / "moving" / f"{name}.npy", _npy_bytes(data.moving))


# State of a worker process (inherited through fork): the renderer and where to write.
_JOB: tuple[FrameRenderer, Path, str, bool] | None = None


def _render_one(i: int) -> tuple[int, int]:
    renderer, root, sequence, with_flow = _JOB
    data = renderer.render(i, with_flow)
    write_frame(root, sequence, i, data, with_flow)
    return i, len(data.scan)


@dataclass
class SequenceStats:
    sequence: str
    frames: int
    points_mean: float
    seconds: float


def simulate_sequence(
    root: str | Path,
    sequence: str,
    cfg: SimConfig,
    trajectory: str | Path | None = None,
    with_flow: bool = False,
    workers: int = 1,
    progress: bool = True,
) -> tuple[SequenceStats, World]:
    """Write ROOT/sequences/XX, ROOT/poses/XX.txt (and ROOT/extras/XX with flow) for one sequence."""
    global _JOB
    root = Path(root)
    t0 = time.perf_counter()
    world = build_sequence(cfg, sequence, trajectory)
    renderer = FrameRenderer(world, cfg, sequence_key(sequence))
    n = cfg.frames
    counts = np.zeros(n, np.int64)
    with atomic_dir(root) as tmp:
        if with_flow:
            (tmp / "extras" / sequence).mkdir(parents=True)
        _JOB = (renderer, tmp, sequence, with_flow)
        bar = tqdm(total=n, desc=f"simulate {sequence}", unit="frame", disable=not progress)
        try:
            workers = max(1, min(workers, n))
            if workers == 1 or "fork" not in mp.get_all_start_methods():
                for i in range(n):
                    counts[i] = _render_one(i)[1]
                    bar.update()
            else:
                with mp.get_context("fork").Pool(workers) as pool:
                    for i, c in pool.imap_unordered(_render_one, range(n)):
                        counts[i] = c
                        bar.update()
        finally:
            bar.close()
            _JOB = None
        traj = world.traj
        KittiOdometryWriter(tmp, sequence).write_meta(kitti_calib(), traj.times, traj.cam_poses)
        # The new sequence replaces an old one of the same name completely (no stale frames survive).
        shutil.rmtree(root / "sequences" / sequence, ignore_errors=True)
        shutil.rmtree(root / "extras" / sequence, ignore_errors=True)
    return SequenceStats(sequence, n, float(counts.mean()), time.perf_counter() - t0), world


class SimulationInterrupted(KeyboardInterrupt):
    """Ctrl-C during `simulate`: the sequences written whole (`complete`) and those not written (`missing`; the one
    being rendered left nothing, `dvlo.fileio.atomic_dir`)."""

    def __init__(self, complete: list[str], missing: list[str]):
        super().__init__(f"complete: {complete}, missing: {missing}")
        self.complete, self.missing = complete, missing


def simulate(
    root: str | Path,
    sequences: list[str],
    cfg: SimConfig,
    trajectory: str | Path | None = None,
    with_flow: bool = False,
    workers: int = 1,
    preview: str | Path | None = None,
    progress: bool = True,
) -> list[SequenceStats]:
    """Simulate several sequences (each its own world); optionally draw the first one's contact sheet."""
    stats = []
    for k, seq in enumerate(sequences):
        try:
            st, world = simulate_sequence(root, seq, cfg, trajectory, with_flow, workers, progress)
        except KeyboardInterrupt:
            raise SimulationInterrupted([s.sequence for s in stats], list(sequences[k:])) from None
        stats.append(st)
        if preview is not None and k == 0:
            from dvlo.sim.preview import contact_sheet

            contact_sheet(root, seq, world, preview)
    return stats
