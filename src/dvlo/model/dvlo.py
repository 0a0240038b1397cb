"""DVLO: the wiring of the network (paper Fig. 2, spec architecture.md §1-§6).

`DVLO.forward(source, target)` = `estimate(encode(source), encode(target))`:
- `encode(frame)` runs once per frame: range image, point branch and image branch, then local and global fusion
  at every level. Its output is all that the pose estimation needs of that frame, so the streaming API
  (`dvlo.odometry.Odometry`) encodes each frame once and keeps the previous frame's features.
- `estimate(f1, f2)` predicts the pose mapping LiDAR points of f1 (frame i, source) into f2 (frame i−1, target):
  cost volume at l2, coarse pose at l3, then refinement at l2, l1, l0. It returns the four poses l0..l3.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor, nn

from dvlo.geometry import CylindricalGrid, se3_from_qt
from dvlo.model.config import DVLOConfig
from dvlo.model.cost_volume import AttentiveCostVolume
from dvlo.model.global_fuser import build_global_fuser
from dvlo.model.image_pyramid import ImagePyramid
from dvlo.model.inputs import FrameBatch, range_image_inputs
from dvlo.model.local_fuser import build_local_fuser
from dvlo.model.loss import DVLOLoss
from dvlo.model.pose_head import PoseHead, weighted_embedding
from dvlo.model.set_conv import PointLevel, PointPyramid, SetConv, shared_mlp
from dvlo.model.set_upconv import SetUpConv
from dvlo.model.warping import compose_refinement, warp_level


@dataclass
class PoseOutput:
    """The pose estimates, finest first: index 0 is l0 (the prediction), 3 the coarse l3 pose. After an early exit
    (`DVLO.estimate(finest_level=l)`) there are 4 − l of them and index 0 is level l."""

    quats: list[Tensor]  # 4 × [B, 4] unit quaternions (w, x, y, z)
    trans: list[Tensor]  # 4 × [B, 3] m

    @property
    def matrix(self) -> Tensor:
        """The finest prediction as `[B, 4, 4]`: maps LiDAR points of frame i into frame i−1."""
        return se3_from_qt(self.quats[0], self.trans[0])


def check_finest_level(level: int) -> None:
    """The early exit's level must be one of the four pose levels (0 = the paper's full refinement)."""
    if not 0 <= level <= 3:
        raise ValueError(f"finest_level must be 0..3, not {level}")


class RefineLevel(nn.Module):
    """One refinement step at level l (spec §6): warp, re-project, cost volume, set upconv, new E and M, compose."""

    def __init__(self, cfg: DVLOConfig, level: int, point_ch: int, emb: int):
        super().__init__()
        seed = cfg.neighbor_seed + 100 * (level + 1)
        self.grid: CylindricalGrid = cfg.level_grids[level]
        self.cost_volume = AttentiveCostVolume(
            point_ch, point_ch, cfg.cv_refine_windows[level], cfg.cv_refine_k, cfg.cv_mlp, cfg.cv_attn_mlp,
            cfg.cv_stage2_window, cfg.cv_stage2_k, cfg.cv_stage2_radius[level], seed, cfg.cv_knn_max_dist,
        )
        up = dict(window=cfg.upconv_window, k=cfg.upconv_k, radius=cfg.upconv_radius[level], mlp=cfg.upconv_mlp,
                  mlp2=cfg.upconv_mlp2)
        stride = cfg.point_strides[level + 1]  # from this level's grid to the next coarser one
        self.up_embedding = SetUpConv(emb, point_ch, stride, seed=seed + 1, **up)
        self.up_mask = SetUpConv(emb, point_ch, stride, seed=seed + 2, **up)
        self.embedding_mlp = shared_mlp(point_ch + 2 * emb, cfg.mask_mlp)  # E^l = MLP([f1_warp, CV^l, up(E)])
        self.mask_mlp = shared_mlp(point_ch + 2 * emb, cfg.mask_mlp)  # M^l = MLP([f1_warp, CV^l, up(M)])
        self.head = PoseHead(emb, cfg.head_hidden, cfg.head_dropout, cfg.head_init)

    def forward(
        self, f1: PointLevel, f2: PointLevel, coarse: PointLevel, coarse_mask: Tensor, q: Tensor, t: Tensor
    ) -> tuple[Tensor, Tensor, PointLevel, Tensor]:
        warped = warp_level(f1, q, t, self.grid)  # f1 at this level, moved by the current pose, on its grid
        cost = self.cost_volume(warped, f2)  # [B, 64, H, W]
        nbrs = self.up_embedding.neighbours(coarse, warped)  # one neighbour search for both upconvs
        up_e = self.up_embedding(coarse, coarse.feat, warped, nbrs)  # [B, 64, H, W]
        up_m = self.up_mask(coarse, coarse_mask, warped, nbrs)  # [B, 64, H, W]
        embedding = self.embedding_mlp(torch.cat((warped.feat, cost, up_e), 1))  # [B, 64, H, W]
        mask = self.mask_mlp(torch.cat((warped.feat, cost, up_m), 1))  # [B, 64, H, W] (logits)
        dq, dt = self.head(weighted_embedding(embedding, mask, warped.valid))
        q, t = compose_refinement(dq, dt, q, t)  # paper eq. 12-13
        return q, t, PointLevel(warped.xyz, warped.valid, embedding), mask


# The range image is built from a scan of any size N, so torch.compile would recompile it for every scan; it runs
# eagerly, and compiled code starts at the grid, whose shape the config fixes.
_range_image = torch.compiler.disable(range_image_inputs)


class DVLO(nn.Module):
    """Deep visual-LiDAR odometry with local-to-global fusion. Never mutates its (frozen) config."""

    def __init__(self, config: DVLOConfig | None = None):
        super().__init__()
        cfg = config if config is not None else DVLOConfig.paper()
        self.config = cfg
        self.fused = cfg.modality == "fused"
        self.point_branch = PointPyramid(
            cfg.point_strides, cfg.point_windows, cfg.point_k, cfg.point_radius, cfg.point_mlps, cfg.neighbor_seed
        )
        D = self.point_branch.channels  # point channels per level
        if self.fused:  # lidar-only has no image branch at all (not even unused weights)
            self.image_branch = ImagePyramid(cfg.image_channels, second_form=cfg.image_block_second)
            self.local_fusers = nn.ModuleList(
                build_local_fuser(cfg.local_fusion, c, r) for c, r in zip(cfg.image_channels, cfg.local_regions)
            )
            self.global_fusers = nn.ModuleList(
                build_global_fuser(cfg.global_fusion, d, c, cfg.gated_image_conv) for d, c in zip(D, cfg.image_channels)
            )
        E = cfg.cv_mlp[-1]  # embedding width (64)
        self.cost_volume = AttentiveCostVolume(
            D[2], D[2], cfg.cv_first_window, cfg.cv_first_k, cfg.cv_mlp, cfg.cv_attn_mlp,
            cfg.cv_stage2_window, cfg.cv_stage2_k, cfg.cv_stage2_radius[2], cfg.neighbor_seed + 50, cfg.cv_knn_max_dist,
        )
        self.coarse_embedding = SetConv(
            E, cfg.coarse_mlp, cfg.coarse_window, cfg.point_strides[3], cfg.coarse_k, cfg.coarse_radius,
            cfg.neighbor_seed + 60,
        )
        self.coarse_mask = shared_mlp(D[3] + E, cfg.mask_mlp)  # M = MLP([F1_l3, E_l3]) (paper eq. 9)
        self.coarse_head = PoseHead(E, cfg.head_hidden, cfg.head_dropout, cfg.head_init)
        self.refinement = nn.ModuleList(RefineLevel(cfg, level, D[level], E) for level in (2, 1, 0))
        self.loss = DVLOLoss(cfg.loss_level_weights, cfg.k_x_init, cfg.k_q_init, cfg.loss_quat_sign)

    # ------------------------------------------------------------------------------------------------ stages
    def encode(self, frame: FrameBatch) -> list[PointLevel]:
        """One frame -> its globally fused point features F_G at l0..l3 (spec §1-§5)."""
        cfg = self.config
        grid = frame.grid if frame.grid is not None else _range_image(frame, cfg)  # + (u', v'), fusion mask (§1)
        image_feats = self.image_branch(frame.image) if self.fused else None  # 4 × [B, C_l, H_I, W_I] (§3)
        levels: list[PointLevel] = []
        xyz, valid, feat = grid.xyz, grid.valid, None
        for l, set_conv in enumerate(self.point_branch.levels):
            level = set_conv(xyz, valid, feat)  # point branch (§2): F_P [B, D, H_l, W_l]
            if self.fused:
                sh, sw = cfg.level_strides[l]
                uv, fusable = grid.uv[:, ::sh, ::sw], grid.fusable[:, ::sh, ::sw]  # [B, H_l, W_l, 2], [B, H_l, W_l]
                f_l = self.local_fusers[l](image_feats[l], uv, fusable, cfg.image_hw)  # local fusion (§4)
                if cfg.placement == "point":  # §4.6: non-fusable pixels keep F_P (public code)
                    f_l = torch.where(fusable[:, None], f_l, level.feat)
                fused = self.global_fusers[l](level.feat, f_l, fusable)  # global fusion (§5): F_G
                level = PointLevel(level.xyz, level.valid, fused * level.valid[:, None].to(fused.dtype))
            levels.append(level)
            xyz, valid, feat = level.xyz, level.valid, level.feat  # F_G feeds the next level
        return levels

    def estimate(self, f1: list[PointLevel], f2: list[PointLevel], finest_level: int = 0) -> PoseOutput:
        """Pose of f1 (frame i) in f2 (frame i−1) from their encodings (spec §6).

        `finest_level` > 0 stops the refinement early (an inference-time speed option, not the paper's): the
        output then holds levels finest_level..3 and `matrix` is the pose of level `finest_level`. Every level's
        pose is trained by the multi-level loss, so the early exit needs no retraining. The l0 refinement is a third
        of the paper network's CPU time (at 2 threads, 122 of 183 ms without it), but it is where a checkpoint
        that measures the motion gets most of its accuracy (`benchmarks/motion_probe.py` reports each level's
        error; docs/performance-log.md, "Early exit at l1").
        """
        check_finest_level(finest_level)
        cost = self.cost_volume(f1[2], f2[2])  # cost volume at l2, no warp: [B, 64, H2, W2]
        coarse = self.coarse_embedding(f1[2].xyz, f1[2].valid, cost)  # E at l3 on f1's unwarped l3 grid
        mask = self.coarse_mask(torch.cat((f1[3].feat, coarse.feat), 1))  # [B, 64, H3, W3] logits
        q, t = self.coarse_head(weighted_embedding(coarse.feat, mask, coarse.valid))  # coarse pose at l3
        quats, trans = [q], [t]
        for level, refine in zip((2, 1, 0), self.refinement):  # refinement l2 -> l1 -> l0
            if level < finest_level:
                break
            q, t, coarse, mask = refine(f1[level], f2[level], coarse, mask, q, t)
            quats.insert(0, q)
            trans.insert(0, t)
        return PoseOutput(quats, trans)

    def forward(
        self, source: FrameBatch, target: FrameBatch, return_levels: bool = False
    ) -> PoseOutput | tuple[PoseOutput, list[PointLevel], list[PointLevel]]:
        """source = frame i (f1), target = frame i−1 (f2); the two encoders share their weights.

        `return_levels` also returns both encodings (for a loss on the features, `dvlo.train.match_loss`); through
        `forward`, so that DistributedDataParallel sees every use of the weights.
        """
        f1, f2 = self.encode(source), self.encode(target)
        out = self.estimate(f1, f2)
        return (out, f1, f2) if return_levels else out

    def compute_loss(self, out: PoseOutput, T_gt: Tensor) -> tuple[Tensor, dict[str, float]]:
        """Multi-level loss (§7) against T_gt `[B, 4, 4]` (frame i -> i−1, LiDAR frame)."""
        return self.loss(out.quats, out.trans, T_gt)

    def set_static_shapes(self, on: bool = True) -> "DVLO":
        """Static shapes (for torch.compile and CUDA graphs): every tensor's shape after the range image is fixed by
        the config and the batch, except the Local Fuser's per-region table, whose K is rounded up to a power of two.

        The same numbers as the default path, which in eval computes only the valid centres of the cost volumes
        and set upconvs and only the fusable pixels of the Local Fuser: fewer rows, faster in eager, but a shape
        per frame. The scan's own size (N points) is handled before: the range image stage is never compiled.
        """
        for m in self.modules():
            if hasattr(m, "static_shapes"):
                m.static_shapes = on
        return self

    @torch.no_grad()
    def build_tables(self, device: torch.device | str = "cpu") -> None:
        """Run the network once, eagerly, on a pair of empty frames, so that its constant neighbour tables
        (`dvlo.model.neighbors`) exist before torch.compile traces it: compiled code then reads them as constants
        instead of building them. They depend only on the grids, not on the frames."""
        cfg, was_training = self.config, self.training
        Hp, Wp = cfg.image_hw
        empty = FrameBatch(
            points=torch.zeros(1, 1, 3, device=device), valid=torch.zeros(1, 1, dtype=torch.bool, device=device),
            image=torch.zeros(1, 3, Hp, Wp, device=device) if self.fused else None,
            image_hw=torch.tensor([[Hp, Wp]], dtype=torch.float32, device=device),
            P2=torch.eye(3, 4, device=device)[None], Tr=torch.eye(4, device=device)[None],
        )
        try:
            f = self.eval().encode(empty)
            self.estimate(f, f)
        finally:
            self.train(was_training)

    def param_groups(self, weight_decay: float) -> list[dict]:
        """Adam parameter groups: k_x, k_q out of weight decay unless `decay_loss_weights` (§7)."""
        loss_params = list(self.loss.parameters())
        ids = {id(p) for p in loss_params}
        rest = [p for p in self.parameters() if id(p) not in ids]
        wd_loss = weight_decay if self.config.decay_loss_weights else 0.0
        return [{"params": rest, "weight_decay": weight_decay}, {"params": loss_params, "weight_decay": wd_loss}]


__all__ = ["DVLO", "PoseOutput", "RefineLevel", "check_finest_level"]
