"""The scene-flow sample contract that every flow dataset returns, and the point-sampling rules they share.

Both `FlyingThings3DSubset` (things.py) and `SimFlowDataset` (sim.py) return a `FlowSample`:
- points are in the metric frame of the camera that took `image1` (x right, y down, z forward), so that a point X
  lands at pixel `K · X / X_z` of its own frame's image;
- `pc1 + flow3d` is where each pc1 point is at time 2, in the camera frame of time 2, i.e. the frame of `pc2`;
- `pc2` is frame 2's own cloud, sampled independently of pc1: never pc1 + flow (spec data-formats.md).

Sampling (spec data-formats.md, Masks and sampling; scene-flow.md, Inputs): training keeps a fixed pool of 32768
valid points per pair (what CamLiFlow's preprocessing stores) and draws 8192 at random from it on every call;
validation keeps a fixed 8192 chosen with seed 0.
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from typing import Literal, Protocol

import numpy as np

SamplingMode = Literal["train", "val"]

# 2D flow validity (spec data-formats.md): invalid where |u| or |v| >= 500 px; loading also masks ||flow|| >= 250 px.
FLOW_INVALID_ABS = 500.0
FLOW_MAX_NORM = 250.0


@dataclass
class FlowSample:
    """One pair (frame 1 -> frame 2) of any scene-flow dataset."""

    name: str  # e.g. "val/0000123" or "00/000042": which pair this is, for messages and per-pair output
    image1: np.ndarray  # [H, W, 3] uint8, frame 1
    image2: np.ndarray  # [H, W, 3] uint8, frame 2
    pc1: np.ndarray  # [N, 3] float32, frame 1 points in camera 1 (m)
    pc2: np.ndarray  # [M, 3] float32, frame 2's own points in camera 2 (m)
    flow3d: np.ndarray  # [N, 3] float32 ground-truth scene flow of pc1 (m): pc1 + flow3d is in pc2's frame
    occ3d: np.ndarray  # [N] bool, True where the pc1 point is occluded (or leaves the view) in frame 2
    flow2d: np.ndarray  # [H, W, 2] float32 ground-truth optical flow (du, dv) px of image1; 0 where not finite
    flow2d_valid: np.ndarray  # [H, W] bool, where flow2d counts (|u|,|v| < 500 and ||flow|| < 250 px)
    occ2d: np.ndarray  # [H, W] bool, True where the pixel is occluded in frame 2
    K: np.ndarray  # [3, 3] float64 intrinsics of image1/image2: pixel = K @ X / X_z for points of that frame
    moving: np.ndarray | None = None  # [N] bool, pc1 points on moving objects (simulator only), else None

    @property
    def image_size(self) -> tuple[int, int]:
        """(H, W)."""
        return self.image1.shape[0], self.image1.shape[1]


@dataclass
class FlowPrediction:
    """What a scene-flow predictor returns for one sample."""

    flow2d: np.ndarray  # [H, W, 2] px, same size as the sample's image1
    flow3d: np.ndarray  # [N, 3] m, one vector per pc1 point


class FlowPredictor(Protocol):
    """Anything that maps a sample to a prediction: the zero baseline now, the network later."""

    def __call__(self, sample: FlowSample) -> FlowPrediction: ...


def flow2d_valid_mask(flow: np.ndarray) -> np.ndarray:
    """`[H, W, 2]` -> `[H, W]` bool: finite, |u| and |v| < 500 px, and ||flow|| < 250 px (NaN compares false)."""
    with np.errstate(invalid="ignore"):
        small = (np.abs(flow[..., 0]) < FLOW_INVALID_ABS) & (np.abs(flow[..., 1]) < FLOW_INVALID_ABS)
        return small & (np.linalg.norm(flow, axis=-1) < FLOW_MAX_NORM)


@dataclass(frozen=True)
class SamplingConfig:
    """How many points a sample holds and how they are drawn (spec data-formats.md, Masks and sampling)."""

    n_points: int = 8192  # points per cloud given to the network (spec scene-flow.md, Inputs)
    n_stored: int = 32768  # training: fixed per-pair pool the draws come from (CamLiFlow's stored clouds)
    val_seed: int = 0  # validation: the fixed 8192 are chosen with this seed, the same for every pair
    store_seed: int = 0  # training: seeds each pair's fixed pool, with the pair index


def _pick(candidates: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """n entries of `candidates` at random; with replacement only when there are fewer than n."""
    return rng.choice(candidates, size=n, replace=len(candidates) < n)


class PointSampler:
    """Chooses which valid points of each cloud a sample keeps.

    - mode "val": a fresh `default_rng(val_seed)` per pair: pc1's 8192 then pc2's 8192. The same every time.
    - mode "train": the pair's pool (32768 of the valid points, from `default_rng([store_seed, index])`, fixed like
      a stored file) then 8192 drawn from it with a new generator per call. With `seed=None` that generator takes
      fresh OS entropy. With an int seed it is `default_rng([seed, epoch, index])`, set the epoch with `.epoch`:
      the draws then depend only on (seed, epoch, pair), never on the worker layout, so a resumed run repeats
      the uninterrupted one exactly.
    """

    def __init__(self, config: SamplingConfig, mode: SamplingMode, seed: int | None = None):
        if mode not in ("train", "val"):
            raise ValueError(f"sampling mode must be 'train' or 'val', got {mode!r}")
        self.config = config
        self.mode = mode
        self.seed = seed
        self.epoch = 0  # set by the trainer each epoch

    def _draw_rng(self, index: int) -> np.random.Generator:
        if self.seed is None:
            return np.random.default_rng()
        return np.random.default_rng([self.seed, self.epoch, index])

    def choose(self, index: int, valid1: np.ndarray, valid2: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Indices into the candidate lists: `valid1` [V1] and `valid2` [V2] (both non-empty) -> [n], [n]."""
        if len(valid1) == 0 or len(valid2) == 0:
            raise ValueError("a cloud has no valid points to sample from")
        c = self.config
        if self.mode == "val":
            rng = np.random.default_rng(c.val_seed)
            return _pick(valid1, c.n_points, rng), _pick(valid2, c.n_points, rng)
        store = np.random.default_rng([c.store_seed, index])
        # A pool keeps every valid point when there are fewer than n_stored, so no point is doubled needlessly.
        pool1 = valid1 if len(valid1) <= c.n_stored else store.choice(valid1, size=c.n_stored, replace=False)
        pool2 = valid2 if len(valid2) <= c.n_stored else store.choice(valid2, size=c.n_stored, replace=False)
        draw = self._draw_rng(index)
        return _pick(pool1, c.n_points, draw), _pick(pool2, c.n_points, draw)


def collate_flow(samples: list[FlowSample]) -> dict:
    """Stack samples of one size into torch tensors with a leading batch dim (a DataLoader `collate_fn`).

    Keeps the contract's layout: images `[B, H, W, 3]` uint8, clouds `[B, N, 3]`, flow2d `[B, H, W, 2]`; `name` is a
    list. `moving` is stacked only when every sample has it. The network converts to its own layout.
    """
    import torch

    out: dict = {"name": [s.name for s in samples]}
    for f in fields(FlowSample):
        if f.name == "name":
            continue
        values = [getattr(s, f.name) for s in samples]
        if any(v is None for v in values):
            continue
        out[f.name] = torch.from_numpy(np.stack(values))
    return out
