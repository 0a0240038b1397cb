"""The FlyingThings3D subset as CamLiFlow-style methods use it (spec data-formats.md, FlyingThings3D subset).

```
ROOT/{train,val}/image_clean/left/NNNNNNN.png
ROOT/{train,val}/disparity/left/NNNNNNN.pfm
ROOT/{train,val}/disparity_change/left/into_future/NNNNNNN.pfm
ROOT/{train,val}/flow/left/into_future/NNNNNNN.flo   (or .pfm)
ROOT/{train,val}/flow_occlusions/left/into_future/NNNNNNN.png
```

Pairs: one pair per forward-flow file `flow/left/into_future/NNNNNNN.*`: frame NNNNNNN -> NNNNNNN+1. The subset
only has forward flow where the next frame belongs to the same scene, so these files are the pairs (the spec's
19,640 train and 3,824 val); every other file a pair needs is checked when the split is opened.

Building a pair (spec data-formats.md; CamLiFlow's preprocessing), with u, v the integer pixel indices:
- disparities (and disparity changes) are stored negated: negate on load;
- depth = f·b / (disp + 1e-5), X = (u − cx)·depth/f, Y = (v − cy)·depth/f: pc1 from disparity 1, pc2 from
  disparity 2, each with its own masks and its own sampling; pc2 is never pc1 + flow;
- target = pixel (u + du, v + dv) at disparity disp1 + disparity_change, back-projected; flow3d = target − pc1;
- masks: drop depth ≥ 35 m, then anything NaN (pc1 + flow3d for pc1, pc2 for pc2);
- 2D flow is invalid where |du| or |dv| ≥ 500 px, or ||flow|| ≥ 250 px;
- occlusion: channel 0 of the occlusion PNG > 1, per pixel, and per pc1 point at its pixel.

Depth is not clipped below: the subset's disparities are positive. A non-positive depth would pass the 35 m cut,
as it does in the reference preprocessing.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from dvlo.data.kitti import read_image
from dvlo.errors import DvloInputError
from dvlo.flow.io import read_flow, read_occlusion_png, read_pfm
from dvlo.flow.sample import FlowSample, PointSampler, SamplingConfig, SamplingMode, flow2d_valid_mask

IMAGES = Path("image_clean/left")
DISPARITY = Path("disparity/left")
DISPARITY_CHANGE = Path("disparity_change/left/into_future")
FLOW = Path("flow/left/into_future")
OCCLUSION = Path("flow_occlusions/left/into_future")


@dataclass(frozen=True)
class ThingsConfig:
    """Camera and masks of the FlyingThings3D subset (spec data-formats.md); defaults are the spec's numbers."""

    f: float = 1050.0  # focal length (px), both axes
    cx: float = 479.5  # principal point (px): the centre of a 960-px-wide image
    cy: float = 269.5  # principal point (px): the centre of a 540-px-high image
    baseline: float = 1.0  # stereo baseline of the disparities (scene units, treated as m)
    max_depth: float = 35.0  # points at depth >= this are dropped (spec: "Drop points with depth ≥ 35 m")
    sampling: SamplingConfig = SamplingConfig()  # 8192 per cloud, 32768 stored in training, val seed 0

    @property
    def K(self) -> np.ndarray:
        return np.array([[self.f, 0.0, self.cx], [0.0, self.f, self.cy], [0.0, 0.0, 1.0]])


def disparity_to_points(disp: np.ndarray, cfg: ThingsConfig, flow: np.ndarray | None = None) -> np.ndarray:
    """Back-project a disparity map `[H, W]` to points `[H, W, 3]` (m), optionally at pixels moved by `flow`.

    depth = f·b/(disp + 1e-5); X = (u + du − cx)·depth/f; Y = (v + dv − cy)·depth/f with u, v integer indices.
    """
    h, w = disp.shape
    depth = cfg.f * cfg.baseline / (disp.astype(np.float64) + 1e-5)  # [H, W]
    u = np.arange(w, dtype=np.float64)[None, :]  # [1, W]
    v = np.arange(h, dtype=np.float64)[:, None]  # [H, 1]
    if flow is not None:
        u = u + flow[..., 0]  # [H, W]
        v = v + flow[..., 1]
    x = (u - cfg.cx) * depth / cfg.f
    y = (v - cfg.cy) * depth / cfg.f
    return np.stack(np.broadcast_arrays(x, y, depth), axis=-1).astype(np.float32)  # [H, W, 3]


@dataclass
class ThingsClouds:
    """Full-resolution clouds of one pair, before sampling (row-major pixel order)."""

    pc1: np.ndarray  # [H·W, 3] from disparity 1
    flow3d: np.ndarray  # [H·W, 3] target − pc1
    valid1: np.ndarray  # [V1] int64 pixel indices kept for pc1 (depth < max_depth, nothing NaN)
    pc2: np.ndarray  # [H·W, 3] from disparity 2
    valid2: np.ndarray  # [V2] int64 pixel indices kept for pc2


def build_clouds(
    disp1: np.ndarray, disp2: np.ndarray, disp_change: np.ndarray, flow2d: np.ndarray, cfg: ThingsConfig
) -> ThingsClouds:
    """Points and scene flow from (already un-negated) disparities and optical flow (spec data-formats.md)."""
    pc1 = disparity_to_points(disp1, cfg).reshape(-1, 3)  # [HW, 3]
    target = disparity_to_points(disp1 + disp_change, cfg, flow=flow2d).reshape(-1, 3)  # [HW, 3]
    flow3d = target - pc1
    pc2 = disparity_to_points(disp2, cfg).reshape(-1, 3)
    with np.errstate(invalid="ignore"):
        keep1 = (pc1[:, 2] < cfg.max_depth) & np.isfinite(pc1 + flow3d).all(axis=1)
        keep2 = (pc2[:, 2] < cfg.max_depth) & np.isfinite(pc2).all(axis=1)
    return ThingsClouds(pc1, flow3d, np.flatnonzero(keep1), pc2, np.flatnonzero(keep2))


