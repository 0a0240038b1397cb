"""The DVLO model configuration: every size, window, radius, K, MLP width and loss weight of spec architecture.md.

Per-level tuples are ordered l0, l1, l2, l3 (finest first) everywhere, loss weights included. The paper values are
the defaults (`DVLOConfig.paper()`); `DVLOConfig.small()` is the CPU-training preset. The config is frozen:
modules read it, never change it. It round-trips through `to_dict()` / `from_dict()` and JSON.
"""

from __future__ import annotations

import json
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, model_validator

from dvlo.geometry import CylindricalGrid, FusionBox

Pair = tuple[int, int]


class DVLOConfig(BaseModel):
    """DVLO network, inputs and loss (spec architecture.md §1-§7)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    # ---- §1 inputs -------------------------------------------------------------------------------------------
    grid_hw: Pair = (64, 1800)  # cylindrical pseudo image H×W: 64 beams × 0.2° azimuth bins
    fov_up_deg: float = 2.0  # vertical field of view of the HDL-64E, top
    fov_down_deg: float = -24.8  # ... and bottom
    row_mode: Literal["fixed", "literal"] = "fixed"  # §1: "fixed" v = H−1−floor(..) lines up the grids; "literal"
    max_radius_xy: float | None = 30.0  # §1: points with sqrt(x²+y²) above this are dropped, in every forward
    image_scale: float = 1.0  # images are resized by this factor before padding (P2 scaled to match); the
    # small preset uses 0.5 so that a 376×1241 KITTI frame fits 192×648 whole instead of being cropped
    image_hw: Pair = (384, 1296)  # padded image size (bottom/right). Paper text says 384×1280, but that gives a
    # 64×214 l0 map that the 8×8 region fold does not divide; the public code's 384×1296 does (§3)
    fusion_box: tuple[float, float, float, float, float, float] | None = (-40.0, 40.0, -1.0, 3.0, 0.0, 70.4)
    # §1: camera-frame box x∈[−40,40], y∈[−1,3], z∈[0,70.4] m of fusable points; None disables it

    # ---- §2 point branch (projection-aware set conv), l0..l3 -----------------------------------------------
    point_strides: tuple[Pair, Pair, Pair, Pair] = ((4, 8), (2, 2), (2, 2), (1, 2))  # grids 16×225 … 4×29
    point_windows: tuple[Pair, Pair, Pair, Pair] = ((9, 15), (7, 11), (5, 9), (5, 9))  # kh×kw neighbour windows
    point_k: tuple[int, int, int, int] = (32, 32, 16, 16)  # random neighbours kept per centre
    point_radius: tuple[float, float, float, float] = (0.75, 3.0, 6.0, 12.0)  # m
    point_mlps: tuple[tuple[int, ...], ...] = ((8, 8, 16), (16, 16, 32), (32, 32, 64), (64, 64, 128))

    # ---- §3 image branch -----------------------------------------------------------------------------------
    image_channels: tuple[int, int, int, int] = (16, 32, 64, 128)  # conv pyramid channels, = point channels
    # Each block's second conv3×3: "bn_relu" (ours) follows it with BN + ReLU, so every image feature is ≥ 0;
    # "conv" (the spec's and the public code's BasicBlock) stops after the conv (with a bias), features signed.
    image_block_second: Literal["bn_relu", "conv"] = "bn_relu"

    # ---- §4-5 fusion and ablations -------------------------------------------------------------------------
    modality: Literal["fused", "lidar-only"] = "fused"  # lidar-only: no image branch at all, F_G = F_P
    local_fusion: Literal["cluster", "attention", "conv", "none"] = "cluster"  # §4 Local Fuser (paper: cluster)
    global_fusion: Literal["adaptive", "gated", "none"] = "adaptive"  # §5: paper's adaptive / public code's gated
    placement: Literal["zeros", "point"] = "zeros"  # §4.6: non-fusable pixels of F_L hold zeros / keep F_P
    local_regions: tuple[Pair, Pair, Pair, Pair] = ((8, 8), (4, 4), (2, 2), (1, 1))  # §4.3 region folds per level
    # "gated" only: the public code also runs a 1×1 conv (C -> C, no activation) on F_L before its alignment; we
    # drop it by default (it composes linearly with the alignment conv, so it adds parameters, not expressiveness).
    gated_image_conv: bool = False

    # ---- §6 cost volume, coarse pose, refinement -----------------------------------------------------------
    cv_mlp: tuple[int, ...] = (128, 64, 64)  # h = MLP([geo, f1_p, f2_q])
    cv_attn_mlp: tuple[int, ...] = (128, 64)  # attention weights, both stages
    cv_first_window: Pair = (5, 35)  # first (unwarped) l2 cost volume: window in f2
    cv_first_k: int = 32  # ... and its K_q
    # Stage-1 kNN of every cost volume: f2 points farther than this (m) from the f1 point are not neighbours. None:
    # no cap (ours); the public code caps at 100 m, which no pair within max_radius_xy = 30 m can reach.
    cv_knn_max_dist: float | None = None
    cv_refine_windows: tuple[Pair, Pair, Pair] = ((11, 41), (7, 25), (5, 15))  # refinement windows at l0, l1, l2
    cv_refine_k: int = 6  # K_q of the refinement cost volumes
    cv_stage2_window: Pair = (3, 5)  # stage-2 (within f1) window
    cv_stage2_k: int = 4  # stage-2 random neighbours
    cv_stage2_radius: tuple[float, float, float] = (1.0, 2.0, 4.5)  # m, at l0, l1, l2
    coarse_window: Pair = (5, 9)  # set conv taking the l2 cost volume down to l3
    coarse_k: int = 16
    coarse_radius: float = 12.0  # m
    coarse_mlp: tuple[int, ...] = (128, 64, 64)
    mask_mlp: tuple[int, ...] = (128, 64)  # embedding-mask MLP, and the E^l / M^l MLPs of the refinement
    upconv_window: Pair = (7, 15)  # set upconv window in the coarser grid
    upconv_k: int = 8
    upconv_radius: tuple[float, float, float] = (3.0, 6.0, 9.0)  # m, into l0, l1, l2
    upconv_mlp: tuple[int, ...] = (128, 64)  # on [Δxyz, coarse feature], before the max over K
    upconv_mlp2: tuple[int, ...] = (64,)  # after concatenating the dense f1 features
    head_hidden: int = 256  # FC 64→256 of the pose head
    head_dropout: float = 0.5  # dropout, drawn separately for the q and t branches
    # Initial pose head: "identity" (ours; the spec is silent) starts every head at q = (1, 0, 0, 0), t = 0 with
    # small output weights, so an untrained network's first warps are small; "default" is PyTorch's Linear init,
    # as the public code has.
    head_init: Literal["identity", "default"] = "identity"

    # ---- §7 loss -------------------------------------------------------------------------------------------
    loss_level_weights: tuple[float, float, float, float] = (0.2, 0.4, 0.8, 1.6)  # l0..l3 (paper: 1.6 at l3)
    k_x_init: float = 0.0  # learnable translation loss scale
    k_q_init: float = -2.5  # learnable rotation loss scale
    decay_loss_weights: bool = False  # public code applies Adam weight decay to k_x, k_q; we keep them out (§7)
    # L_q compares q_gt with "nearest": the predicted q or −q, whichever is nearer (ours: one rotation, one loss);
    # "as_predicted": q itself, as the paper's eq. 14 and the spec write it.
    loss_quat_sign: Literal["nearest", "as_predicted"] = "nearest"

    # ---- misc ----------------------------------------------------------------------------------------------
    neighbor_seed: int = 0  # seed of the fixed slot order used by random-K selection in eval (deterministic)

    @model_validator(mode="after")
    def _check(self) -> "DVLOConfig":
        if len(self.point_mlps) != 4:
            raise ValueError("point_mlps needs one MLP per level (4)")
        if self.modality == "fused" and tuple(m[-1] for m in self.point_mlps) != tuple(self.image_channels):
            raise ValueError(f"image_channels {self.image_channels} must equal the point channels per level")
        emb = self.cv_mlp[-1]
        for name in ("cv_attn_mlp", "coarse_mlp", "mask_mlp", "upconv_mlp2"):
            if getattr(self, name)[-1] != emb:
                raise ValueError(f"{name} must end in the embedding width {emb}")
        if not 0 < self.image_scale <= 1:
            raise ValueError("image_scale must be in (0, 1]")
        if min(self.grid_hw) < 1 or min(self.image_hw) < 1:
            raise ValueError("grid_hw and image_hw must be positive")
        return self

    # ---- derived -------------------------------------------------------------------------------------------
    @property
    def grid(self) -> CylindricalGrid:
        """The full-resolution range-image grid."""
        return CylindricalGrid(self.grid_hw[0], self.grid_hw[1], self.fov_up_deg, self.fov_down_deg, self.row_mode)

    @property
    def level_hw(self) -> tuple[Pair, ...]:
        """Grid size of each level l0..l3 (strided indexing: ceil(H / s))."""
        h, w = self.grid_hw
        out = []
        for sh, sw in self.point_strides:
            h, w = -(-h // sh), -(-w // sw)
            out.append((h, w))
        return tuple(out)

    @property
    def level_grids(self) -> tuple[CylindricalGrid, ...]:
        """The cylindrical grid of each level l0..l3: the full grid's field of view at the level's size (what
        warping re-projects onto)."""
        return tuple(self.grid.scaled(*hw) for hw in self.level_hw)

    @property
    def level_strides(self) -> tuple[Pair, ...]:
        """Cumulative stride of each level relative to the full grid (a level pixel is grid pixel (h·S_h, w·S_w))."""
        sh, sw, out = 1, 1, []
        for a, b in self.point_strides:
            sh, sw = sh * a, sw * b
            out.append((sh, sw))
        return tuple(out)

    @property
    def box(self) -> FusionBox | None:
        b = self.fusion_box
        return None if b is None else FusionBox((b[0], b[1]), (b[2], b[3]), (b[4], b[5]))

    # ---- presets and serialisation -------------------------------------------------------------------------
    @classmethod
    def paper(cls, **changes: Any) -> "DVLOConfig":
        """The paper's network (spec defaults)."""
        return cls(**changes)

    @classmethod
    def small(cls, **changes: Any) -> "DVLOConfig":
        """A CPU-trainable preset: half the grid and image resolution, half the channels, fewer neighbours.

        - grid 32×900 (every second beam and azimuth bin), images halved (376×1241 -> 188×620) and padded to
          192×648 (image maps 32×108 … 4×14);
        - channels 8/16/32/64 per level with two-layer point MLPs, 32-wide cost/embedding MLPs (pose head 128);
        - K halved (16/16/8/8, cost volume 16 first, 4 refine) and windows narrowed in proportion to the coarser
          azimuth bins; radii doubled at l0/l1 because neighbouring points are about twice as far apart.
        Measured: ~5.7 training pairs/s at batch 4 on one core of the 2-core CI machine (real KITTI frames);
        an eval step ~0.1 s. Every window, stride and fold stays valid, so all ablations run on it.
        """
        base: dict[str, Any] = dict(
            grid_hw=(32, 900),
            image_scale=0.5,
            image_hw=(192, 648),
            point_windows=((5, 9), (5, 9), (3, 7), (3, 7)),
            point_k=(16, 16, 8, 8),
            point_radius=(1.5, 4.0, 8.0, 16.0),
            point_mlps=((8, 8), (16, 16), (32, 32), (64, 64)),
            image_channels=(8, 16, 32, 64),
            cv_mlp=(64, 32, 32),
            cv_attn_mlp=(64, 32),
            cv_first_window=(3, 19),
            cv_first_k=16,
            cv_refine_windows=((7, 21), (5, 13), (3, 9)),
            cv_refine_k=4,
            cv_stage2_radius=(2.0, 4.0, 6.0),
            coarse_window=(3, 7),
            coarse_k=8,
            coarse_mlp=(64, 32),
            mask_mlp=(64, 32),
            upconv_window=(5, 9),
            upconv_k=6,
            upconv_mlp=(64, 32),
            upconv_mlp2=(32,),
            head_hidden=128,
        )
        base.update(changes)
        return cls(**base)

    def replace(self, **changes: Any) -> "DVLOConfig":
        """A validated copy with some fields changed (the config itself is never mutated)."""
        return type(self)(**{**self.to_dict(), **changes})

    def to_dict(self) -> dict[str, Any]:
        return self.model_dump()

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> "DVLOConfig":
        return cls.model_validate(data)

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2)

    @classmethod
    def from_json(cls, text: str) -> "DVLOConfig":
        return cls.from_dict(json.loads(text))


PRESETS = {"paper": DVLOConfig.paper, "small": DVLOConfig.small}

__all__ = ["DVLOConfig", "PRESETS"]
