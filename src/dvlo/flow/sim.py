"""Scene-flow pairs from the simulator's extras (`dvlo simulate --with-flow`), as `FlowSample`s.

```
ROOT/sequences/XX/{velodyne/NNNNNN.bin, image_2/NNNNNN.png, calib.txt}   (the KITTI odometry layout)
ROOT/extras/XX/depth_2/NNNNNN.npy      float32 [H, W] camera-z depth (m) of image_2, 0 = sky / no hit
ROOT/extras/XX/flow_2/NNNNNN.npy       float32 [H, W, 2] optical flow (du, dv) px of image_2, frame i -> i+1
ROOT/extras/XX/flow_occ_2/NNNNNN.png   uint8 [H, W] 255 = occluded / out of view in frame i+1 (or sky), else 0
ROOT/extras/XX/scene_flow/NNNNNN.npy   float32 [N, 3] per point of velodyne/NNNNNN.bin:
                                       (position at i+1 in LiDAR frame i+1) − (position at i in LiDAR frame i)
ROOT/extras/XX/moving/NNNNNN.npy       bool [N], points on moving objects
```
Extras exist for frames 0..n−2; pair i is frame i -> i+1.

**What a sim sample is** (our choice; the spec leaves it open):
- pc1 = LiDAR scan i and pc2 = LiDAR scan i+1, each its own cloud with its own sampling. The per-point ground
  truth exists only for LiDAR points: depth_2 has no per-pixel 3D motion, so points are not built from depth.
- Points are moved into the frame of camera 2 (the image_2 camera), so the network sees camera coordinates like
  FlyingThings3D: X_cam2 = R·X_velo + t with R, t from Tr (velodyne -> rectified cam0) and the cam0 -> cam2 offset
  K2⁻¹·P2[:, 3]. Then pixel = K2·X_cam2 / z equals P2·Tr·[X_velo; 1] exactly, with K2 = P2[:, :3].
- Scene flow in that frame is R·flow_velo: the flow is a difference of two points, each in its own frame, so the
  translation cancels.
- Only points the camera sees are kept: in front (z > 0) and projecting inside image_2. The fusion needs every
  point's pixel. Then the FlyingThings3D rules: drop camera depth z ≥ 35 m, then anything NaN.
- Sampling: 8192 per cloud, a fixed 8192 with seed 0 in validation, and 32768 stored / 8192 drawn in training.
- 2D flow: flow_2 with the FlyingThings3D validity rules (|u|, |v| < 500, ||flow|| < 250 px), and also invalid
  where depth_2 is 0. Sky has no surface and no defined flow. Occluded pixels stay valid, as in FlyingThings3D.
- Occlusion per point: flow_occ_2 at the point's nearest pixel in image i, or the point's target (pc1 + flow)
  falling behind camera i+1 or outside its image.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from dvlo.data.kitti import KittiOdometrySequence
from dvlo.errors import DvloInputError
from dvlo.flow.io import read_npy, read_occlusion_png
from dvlo.flow.sample import FlowSample, PointSampler, SamplingConfig, SamplingMode, flow2d_valid_mask

EXTRAS = ("depth_2", "flow_2", "flow_occ_2", "scene_flow", "moving")
_SUFFIX = {"flow_occ_2": ".png"}  # every other extra is a .npy


@dataclass(frozen=True)
class SimFlowConfig:
    """Masks and sampling of the simulated scene-flow pairs (the FlyingThings3D rules, spec data-formats.md)."""

    max_depth: float = 35.0  # camera-z cut (m), as for FlyingThings3D and the usual KITTI scene-flow protocol
    sampling: SamplingConfig = SamplingConfig()  # 8192 per cloud, 32768 stored in training, val seed 0


def camera_from_velo(P2: np.ndarray, Tr: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(K2 [3, 3], R [3, 3], t [3]) with X_cam2 = R·X_velo + t and K2·X_cam2 ∝ P2·Tr·[X_velo; 1]."""
    K2 = np.asarray(P2[:, :3], dtype=np.float64)
    offset = np.linalg.solve(K2, np.asarray(P2[:, 3], dtype=np.float64))  # cam0 -> cam2, rectified: same rotation
    return K2, Tr[:3, :3].astype(np.float64), Tr[:3, 3].astype(np.float64) + offset


