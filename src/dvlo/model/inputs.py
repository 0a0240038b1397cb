"""Network inputs: batching raw frames, and the per-pixel LiDAR/camera geometry of spec architecture.md §1.

`batch_frames` turns a list of scans (any N each), images (any size) and calibrations into one `FrameBatch`:
- scans are zero-padded to the largest N with a valid mask (padding is only a batching device: no cap on N);
- images are resized by `config.image_scale` (P2 scaled to match, see `scaled_projection`), ImageNet-normalised and
  zero-padded bottom/right to `config.image_hw` (an image still larger than that is cropped bottom/right: the
  top-left origin, and so the calibration, is unchanged; points beyond the crop are not fusable);
- each sample keeps its own P2 and Tr.
Building the batch loops over samples once (collation); everything after it is batched tensor code.

`range_image_inputs` is the "range image" stage of the forward pass: radius filter, cylindrical projection, and for
every grid pixel the image coordinates (u', v') = project(P2 · Tr · X) of its point and the fusion mask.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, fields, replace
from functools import lru_cache

import numpy as np
import torch
from torch import Tensor

from dvlo.data.calib import Calib
from dvlo.geometry import coordinates, fusion_mask, project_planar, range_image
from dvlo.geometry.se3 import se3_inverse, transform_points
from dvlo.model.config import DVLOConfig

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


@dataclass
class FrameBatch:
    """B frames ready for `DVLO.encode`."""

    points: Tensor  # [B, N, 3] float32 velodyne xyz, zero-padded
    valid: Tensor  # [B, N] bool, False on padding
    image: Tensor | None  # [B, 3, Hp, Wp] ImageNet-normalised, zero-padded; None for lidar-only
    image_hw: Tensor  # [B, 2] unpadded (visible) image size, for the fusion mask
    P2: Tensor  # [B, 3, 4] left colour camera projection
    Tr: Tensor  # [B, 4, 4] velodyne -> cam0
    aug: Tensor | None = None  # [B, 4, 4] augmentation already applied to `points` (training); pixel coordinates
    # and the radius filter use the unaugmented points T_aug⁻¹ · p (spec §7)
    # The range image of these frames when it was made with them (`batch_frames(range_image=True)`: the training
    # loader makes it in its worker processes, off the training step); None: `DVLO.encode` makes it.
    grid: GridInputs | None = None

    def to(self, device: torch.device | str) -> "FrameBatch":
        return replace(
            self, **{f.name: None if getattr(self, f.name) is None else getattr(self, f.name).to(device)
                     for f in fields(self)}
        )


@dataclass
class GridInputs:
    """The range image of a batch, with its camera geometry per pixel."""

    xyz: Tensor  # [B, 3, H, W]
    valid: Tensor  # [B, H, W]
    uv: Tensor  # [B, H, W, 2] pixel coordinates (u', v') in the (padded) input image, 0 where not fusable
    fusable: Tensor  # [B, H, W] bool: valid and passes the fusion mask of §1

    def to(self, device: torch.device | str) -> "GridInputs":
        return GridInputs(*(getattr(self, f.name).to(device) for f in fields(self)))


def normalise_image(image: np.ndarray | Tensor) -> Tensor:
    """HxWx3 uint8 -> [3, H, W] float32 ImageNet-normalised: (x / 255 − mean) / std.

    By a 256-entry table per channel: the same float32 values as computing the formula per pixel, in less than
    half the time (four passes over the image became one lookup; 7.4 → 2.9 ms for a KITTI frame, one thread).
    """
    a = np.asarray(image)
    a = a if a.flags.writeable else a.copy()  # torch refuses to share read-only numpy memory
    x = torch.as_tensor(a).permute(2, 0, 1)  # [3, H, W] uint8
    table = _normalisation_table()  # [3, 256]
    out = torch.empty(x.shape, dtype=torch.float32)
    for c in range(3):
        torch.index_select(table[c], 0, x[c].reshape(-1).long(), out=out[c].view(-1))
    return out


@lru_cache(maxsize=1)
def _normalisation_table() -> Tensor:
    v = torch.arange(256, dtype=torch.float32)
    mean = torch.tensor(IMAGENET_MEAN)[:, None]
    std = torch.tensor(IMAGENET_STD)[:, None]
    with torch.inference_mode(False):  # cached: must stay usable outside inference mode
        return (v[None] / 255.0 - mean) / std  # [3, 256]


def scaled_projection(P: np.ndarray, scale: float) -> np.ndarray:
    """P2 for an image resized by `scale` (align_corners=False, pixel k centred at coordinate k):
    u_new = s·u + (s − 1)/2, and likewise v, so rows 0 and 1 become s·row + (s − 1)/2 · row 2."""
    P = np.asarray(P, dtype=np.float64)
    if scale == 1.0:
        return P
    out = P.copy()
    out[:2] = scale * P[:2] + 0.5 * (scale - 1.0) * P[2:3]
    return out


def resize_image(x: Tensor, scale: float) -> Tensor:
    """[3, H, W] -> [3, round(s·H), round(s·W)], antialiased bilinear (align_corners=False)."""
    if scale == 1.0:
        return x
    h, w = round(x.shape[1] * scale), round(x.shape[2] * scale)
    return torch.nn.functional.interpolate(x[None], size=(h, w), mode="bilinear", align_corners=False,
                                           antialias=True)[0]


def crop_note(image_hw: tuple[int, int], config: DVLOConfig) -> str | None:
    """What a user should know when images of `image_hw` (H, W) do not fit the model's padded `image_hw` after its
    `image_scale` resize: `batch_frames` crops the bottom and right (the calibration stays valid; points there are
    not fusable). None when they fit."""
    s = config.image_scale
    h, w = round(image_hw[0] * s), round(image_hw[1] * s)  # as `resize_image` rounds
    Hp, Wp = config.image_hw
    if h <= Hp and w <= Wp:
        return None
    seen = min(h, Hp) * min(w, Wp) / (h * w)
    return (f"images {image_hw[0]}×{image_hw[1]}, resized ×{s:g} to {h}×{w}, exceed the model's image_hw {Hp}×{Wp}: "
            f"it sees their top-left {min(h, Hp)}×{min(w, Wp)} ({100 * seen:.0f} %); a model config with a smaller "
            f"image_scale or a larger image_hw sees all of them")


def batch_frames(
    scans: Sequence[np.ndarray | Tensor],
    images: Sequence[np.ndarray | Tensor] | None,
    calibs: Sequence[Calib] | Calib,
    config: DVLOConfig,
    aug: Tensor | np.ndarray | None = None,
    device: torch.device | str = "cpu",
    range_image: bool = False,
) -> FrameBatch:
    """Collate frames: scans `[N_b, 3|4]` (reflectance dropped), images `[H_b, W_b, 3]` uint8, one Calib each.
    `range_image`: make their range image too (on the CPU, before moving to `device`)."""
    B = len(scans)
    pts = [torch.as_tensor(np.asarray(s, dtype=np.float32)[:, :3]) for s in scans]
    if max(p.shape[0] for p in pts) == 0:  # all scans empty: one invalid dummy point keeps every shape non-empty
        pts[0] = torch.zeros(1, 3)
    points = torch.nn.utils.rnn.pad_sequence(pts, batch_first=True)  # [B, N, 3]
    lengths = torch.tensor([len(s) for s in scans])
    valid = torch.arange(points.shape[1])[None] < lengths[:, None]  # [B, N]
    calibs = [calibs] * B if isinstance(calibs, Calib) else list(calibs)
    s = config.image_scale
    P2, Tr = camera_tensors(calibs, config)  # [B, 3, 4], [B, 4, 4]
    Hp, Wp = config.image_hw
    image = None
    hw = torch.tensor([[Hp, Wp]] * B, dtype=torch.float32)
    if config.modality == "fused":
        # Zero after normalisation = the mean colour, in the padding. Allocated channels-last ([B, Hp, Wp, 3] memory
        # seen as [B, 3, Hp, Wp]), the layout the image branch's convolutions run in (`ImagePyramid.forward`): the
        # copy below interleaves the channels, which costs less than converting the whole padded batch afterwards.
        image = torch.zeros(B, Hp, Wp, 3).permute(0, 3, 1, 2)
        if images is None:  # no camera: an empty image, so no point is fusable (F_L is zero everywhere)
            hw.zero_()
        for b, im in enumerate([] if images is None else images):
            x = resize_image(normalise_image(im), s)[:, :Hp, :Wp]  # [3, h, w], cropped if still larger
            image[b, :, : x.shape[1], : x.shape[2]] = x
            hw[b, 0], hw[b, 1] = x.shape[1], x.shape[2]
    aug_t = None if aug is None else torch.as_tensor(np.asarray(aug), dtype=torch.float32)
    frames = FrameBatch(points, valid, image, hw, P2, Tr, aug_t)
    if range_image:
        frames = replace(frames, grid=range_image_inputs(frames, config))
    return frames.to(device)


@dataclass
class CachedFrame:
    """One frame's share of a `FrameBatch` made with its range image, without the scan: what the model reads of
    it when the batch carries its grid (`dvlo.data.frame_cache`)."""

    image: Tensor | None  # [3, Hp, Wp] resized, normalised and padded; None for lidar-only
    image_hw: Tensor  # [2]
    xyz: Tensor  # [3, H, W]
    valid: Tensor  # [H, W]
    uv: Tensor  # [H, W, 2]
    fusable: Tensor  # [H, W]

    @classmethod
    def of(cls, batch: FrameBatch, b: int) -> "CachedFrame":
        g = batch.grid
        image = None if batch.image is None else batch.image[b].contiguous()
        return cls(image, batch.image_hw[b].clone(), g.xyz[b].clone(), g.valid[b].clone(), g.uv[b].clone(),
                   g.fusable[b].clone())

    def as_dict(self) -> dict[str, Tensor | None]:
        return {f.name: getattr(self, f.name) for f in fields(self)}


def stack_cached_frames(frames: Sequence[CachedFrame], calibs: Sequence[Calib], config: DVLOConfig) -> FrameBatch:
    """`batch_frames(..., range_image=True)` of un-augmented frames made one by one: the same tensors, in the same
    memory layout (the image channels-last), but for the scans, which the model does not read when the grid is
    given: `points` is one invalid dummy point per frame."""
    B = len(frames)
    P2, Tr = camera_tensors(calibs, config)
    image = None
    if frames[0].image is not None:
        image = torch.zeros(B, *config.image_hw, 3).permute(0, 3, 1, 2)  # channels-last, as in batch_frames
        for b, f in enumerate(frames):
            image[b] = f.image
    grid = GridInputs(*(torch.stack([getattr(f, name) for f in frames]) for name in ("xyz", "valid", "uv", "fusable")))
    return FrameBatch(torch.zeros(B, 1, 3), torch.zeros(B, 1, dtype=torch.bool), image,
                      torch.stack([f.image_hw for f in frames]), P2, Tr, None, grid)


def camera_tensors(calibs: Sequence[Calib], config: DVLOConfig) -> tuple[Tensor, Tensor]:
    """Each frame's P2, scaled to the resized image, `[B, 3, 4]`, and Tr `[B, 4, 4]`."""
    s = config.image_scale
    P2 = torch.as_tensor(np.stack([scaled_projection(c.P2, s) for c in calibs]), dtype=torch.float32)
    Tr = torch.as_tensor(np.stack([c.Tr for c in calibs]), dtype=torch.float32)
    return P2, Tr


