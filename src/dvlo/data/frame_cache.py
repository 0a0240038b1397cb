"""A disk cache of each training frame's loader work, for runs without the rigid augmentation (`dvlo train
--frame-cache DIR`).

Without augmentation a frame's network inputs are the same in every epoch and in every pair it is part of: its
range image with the per-pixel camera geometry (`range_image_inputs`) and its resized, normalised image. Making
them (reading the PNG and the scan, projecting 10⁵ points) is most of what the loader's worker does for a step,
about as long as the small preset's step itself on one core (docs/performance-log.md), so with one worker per
training process the loader takes a core of its own. Read back from the cache, a batch costs the worker a few
reads and a stack, and the core is free for a second DDP process.

The cached tensors are those `batch_frames(..., range_image=True)` makes for the frame, so a cached batch trains
bit for bit as an uncached one (tests/test_train.py). An entry is keyed by the model config's input fields and
the frame's files (its scan, its image and the sequence's calib.txt), and remade when one's size or
modification time changes.
"""

from __future__ import annotations

import hashlib
import json
import os
import pickle
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from dvlo.data.calib import Calib
from dvlo.data.kitti import KittiOdometrySequence
from dvlo.data.pairs import OdometryPairs
from dvlo.errors import DvloInputError
from dvlo.model.config import DVLOConfig
from dvlo.model.inputs import CachedFrame, batch_frames

# The DVLOConfig fields that decide a frame's inputs (the rest are layers, which the cache does not depend on).
INPUT_FIELDS = ("modality", "grid_hw", "row_mode", "fov_up_deg", "fov_down_deg", "max_radius_xy", "image_scale",
                "image_hw", "fusion_box")


def input_fingerprint(config: DVLOConfig) -> str:
    """A short hash of the config fields that decide a frame's cached inputs."""
    d = config.to_dict()
    text = json.dumps({k: d[k] for k in INPUT_FIELDS}, sort_keys=True)
    return hashlib.sha1(text.encode()).hexdigest()[:12]


def _stamp(path: Path) -> list[int]:
    st = path.stat()
    return [st.st_size, st.st_mtime_ns]


class FrameCache:
    """`frame(seq, i)` -> the frame's `CachedFrame`, from `root` or made (and written there) on first use."""

    def __init__(self, root: str | Path, config: DVLOConfig) -> None:
        self.config = config
        self.dir = Path(root) / input_fingerprint(config)

    def path(self, seq: KittiOdometrySequence, i: int) -> Path:
        where = hashlib.sha1(str(seq.dir.resolve()).encode()).hexdigest()[:8]  # two roots may share a name
        return self.dir / f"{seq.name}-{where}" / f"{i:06d}.pt"

    def frame(self, seq: KittiOdometrySequence, i: int) -> CachedFrame:
        path = self.path(seq, i)
        stamp = _stamp(seq.scan_paths[i]) + _stamp(seq.image_paths[i]) + _stamp(seq.dir / "calib.txt")
        try:
            entry = torch.load(path, weights_only=True)
            if entry["stamp"] == stamp:
                return CachedFrame(**entry["frame"])
        except (OSError, EOFError, RuntimeError, KeyError, TypeError, pickle.UnpicklingError):  # missing or damaged
            pass
        fb = batch_frames([seq.scan(i)], [seq.image(i)], seq.calib, self.config, range_image=True)
        frame = CachedFrame.of(fb, 0)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")  # DDP processes may write the same frame at once
        torch.save({"stamp": stamp, "frame": frame.as_dict()}, tmp)
        os.replace(tmp, path)
        return frame


@dataclass
class CachedPair:
    """A training pair whose frames come from the cache: what `PairCollate` needs instead of a `PairSample`."""

    frame1: CachedFrame  # frame i (f1, source)
    frame2: CachedFrame  # frame i−1 (f2, target)
    calib: Calib  # the sequence's
    T_gt: np.ndarray  # [4, 4] float64, maps f1 points into f2's frame


class CachedPairs:
    """`OdometryPairs` (without augmentation, of KITTI-layout sequences) whose frames are read from a `FrameCache`:
    the same pairs, in the same order, with the same ground truth."""

    def __init__(self, pairs: OdometryPairs, cache: FrameCache) -> None:
        root = cache.dir.parent  # the folder the user named
        if pairs.augment is not None:
            raise DvloInputError(root, "the frame cache holds un-augmented frames: use it with --no-augment")
        if not all(isinstance(s, KittiOdometrySequence) for s in pairs.sequences):
            raise DvloInputError(root, "the frame cache keys frames by their files: it needs sequences in the KITTI "
                                       "layout, not bags")
        self.pairs, self.cache = pairs, cache

    @property
    def epoch(self) -> int:  # the pairing's draws depend on the epoch, which the trainer sets here
        return self.pairs.epoch

    @epoch.setter
    def epoch(self, value: int) -> None:
        self.pairs.epoch = value

    @property
    def sequences(self) -> list[KittiOdometrySequence]:
        return self.pairs.sequences

    def __len__(self) -> int:
        return len(self.pairs)

    def __getitem__(self, k: int) -> CachedPair:
        s, i, j = self.pairs.frames(k)
        seq = self.pairs.sequences[s]
        f1 = self.cache.frame(seq, i)
        return CachedPair(f1, f1 if j == i else self.cache.frame(seq, j), seq.calib, self.pairs.ground_truth(s, i, j))


__all__ = ["CachedPair", "CachedPairs", "FrameCache", "input_fingerprint"]