def project(points: np.ndarray, K: np.ndarray, h: int, w: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Nearest pixel of each point `[N, 3]` -> (row [N] int64, col [N] int64, inside [N] bool: z > 0 and in view)."""
    z = points[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uvw = points.astype(np.float64) @ K.T  # [N, 3]
        u = np.floor(uvw[:, 0] / uvw[:, 2] + 0.5)  # pixel centres are at integers
        v = np.floor(uvw[:, 1] / uvw[:, 2] + 0.5)
        inside = (z > 0) & (u >= 0) & (u <= w - 1) & (v >= 0) & (v <= h - 1)
    col = np.where(inside, u, 0).astype(np.int64)
    row = np.where(inside, v, 0).astype(np.int64)
    return row, col, inside


class SimFlowDataset:
    """All pairs (i -> i+1) of the given simulated sequences (default: every sequence with extras), in order.

    `mode` is the sampling rule (sample.PointSampler): "val" (fixed, seed 0, the default) or "train" (random draws
    seeded by `seed`; None: OS entropy).
    """

    def __init__(
        self,
        root: str | Path,
        sequences: list[str] | None = None,
        config: SimFlowConfig = SimFlowConfig(),
        mode: SamplingMode = "val",
        seed: int | None = None,
    ):
        self.root = Path(root)
        self.config = config
        self.sampler = PointSampler(config.sampling, mode, seed)
        extras = self.root / "extras"
        if not extras.is_dir():
            raise DvloInputError(extras, "no scene-flow extras folder (write them with `dvlo simulate --with-flow`)")
        if sequences is None:
            sequences = sorted(p.name for p in extras.iterdir() if (p / "flow_2").is_dir())
            if not sequences:
                raise DvloInputError(extras, "no sequence holds scene-flow extras (extras/XX/flow_2/)")
        self.sequences: dict[str, KittiOdometrySequence] = {}
        self.pairs: list[tuple[str, int, dict[str, Path]]] = []
        for name in sequences:
            if not (extras / name).is_dir():
                raise DvloInputError(extras / name, f"sequence {name!r} has no scene-flow extras")
            seq = KittiOdometrySequence(self.root, name)
            if len(seq) < 2:
                raise DvloInputError(seq.dir / "velodyne", "a scene-flow pair needs at least 2 frames")
            self.sequences[name] = seq
            self.pairs.extend((name, i, files) for i, files in enumerate(self._extras_files(extras / name, seq)))

    @staticmethod
    def _extras_files(folder: Path, seq: KittiOdometrySequence) -> list[dict[str, Path]]:
        """The extras of pairs 0..n−2, all checked present now so a long run cannot stop half-way for a gap."""
        out = []
        listing = {}
        for key in EXTRAS:
            sub = folder / key
            if not sub.is_dir():
                raise DvloInputError(sub, "scene-flow extras folder not found")
            listing[key] = {p.name for p in sub.iterdir()}
        for scan in seq.scan_paths[:-1]:
            files = {}
            for key in EXTRAS:
                fname = scan.stem + _SUFFIX.get(key, ".npy")
                if fname not in listing[key]:
                    raise DvloInputError(folder / key / fname, f"missing: pair {scan.stem} needs it")
                files[key] = folder / key / fname
            out.append(files)
        return out

    def __len__(self) -> int:
        return len(self.pairs)

    def pair_name(self, i: int) -> str:
        name, frame, _ = self.pairs[i]
        return f"{name}/{self.sequences[name].scan_paths[frame].stem}"

    def __getitem__(self, i: int) -> FlowSample:
        if not 0 <= i < len(self.pairs):
            raise IndexError(i)
        name, frame, files = self.pairs[i]
        seq, cfg = self.sequences[name], self.config
        image1, image2 = seq.image(frame), seq.image(frame + 1)
        scan1, scan2 = seq.scan(frame)[:, :3], seq.scan(frame + 1)[:, :3]  # [N, 3], [M, 3] velodyne frame
        h, w = image1.shape[:2]
        depth = _load(files["depth_2"], "depth map", (h, w), (np.floating,))  # [H, W]
        flow2d = _load(files["flow_2"], "optical flow", (h, w, 2), (np.floating,))  # [H, W, 2]
        occ2d = read_occlusion_png(files["flow_occ_2"])  # [H, W]
        if occ2d.shape != (h, w):
            raise DvloInputError(files["flow_occ_2"], f"size {occ2d.shape[1]}x{occ2d.shape[0]}, image is {w}x{h}")
        flow_velo = _load(files["scene_flow"], "scene flow", (len(scan1), 3), (np.floating,))  # [N, 3]
        moving = _load(files["moving"], "moving mask", (len(scan1),), (np.bool_, np.integer)).astype(bool)
        if image2.shape != image1.shape:
            raise DvloInputError(seq.image_paths[frame + 1], f"size differs from frame {frame}'s {w}x{h}")

        K, R, t = camera_from_velo(seq.calib.P2, seq.calib.Tr)
        pc1 = (scan1.astype(np.float64) @ R.T + t).astype(np.float32)  # [N, 3] camera-2 frame of time i
        pc2 = (scan2.astype(np.float64) @ R.T + t).astype(np.float32)  # [M, 3] camera-2 frame of time i+1
        flow3d = (flow_velo.astype(np.float64) @ R.T).astype(np.float32)  # [N, 3] the translation cancels
        row1, col1, seen1 = project(pc1, K, h, w)
        _, _, seen2 = project(pc2, K, h, w)
        _, _, target_seen = project(pc1 + flow3d, K, h, w)
        with np.errstate(invalid="ignore"):
            keep1 = seen1 & (pc1[:, 2] < cfg.max_depth) & np.isfinite(pc1 + flow3d).all(axis=1)
            keep2 = seen2 & (pc2[:, 2] < cfg.max_depth) & np.isfinite(pc2).all(axis=1)
        valid1, valid2 = np.flatnonzero(keep1), np.flatnonzero(keep2)
        for path, valid in ((seq.scan_paths[frame], valid1), (seq.scan_paths[frame + 1], valid2)):
            if len(valid) == 0:
                raise DvloInputError(path, f"no point in view of image_2 closer than {cfg.max_depth} m")
        idx1, idx2 = self.sampler.choose(i, valid1, valid2)

        occ3d = occ2d[row1, col1] | ~target_seen  # [N]
        valid2d = flow2d_valid_mask(flow2d) & (depth > 0)
        return FlowSample(
            name=self.pair_name(i),
            image1=image1,
            image2=image2,
            pc1=pc1[idx1],
            pc2=pc2[idx2],
            flow3d=flow3d[idx1],
            occ3d=occ3d[idx1],
            flow2d=np.where(np.isfinite(flow2d), flow2d, 0.0).astype(np.float32),
            flow2d_valid=valid2d,
            occ2d=occ2d,
            K=K,
            moving=moving[idx1],
        )


def _load(path: Path, what: str, shape: tuple[int, ...], kinds: tuple) -> np.ndarray:
    a = read_npy(path, what)
    if a.shape != shape:
        raise DvloInputError(path, f"{what} has shape {list(a.shape)}, expected {list(shape)}")
    if not any(np.issubdtype(a.dtype, k) for k in kinds):
        raise DvloInputError(path, f"{what} has dtype {a.dtype}")
    return a
