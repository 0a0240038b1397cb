"""Streaming odometry for robots: feed frames one at a time, get the pose of each LiDAR frame in the first one.

```python
from dvlo import Odometry
odo = Odometry.from_checkpoint("dvlo.pt", calib="calib.txt", device="cuda")
for scan, image in frames:            # scan N×3 or N×4 float, image H×W×3 uint8
    T = odo.step(scan, image)         # 4×4 pose of this LiDAR frame in the first LiDAR frame
write_kitti_poses("est.txt", odo.poses_cam0)   # camera-0 trajectory, as KITTI poses/XX.txt
```

Every frame is encoded once (`DVLO.encode`); the previous frame's features are kept, so a step costs one encoding
plus one `DVLO.estimate`. With `alignment=AlignmentConfig()` each estimate is then refined by direct alignment of
the two images and scans (`dvlo.direct_alignment`, not the paper's network). The network predicts T(i), mapping
LiDAR points of frame i into frame i−1 (spec architecture.md conventions); poses chain as W_i = W_{i−1} · T(i),
with W_0 = I.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from dvlo.checkpoint import load_checkpoint
from dvlo.compiled import compile_static
from dvlo.data.calib import Calib, read_calib
from dvlo.data.dropouts import DroppedScanGuard
from dvlo.direct_alignment import AlignFrame, AlignmentConfig, DirectAligner
from dvlo.errors import DvloInputError
from dvlo.machine import denormals_flushed
from dvlo.model.config import DVLOConfig
from dvlo.model.dvlo import DVLO, check_finest_level
from dvlo.model.inputs import batch_frames
from dvlo.model.set_conv import PointLevel


def lidar_to_cam0_poses(poses_lidar: np.ndarray, calib: Calib) -> np.ndarray:
    """Chained LiDAR poses `[n, 4, 4]` -> camera-0 poses: T_cam = Tr · T_lidar · Tr⁻¹ (evaluation.md, Frames).

    Conjugating every W_i by Tr is the same as converting each relative motion and chaining in the camera frame.
    """
    return calib.Tr @ np.asarray(poses_lidar, dtype=np.float64) @ calib.Tr_inv


class Odometry:
    """Frame-by-frame DVLO. Holds the previous frame's encoding and the chained poses."""

    def __init__(self, model: DVLO, calib: Calib, device: torch.device | str = "cpu", finest_level: int = 0,
                 alignment: AlignmentConfig | None = None, compile: bool | str = False):
        check_finest_level(finest_level)  # at construction, not at the second step
        self.device = torch.device(device)
        self.finest_level = finest_level  # > 0: stop the refinement early, for speed (see `DVLO.estimate`)
        self.model = model.to(self.device).eval()
        self.calib = calib
        self.config: DVLOConfig = model.config
        # Not the paper's: direct image + LiDAR alignment of the network's pose (`dvlo.direct_alignment`); None = off
        self.aligner = None if alignment is None else DirectAligner(calib, alignment)
        self._prev: list[PointLevel] | None = None
        self._prev_align: AlignFrame | None = None
        self._last_motion: np.ndarray | None = None  # the last step's T (frame i−1 -> i−2), the alignment's prior
        self._poses: list[np.ndarray] = []
        self._prev_pose = np.eye(4)  # the pose of the frame `_prev` encodes (a dropped frame is not one)
        self._dropped = DroppedScanGuard()
        # torch.compile of the two stages, off by default: on the 2-core CPU it was no faster than eager
        # (docs/performance-log.md). True: inductor; "reduce-overhead": inductor and CUDA graphs (on a GPU); any other
        # string names a torch.compile backend. Compiled, the network runs with static shapes
        # (`DVLO.set_static_shapes`), so that a new scan does not recompile it.
        self._encode, self._estimate = model.encode, model.estimate
        self._graphed = compile == "reduce-overhead"
        if compile:
            backend, mode = ("inductor", "reduce-overhead") if self._graphed else (
                "inductor" if compile is True else compile, None)
            model.set_static_shapes(True).build_tables(self.device)
            self._encode = compile_static(model.encode, backend, mode)
            self._estimate = compile_static(model.estimate, backend, mode)

    @classmethod
    def from_checkpoint(
        cls,
        path: str | Path | None,
        calib: str | Path | Calib = "calib.txt",
        device: torch.device | str = "cpu",
        config: DVLOConfig | None = None,
        finest_level: int = 0,
        alignment: AlignmentConfig | None = None,
        compile: bool | str = False,
    ) -> "Odometry":
        """Load a trained model (`path`), or build a freshly initialised one (`path=None`, paper config unless
        `config` is given). With both, the checkpoint must have been trained with `config`. `finest_level` 1 skips
        the l0 refinement (faster, see `DVLO.estimate`); 0 is the paper's network. `alignment` refines each
        pose by direct image + LiDAR alignment (`dvlo.direct_alignment`, not the paper's); None (the default) leaves
        it off. `compile` runs both stages through torch.compile (see `Odometry.__init__`)."""
        calib = calib if isinstance(calib, Calib) else read_calib(calib)
        if path is None:
            model = DVLO(config if config is not None else DVLOConfig.paper())
        else:
            model, _ = load_checkpoint(path, expected_config=config, device=device)
        return cls(model, calib, device, finest_level, alignment, compile)

    def reset(self) -> None:
        """Start a new trajectory: the next step returns the identity again."""
        self._prev, self._prev_align, self._last_motion, self._poses = None, None, None, []
        self._prev_pose, self._dropped = np.eye(4), DroppedScanGuard()

    def step(self, scan: np.ndarray, image: np.ndarray | None = None) -> np.ndarray:
        """One frame -> its 4×4 float64 pose in the first frame (identity on the first call).

        A dropped scan (almost no returns, `dvlo.data.dropouts.DroppedScanGuard`) is not registered: it gets the
        previous motion, its index goes to `dropped_frames`, and the next frame is registered against the last good
        one."""
        scan = _check_scan(scan)
        image = _check_image(image)
        dropped = self._dropped.pose_if_dropped(scan, self._poses)
        if dropped is not None:
            self._poses.append(dropped)
            return dropped.copy()
        with torch.inference_mode(), denormals_flushed():  # a trained network's denormals: see dvlo.machine
            batch = batch_frames([scan], None if image is None else [image], self.calib, self.config,
                                 device=self.device)
            if self._graphed:  # a CUDA graph's outputs are overwritten by its next replay, so keep copies
                torch.compiler.cudagraph_mark_step_begin()
                feat = [PointLevel(l.xyz.clone(), l.valid.clone(), l.feat.clone()) for l in self._encode(batch)]
            else:
                feat = self._encode(batch)
            T = None  # frame i -> frame i−1
            if self._prev is not None:
                T = self._estimate(feat, self._prev, self.finest_level).matrix[0].double().cpu().numpy()
        align = None if self.aligner is None else self.aligner.frame(scan, image)
        if T is not None and align is not None:
            prior = self._last_motion if self.aligner.config.constant_velocity_start else None
            T = self.aligner.refine(T, align, self._prev_align, prior)
        self._last_motion = T
        pose = np.eye(4) if T is None else self._prev_pose @ T
        self._prev, self._prev_align, self._prev_pose = feat, align, pose
        self._poses.append(pose)
        return pose.copy()

    @property
    def dropped_frames(self) -> list[int]:
        """Indices of the frames whose scans were dropped, given the previous motion."""
        return self._dropped.frames

    @property
    def poses(self) -> np.ndarray:
        """LiDAR-frame poses so far, `[n, 4, 4]`, in the first LiDAR frame."""
        return np.stack(self._poses) if self._poses else np.zeros((0, 4, 4))

    @property
    def poses_cam0(self) -> np.ndarray:
        """The same trajectory as camera-0 poses (what KITTI poses/XX.txt and the devkit use)."""
        return lidar_to_cam0_poses(self.poses, self.calib)


def _check_scan(scan: np.ndarray) -> np.ndarray:
    a = np.asarray(scan)
    if a.ndim != 2 or a.shape[1] not in (3, 4):
        raise DvloInputError(None, f"scan must be an N×3 or N×4 array, got shape {a.shape}")
    if not np.issubdtype(a.dtype, np.number):
        raise DvloInputError(None, f"scan must hold numbers, got dtype {a.dtype}")
    a = a[:, :3].astype(np.float32, copy=False)
    if not np.isfinite(a).all():
        raise DvloInputError(None, "scan holds NaN or inf")
    return a


def _check_image(image: np.ndarray | None) -> np.ndarray | None:
    if image is None:
        return None
    a = np.asarray(image)
    if a.ndim != 3 or a.shape[2] != 3 or a.dtype != np.uint8:
        raise DvloInputError(None, f"image must be an H×W×3 uint8 array, got shape {a.shape} dtype {a.dtype}")
    return a


__all__ = ["Odometry", "lidar_to_cam0_poses"]