class FlyingThings3DSubset:
    """One split of the FlyingThings3D subset as `FlowSample`s; the layout is checked when it is opened.

    `mode` is the sampling rule (sample.PointSampler): "train" (random draws) for the train split and "val" (fixed,
    seed 0) otherwise, unless given; evaluation passes "val". `seed` seeds the training draws (None: OS entropy).
    """

    def __init__(
        self,
        root: str | Path,
        split: str = "val",
        config: ThingsConfig = ThingsConfig(),
        mode: SamplingMode | None = None,
        seed: int | None = None,
    ):
        self.root = Path(root)
        self.split = split
        self.config = config
        self.dir = self.root / split
        if not self.dir.is_dir():
            raise DvloInputError(self.dir, f"split folder not found (expected ROOT/{split}/{IMAGES}/... )")
        mode = mode if mode is not None else ("train" if split == "train" else "val")
        self.sampler = PointSampler(config.sampling, mode, seed)
        self.pairs = self._find_pairs()

    def _names(self, sub: Path, suffixes: tuple[str, ...]) -> dict[str, Path]:
        folder = self.dir / sub
        if not folder.is_dir():
            raise DvloInputError(
                folder, "folder not found (FlyingThings3D subset layout, see `dvlo flow evaluate --help`)"
            )
        out: dict[str, Path] = {}
        for p in sorted(folder.iterdir()):
            if p.suffix.lower() in suffixes and p.stem.isdigit():
                out.setdefault(p.stem, p)  # .flo sorts before .pfm: it wins where both exist
        return out

    def _find_pairs(self) -> list[dict[str, Path]]:
        images = self._names(IMAGES, (".png",))
        disps = self._names(DISPARITY, (".pfm",))
        changes = self._names(DISPARITY_CHANGE, (".pfm",))
        flows = self._names(FLOW, (".flo", ".pfm"))
        occs = self._names(OCCLUSION, (".png",))
        if not flows:
            raise DvloInputError(self.dir / FLOW, "no forward-flow files (NNNNNNN.flo or .pfm): no pairs")
        pairs = []
        for stem, flow in flows.items():
            nxt = f"{int(stem) + 1:0{len(stem)}d}"
            need = {
                "image1": (images, stem, IMAGES / f"{stem}.png"),
                "image2": (images, nxt, IMAGES / f"{nxt}.png"),
                "disp1": (disps, stem, DISPARITY / f"{stem}.pfm"),
                "disp2": (disps, nxt, DISPARITY / f"{nxt}.pfm"),
                "disp_change": (changes, stem, DISPARITY_CHANGE / f"{stem}.pfm"),
                "occ": (occs, stem, OCCLUSION / f"{stem}.png"),
            }
            pair = {"flow": flow}
            for key, (table, name, rel) in need.items():
                if name not in table:
                    raise DvloInputError(self.dir / rel, f"missing: pair {stem} -> {nxt} needs it")
                pair[key] = table[name]
            pairs.append(pair)
        return pairs

    def __len__(self) -> int:
        return len(self.pairs)

    def pair_name(self, i: int) -> str:
        return f"{self.split}/{self.pairs[i]['flow'].stem}"

    def __getitem__(self, i: int) -> FlowSample:
        if not 0 <= i < len(self.pairs):
            raise IndexError(i)
        p, cfg = self.pairs[i], self.config
        image1, image2 = read_image(p["image1"]), read_image(p["image2"])
        disp1 = -_read_map(p["disp1"])  # stored negated (spec data-formats.md, Reading the files)
        disp2 = -_read_map(p["disp2"])
        disp_change = -_read_map(p["disp_change"])
        flow2d = read_flow(p["flow"])  # [H, W, 2]
        occ2d = read_occlusion_png(p["occ"])  # [H, W]
        h, w = disp1.shape
        for key, a in (("image1", image1), ("image2", image2), ("disp2", disp2), ("disp_change", disp_change),
                       ("flow", flow2d), ("occ", occ2d)):
            if a.shape[:2] != (h, w):
                raise DvloInputError(p[key], f"size {a.shape[1]}x{a.shape[0]} differs from {p['disp1'].name}'s {w}x{h}")

        clouds = build_clouds(disp1, disp2, disp_change, flow2d, cfg)
        for key, valid in (("disp1", clouds.valid1), ("disp2", clouds.valid2)):
            if len(valid) == 0:
                raise DvloInputError(p[key], f"no valid points (all at depth >= {cfg.max_depth} m or NaN)")
        idx1, idx2 = self.sampler.choose(i, clouds.valid1, clouds.valid2)  # [n], [n] pixel indices

        valid2d = flow2d_valid_mask(flow2d)
        return FlowSample(
            name=self.pair_name(i),
            image1=image1,
            image2=image2,
            pc1=clouds.pc1[idx1],
            pc2=clouds.pc2[idx2],
            flow3d=clouds.flow3d[idx1],
            occ3d=occ2d.reshape(-1)[idx1],
            flow2d=np.where(np.isfinite(flow2d), flow2d, 0.0).astype(np.float32),
            flow2d_valid=valid2d,
            occ2d=occ2d,
            K=cfg.K,
        )


def _read_map(path: Path) -> np.ndarray:
    a = read_pfm(path)
    if a.ndim != 2:
        raise DvloInputError(path, "expected a single-channel PFM ('Pf'), found 3 channels ('PF')")
    return a