def range_image_inputs(frame: FrameBatch, config: DVLOConfig) -> GridInputs:
    """Radius filter, cylindrical projection, per-pixel (u', v') and fusion mask (spec §1)."""
    raw = frame.points if frame.aug is None else transform_points(se3_inverse(frame.aug), frame.points)
    valid = frame.valid
    x, y, z, _ = coordinates(frame.points)
    if config.max_radius_xy is not None:  # §1: applied in every forward pass, evaluation included
        rx, ry = (x, y) if frame.aug is None else coordinates(raw)[:2]
        valid = valid & (rx * rx + ry * ry <= config.max_radius_xy**2)
    valid = valid & ((x != 0) | (y != 0) | (z != 0))  # an all-zero point means "empty" on the grid (§1)
    xyz, index = range_image(frame.points, valid, config.grid)  # [B, 3, H, W], [B, H, W]
    grid_valid = index >= 0
    B, _, H, W = xyz.shape
    # Pixel coordinates come from the unaugmented points (§7), so project the pixel's raw point (planar, as the
    # grid is: `project_planar`). Empty pixels are projected too and dropped by grid_valid.
    if frame.aug is None:
        raw_grid = xyz.view(B, 3, H * W)  # [B, 3, HW]
    else:
        raw_grid = raw.movedim(-1, -2).gather(2, index.clamp_min(0).view(B, 1, H * W).expand(B, 3, H * W))
    uv, depth, cam = project_planar(raw_grid, frame.P2, frame.Tr)  # [B, 2, HW], [B, HW], [B, 3, HW]
    fusable = fusion_mask(uv.mT, depth, cam.mT, frame.image_hw, config.box) & grid_valid.view(B, H * W)
    uv = (uv * fusable[:, None].to(uv.dtype)).mT  # [B, HW, 2]
    return GridInputs(xyz, grid_valid, uv.reshape(B, H, W, 2), fusable.view(B, H, W))


__all__ = ["CachedFrame", "FrameBatch", "GridInputs", "batch_frames", "camera_tensors", "crop_note", "normalise_image",
           "range_image_inputs", "stack_cached_frames"]
