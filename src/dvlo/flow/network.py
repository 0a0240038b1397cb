"""The camera-LiDAR scene-flow network: CamLiFlow's PWC form with DVLO's fusion (spec scene-flow.md).

`FlowCollate` turns `FlowSample`s into `FlowInputs` in the data loader (resize, pad, FPS); `SceneFlowNet.forward`
is the method: the two pyramids with fusion at every level, then coarse-to-fine decoding with fused cost volumes
and fused estimator features, then the full-resolution outputs.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from dvlo.flow.branch2d import Branch2D
from dvlo.flow.branch3d import Branch3D
from dvlo.flow.config import FlowNetConfig
from dvlo.flow.fusion import BiFusion, FrameGeometry
from dvlo.flow.ops import ParallelSpace, fps_order, gather, idw_interpolate, knn, pixel_uv, resize_flow
from dvlo.flow.sample import FlowSample


# ---------------------------------------------------------------------------------------------------- inputs
@dataclass
class FlowInputs:
    """A batch as the network sees it (built by `FlowCollate`)."""

    image1: Tensor  # [B, 3, Hp, Wp] float in [0, 1], resized by image_scale then zero-padded bottom/right
    image2: Tensor  # [B, 3, Hp, Wp]
    pc1: Tensor  # [B, N, 3] metric camera points of frame 1
    pc2: Tensor  # [B, N, 3] frame 2
    K: Tensor  # [B, 3, 3] intrinsics of the resized image
    fps1: Tensor  # [B, N / 2] long: FPS order of pc1 in the 3D space; level l is its first N / 2^(l+1)
    fps2: Tensor  # [B, N / 2] long: same for pc2
    image_hw: tuple[int, int]  # resized, unpadded image size (H, W)
    full_hw: tuple[int, int]  # the samples' original image size (H0, W0): outputs are given at this size
    flow2d: Tensor | None = None  # [B, 2, H0, W0] ground truth (training / evaluation)
    flow2d_valid: Tensor | None = None  # [B, H0, W0] bool
    flow3d: Tensor | None = None  # [B, N, 3] m

    @property
    def padded_hw(self) -> tuple[int, int]:
        return tuple(self.image1.shape[2:])

    def to(self, device) -> FlowInputs:
        return FlowInputs(**{f.name: (v.to(device) if isinstance(v, Tensor) else v)
                             for f in fields(self) for v in [getattr(self, f.name)]})


class FlowCollate:
    """`list[FlowSample]` -> `FlowInputs`: a DataLoader collate_fn, so FPS runs in the loader (spec Fast ops)."""

    def __init__(self, cfg: FlowNetConfig) -> None:
        self.cfg = cfg

    def __call__(self, samples: list[FlowSample]) -> FlowInputs:
        cfg = self.cfg
        h0, w0 = samples[0].image_size
        if any(s.image_size != (h0, w0) for s in samples):
            raise ValueError("a batch needs images of one size")
        n = len(samples[0].pc1)
        if any(len(s.pc1) != n or len(s.pc2) != n for s in samples):
            raise ValueError("a batch needs the same number of points in every cloud")
        if n // cfg.level_fraction[-1] < cfg.k_pointconv:
            need = cfg.k_pointconv * cfg.level_fraction[-1]
            raise ValueError(f"{n} points per cloud are too few for this network (it needs {need})")
        h, w = max(1, round(h0 * cfg.image_scale)), max(1, round(w0 * cfg.image_scale))
        m = cfg.image_multiple
        hp, wp = -(-h // m) * m, -(-w // m) * m

        def image(key: str) -> Tensor:
            x = torch.from_numpy(np.stack([getattr(s, key) for s in samples])).permute(0, 3, 1, 2)
            # contiguous: a channels-last float image crashes conv backward in this CPU torch build (segfault)
            x = x.float().div(255.0).contiguous()  # [B, 3, H0, W0]
            if (h, w) != (h0, w0):  # [B, 3, H, W]
                x = F.interpolate(x, size=(h, w), mode="bilinear", align_corners=False, antialias=True)
            return F.pad(x, (0, wp - w, 0, hp - h))  # [B, 3, Hp, Wp]

        K = torch.from_numpy(np.stack([s.K for s in samples])).float()  # [B, 3, 3]
        sx, sy = w / w0, h / h0
        K = K.clone()
        K[:, 0, 0] *= sx
        K[:, 1, 1] *= sy
        K[:, 0, 2] = (K[:, 0, 2] + 0.5) * sx - 0.5  # pixel centres at integers in both images
        K[:, 1, 2] = (K[:, 1, 2] + 0.5) * sy - 0.5
        pc1 = torch.from_numpy(np.stack([s.pc1 for s in samples])).float()  # [B, N, 3]
        pc2 = torch.from_numpy(np.stack([s.pc2 for s in samples])).float()
        space = ParallelSpace(K, (hp, wp), cfg.parallel_stride, cfg.parallel_space)
        n0 = n // cfg.level_fraction[0]  # level sizes follow the clouds' N (cfg.n_points is what data draws)
        q1, q2 = space.to_space(pc1).numpy(), space.to_space(pc2).numpy()
        fps1 = torch.from_numpy(np.stack([fps_order(q, n0) for q in q1]))  # [B, N/2]
        fps2 = torch.from_numpy(np.stack([fps_order(q, n0) for q in q2]))
        flow2d = torch.from_numpy(np.stack([s.flow2d for s in samples])).permute(0, 3, 1, 2).float()
        return FlowInputs(image("image1"), image("image2"), pc1, pc2, K, fps1, fps2, (h, w), (h0, w0), flow2d,
                          torch.from_numpy(np.stack([s.flow2d_valid for s in samples])),
                          torch.from_numpy(np.stack([s.flow3d for s in samples])).float())


# ---------------------------------------------------------------------------------------------------- outputs
@dataclass
class FlowOutput:
    """Predictions, finest first, for the multi-scale loss (spec Loss)."""

    flow2d: list[Tensor]  # [B, 2, H0, W0] px at the original image size: full (convex ×4 of 1/4), 1/8 .. 1/64
    flow3d: list[Tensor]  # [B, N_l, 3] m: all N points (IDW of the finest level), then levels 1 .. L-1
    index3d: list[Tensor | None]  # [B, N_l] indices into pc1 of each 3D output (None: all points, in order)


# ---------------------------------------------------------------------------------------------------- network
class SceneFlowNet(nn.Module):
    def __init__(self, cfg: FlowNetConfig) -> None:
        super().__init__()
        self.config = cfg
        self.branch2d = Branch2D(cfg)
        self.branch3d = Branch3D(cfg)
        c2, c3 = cfg.enc2d_channels[1:], cfg.enc3d_channels
        n_corr = (2 * cfg.corr_radius + 1) ** 2
        self.feature_fusion = nn.ModuleList(BiFusion(a, b, cfg) for a, b in zip(c2, c3))  # per level, both frames
        self.cost_fusion = nn.ModuleList(BiFusion(n_corr, cfg.cost3d_channels, cfg) for _ in c3)  # per level
        self.estimator_fusion = BiFusion(cfg.est2d_channels[-1], cfg.est3d_channels[-1], cfg)  # one, all levels

    def param_groups(self) -> dict[str, list[nn.Parameter]]:
        """2D and 3D parameters (spec optimiser: lr 5e-4 / 1e-3). A fusion's image->point side is 3D, its
        point->image side 2D."""
        groups: dict[str, list[nn.Parameter]] = {"2d": [], "3d": []}
        for name, p in self.named_parameters():
            is_3d = name.startswith("branch3d.") or any(
                f".{part}" in name for part in ("local.", "global_.", "to3d_align.", "to3d_sk."))
            groups["3d" if is_3d else "2d"].append(p)
        return groups

    def _levels(self, pc: Tensor, fps: Tensor, space: ParallelSpace, x: FlowInputs):
        """Per level: FPS-prefix indices, space points, metric points and the image geometry of the points."""
        out = []
        h, w = x.image_hw
        for n_l in self._level_sizes(pc.shape[1]):
            idx = fps[:, :n_l]  # [B, n_l]
            metric = gather(pc, idx)  # [B, n_l, 3]
            uv = pixel_uv(metric, x.K)  # [B, n_l, 2]
            fusable = (metric[..., 2] > 1e-3) & (uv[..., 0] >= -0.5) & (uv[..., 0] <= w - 0.5) & \
                      (uv[..., 1] >= -0.5) & (uv[..., 1] <= h - 0.5)
            q = space.to_space(metric)
            out.append((idx, q, metric, FrameGeometry(uv, fusable, x.padded_hw)))
        return out

    def _level_sizes(self, n: int) -> list[int]:
        return [n // f for f in self.config.level_fraction]

    def encode(self, image: Tensor, q: Tensor, levels) -> tuple[list[Tensor], list[Tensor]]:
        """Both pyramids of one frame, fused at every level (shared weights across frames)."""
        f2d = self.branch2d.encoder.block(0, image)  # [B, 16, Hp/2, Wp/2]
        f3d, pts = self.branch3d.first(q.transpose(1, 2)), q  # [B, 16, N] on all points
        feats2d, feats3d = [], []
        for l, (_, q_l, _, geo) in enumerate(levels):
            f2d = self.branch2d.encoder.block(l + 1, f2d)  # [B, C_l, Hp/2^(l+2), Wp/2^(l+2)]
            f3d = self.branch3d.encoder[l](q_l, pts, f3d)  # [B, C_l, n_l]
            f2d, f3d = self.feature_fusion[l](f2d, f3d, geo)
            feats2d.append(f2d)
            feats3d.append(f3d)
            pts = q_l
        return feats2d, feats3d

    def forward(self, x: FlowInputs) -> FlowOutput:
        cfg = self.config
        space = ParallelSpace(x.K, x.padded_hw, cfg.parallel_stride, cfg.parallel_space)
        q1, q2 = space.to_space(x.pc1), space.to_space(x.pc2)  # [B, N, 3] in the 3D branch's space
        levels1 = self._levels(x.pc1, x.fps1, space, x)
        levels2 = self._levels(x.pc2, x.fps2, space, x)

        # 1. pyramids of both frames, fused level by level
        f1_2d, f1_3d = self.encode(x.image1.contiguous(), q1, levels1)
        f2_2d, f2_3d = self.encode(x.image2.contiguous(), q2, levels2)

        # 2. coarse-to-fine decoding, fused cost volumes and estimator features at every level
        flows2d, flows3d = [], []
        flow2 = flow3 = feat2 = feat3 = None
        for l in reversed(range(cfg.num_levels)):
            dec2, dec3 = self.branch2d.levels[l], self.branch3d.levels[l]
            _, p1, _, geo1 = levels1[l]
            p2 = levels2[l][1]
            b, _, h, w = f1_2d[l].shape
            if flow2 is None:  # coarsest level: no flow yet
                up2 = f1_2d[l].new_zeros(b, 2, h, w)
                upf2 = f1_2d[l].new_zeros(b, cfg.est2d_channels[-1], h, w)
                up3 = p1.new_zeros(b, 3, p1.shape[1])
                upf3 = p1.new_zeros(b, cfg.est3d_channels[-1], p1.shape[1])
            else:
                up2, upf2 = self.branch2d.upsample(flow2, feat2, (h, w))
                up3, upf3 = self.branch3d.upsample(p1, levels1[l + 1][1], flow3, feat3)
            self_idx = knn(p1, p1, cfg.k_pointconv).to(p1.device)  # [B, n_l, K] pc1's own neighbours

            corr = dec2.correlate(f1_2d[l], f2_2d[l], up2)  # [B, 81, h, w]
            cost = dec3.correlate(p1, f1_3d[l], p2, f2_3d[l], up3, self_idx)  # [B, C_cost, n_l]
            corr, cost = self.cost_fusion[l](corr, cost, geo1)
            feat2 = dec2.estimate(f1_2d[l], corr, up2, upf2)  # [B, C_est2, h, w]
            feat3 = dec3.estimate(p1, f1_3d[l], cost, up3, upf3, self_idx)  # [B, C_est3, n_l]
            feat2, feat3 = self.estimator_fusion(feat2, feat3, geo1)
            flow2 = dec2.finish(feat2, up2)  # [B, 2, h, w] in this level's pixels
            flow3 = dec3.finish(feat3, up3)  # [B, 3, n_l] in the 3D space
            flows2d.insert(0, flow2)
            flows3d.insert(0, flow3)

        # 3. full resolution: convex ×4 in 2D, IDW onto all points in 3D; flows back to pixels / metres
        flows2d[0] = self.branch2d.upsampler(flows2d[0], feat2)  # [B, 2, Hp, Wp]
        out2d = [self.to_full_image(f, x) for f in flows2d]
        full3 = idw_interpolate(q1, levels1[0][1], flows3d[0], cfg.k_interp).transpose(1, 2)  # [B, N, 3]
        out3d = [space.flow_to_metric(x.pc1, q1, full3)]
        index3d: list[Tensor | None] = [None]
        for l in range(1, cfg.num_levels):
            idx, q, metric, _ = levels1[l]
            out3d.append(space.flow_to_metric(metric, q, flows3d[l].transpose(1, 2)))
            index3d.append(idx)
        return FlowOutput(out2d, out3d, index3d)

    @staticmethod
    def to_full_image(flow: Tensor, x: FlowInputs) -> Tensor:
        """A level's flow [B, 2, h, w] (its own pixels, covering the padded image) -> [B, 2, H0, W0] px of the
        original image: resize to the padded size, crop the padding, resize to the original size."""
        full = resize_flow(flow, x.padded_hw)[:, :, : x.image_hw[0], : x.image_hw[1]]
        return full if x.image_hw == x.full_hw else resize_flow(full, x.full_hw)
