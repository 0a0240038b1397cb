"""Validate a KITTI odometry sequence and summarise it (what `dvlo inspect` prints)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from dvlo.data.dropouts import dropped_frames, returns
from dvlo.data.kitti import KittiOdometrySequence
from dvlo.geometry import CylindricalGrid, cylindrical_index, fusion_mask, project_to_image


@dataclass
class SequenceSummary:
    root: Path
    name: str
    frames: int
    points_min: int
    points_median: float
    points_max: int
    image_sizes: list[tuple[int, int]]
    duration_s: float
    path_length_m: float | None
    grid_fill: float  # share of the range image's pixels filled by the cylindrical projection, first frame
    grid_hw: tuple[int, int]  # that range image's size
    in_image: float  # share of points of the first frame that are fusable (in front, inside image_2)
    calib_fx: float
    calib_baseline_m: float
    tr_translation: np.ndarray
    dropped: list[int]  # frames whose scans have (almost) no returns (dvlo.data.dropouts), among those read

    def format(self) -> str:
        sizes = ", ".join(f"{h}x{w}" for h, w in self.image_sizes)
        length = "no ground truth" if self.path_length_m is None else f"{self.path_length_m:.1f} m"
        t = self.tr_translation
        grid = f"{self.grid_hw[0]}x{self.grid_hw[1]}"
        dropped = "none" if not self.dropped else (
            f"{len(self.dropped)}: frame{'s' if len(self.dropped) > 1 else ''} "
            + ", ".join(map(str, self.dropped[:10])) + (", ..." if len(self.dropped) > 10 else "")
            + " (odometry keeps the previous motion for them; --strict stops)")
        status = "OK" if not self.dropped else f"OK, {len(self.dropped)} dropped scan(s)"
        return "\n".join(
            [
                f"sequence {self.name} at {self.root}: {status}",
                f"  frames           {self.frames} ({self.duration_s:.1f} s)",
                f"  points per scan  min {self.points_min}, median {self.points_median:.0f}, max {self.points_max}",
                f"  dropped scans    {dropped}",
                f"  image size (HxW) {sizes}",
                f"  path length      {length}",
                f"  range-image fill {100 * self.grid_fill:.1f} % of {grid} pixels (frame 0)",
                f"  points in image  {100 * self.in_image:.1f} % fusable (frame 0)",
                f"  calib            fx {self.calib_fx:.3f}, stereo baseline {self.calib_baseline_m:.4f} m, "
                f"Tr translation ({t[0]:.3f}, {t[1]:.3f}, {t[2]:.3f}) m",
            ]
        )


def inspect_sequence(root: str | Path, name: str | None, read_all: bool = True,
                     grid: CylindricalGrid | None = None, seq=None) -> SequenceSummary:
    """Open the sequence (which checks layout, calibration and counts), then read its frames to check each one.
    The range-image fill is on `grid` (None: the HDL-64E's 64×1800). `seq`: the sequence already opened (a bag,
    `dvlo.data.bag.open_sequence`) instead of the KITTI root's."""
    import torch

    grid = grid if grid is not None else CylindricalGrid()

    seq = seq if seq is not None else KittiOdometrySequence(root, name)
    name = seq.name
    n = len(seq)
    indices = range(n) if read_all else sorted({0, n // 2, n - 1})
    counts, sizes = [], set()  # counts: returns (points off the origin) of each frame read
    for i in tqdm(indices, desc=f"inspect {name}", unit="frame", disable=len(indices) < 50):
        counts.append(returns(seq.scan(i)))
        sizes.add(seq.image(i).shape[:2])
    scan0 = torch.from_numpy(seq.scan(0)[:, :3]).double()[None]
    valid = scan0.norm(dim=-1) > 0
    fill = float((cylindrical_index(scan0, valid, grid) >= 0).float().mean())
    uv, depth, cam = project_to_image(scan0[0], torch.from_numpy(seq.calib.P2), torch.from_numpy(seq.calib.Tr))
    in_image = float(fusion_mask(uv, depth, cam, seq.image(0).shape[:2], box=None).float().mean())
    length = None
    if seq.poses is not None:
        length = float(np.linalg.norm(np.diff(seq.poses[:, :3, 3], axis=0), axis=1).sum())
    P1 = seq.calib.P1
    return SequenceSummary(
        root=Path(root),
        name=name,
        frames=n,
        points_min=int(min(counts)),
        points_median=float(np.median(counts)),
        points_max=int(max(counts)),
        image_sizes=sorted(sizes),
        duration_s=float(seq.times[-1] - seq.times[0]),
        path_length_m=length,
        grid_fill=fill,
        grid_hw=(grid.height, grid.width),
        in_image=in_image,
        calib_fx=float(seq.calib.P2[0, 0]),
        calib_baseline_m=float(-P1[0, 3] / P1[0, 0]) + 0.0 if P1[0, 0] else 0.0,  # + 0.0: one camera prints 0, not -0
        tr_translation=seq.calib.Tr[:3, 3],
        dropped=[indices[k] for k in dropped_frames(counts)],
    )
