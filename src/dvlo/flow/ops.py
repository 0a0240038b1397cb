"""Point and image operations of the scene-flow network, without compiled code (spec scene-flow.md, Fast operations).

- kNN indices: `scipy.spatial.cKDTree` on CPU, chunked `cdist` + `topk` on GPU; indices only (no gradient needed).
- gather: differentiable indexing.
- FPS: `fpsample.fps_sampling` (exact FPS order, start index 0 for determinism) in the data pipeline; a pure-torch
  fallback gives the same order.
- correlation: a loop over the 81 shifts (no custom op).
- CamLiFlow's inverse-depth parallel-projection space and its inverse.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor


# ------------------------------------------------------------------------------------------------------ kNN
@torch.no_grad()
def knn(query: Tensor, ref: Tensor, k: int, chunk: int = 4096) -> Tensor:
    """Indices of the k nearest `ref` points of every `query` point: [B, M, D], [B, N, D] -> [B, M, k] long.

    Sorted by distance. k is clamped to N. Exact, ties broken by index order on GPU and by the tree on CPU.
    """
    k = min(k, ref.shape[1])
    if query.device.type == "cpu":
        from scipy.spatial import cKDTree

        q = query.detach().double().numpy()
        r = ref.detach().double().numpy()
        out = np.empty((q.shape[0], q.shape[1], k), dtype=np.int64)
        for b in range(q.shape[0]):  # one tree per cloud; the tree itself is the fast part
            _, idx = cKDTree(r[b]).query(q[b], k=k)
            out[b] = idx.reshape(q.shape[1], k)
        return torch.from_numpy(out)
    parts = []
    for s in range(0, query.shape[1], chunk):  # chunks keep the [B, chunk, N] distance matrix small
        d = torch.cdist(query[:, s : s + chunk].float(), ref.float())  # [B, c, N]
        parts.append(d.topk(k, dim=2, largest=False).indices)
    return torch.cat(parts, dim=1)


def knn_bruteforce(query: Tensor, ref: Tensor, k: int) -> Tensor:
    """Reference kNN for tests: full distance matrix and a stable sort."""
    d = ((query[:, :, None, :].double() - ref[:, None, :, :].double()) ** 2).sum(-1)  # [B, M, N]
    return d.argsort(dim=2, stable=True)[:, :, :k]


# --------------------------------------------------------------------------------------------------- gather
def gather(x: Tensor, idx: Tensor) -> Tensor:
    """Differentiable gather along points: x [B, N, C], idx [B, ...] long -> [B, ..., C]."""
    b = x.shape[0]
    flat = idx.reshape(b, -1)  # [B, M·k]
    out = torch.gather(x, 1, flat[..., None].expand(-1, -1, x.shape[2]))  # [B, M·k, C]
    return out.view(*idx.shape, x.shape[2])


def gather_points(x: Tensor, idx: Tensor) -> Tensor:
    """Channels-first variant: x [B, C, N], idx [B, M] or [B, M, k] -> [B, C, M] or [B, C, M, k]."""
    out = gather(x.transpose(1, 2), idx)  # [B, M(, k), C]
    return out.movedim(-1, 1)


# --------------------------------------------------------------------------------------------------- FPS
def fps_order(points: np.ndarray, n: int) -> np.ndarray:
    """Exact farthest point sampling of one cloud [N, 3] -> [n] int64 indices, starting at index 0.

    fpsample's start index is random unless given (spec 3D branch), so start_idx=0. The prefixes of this order are
    the coarser levels.
    """
    pts = np.ascontiguousarray(points, dtype=np.float32)
    n = min(n, len(pts))
    try:
        import fpsample

        return np.asarray(fpsample.fps_sampling(pts, n, start_idx=0), dtype=np.int64)
    except ImportError:  # pure fallback, same order (exact FPS, argmax ties to the lowest index)
        return fps_torch(torch.from_numpy(pts), n).numpy()


def fps_torch(points: Tensor, n: int) -> Tensor:
    """Exact FPS in plain torch: [N, 3] -> [n] long, start 0. O(n·N), used only where fpsample is missing."""
    dist = torch.full((points.shape[0],), float("inf"), dtype=torch.float64)
    idx = torch.zeros(n, dtype=torch.long)
    p = points.double()
    cur = 0
    for i in range(n):  # FPS is inherently sequential
        idx[i] = cur
        dist = torch.minimum(dist, ((p - p[cur]) ** 2).sum(1))
        cur = int(dist.argmax())
    return idx


# ------------------------------------------------------------------------------------------- interpolation
def idw_interpolate(query: Tensor, ref: Tensor, values: Tensor, k: int = 3) -> Tensor:
    """Inverse-distance-weighted kNN interpolation (PointPWC, k = 3).

    query [B, M, 3], ref [B, N, 3], values [B, C, N] -> [B, C, M].
    """
    idx = knn(query, ref, k).to(query.device)  # [B, M, k]
    nb = gather(ref, idx)  # [B, M, k, 3]
    d = (nb - query[:, :, None, :]).norm(dim=-1).clamp_min(1e-10)  # [B, M, k]
    w = 1.0 / d
    w = w / w.sum(dim=2, keepdim=True)  # [B, M, k]
    v = gather_points(values, idx)  # [B, C, M, k]
    return (v * w[:, None]).sum(-1)  # [B, C, M]


# -------------------------------------------------------------------------------------------- correlation
def correlation(f1: Tensor, f2: Tensor, radius: int) -> Tensor:
    """PWC local correlation by a loop over the (2r+1)² shifts: [B, C, H, W] x2 -> [B, (2r+1)², H, W].

    Channel d = (dy + r)·(2r+1) + (dx + r) holds mean_c f1(x, y) · f2(x + dx, y + dy); outside f2 counts as 0.
    """
    h, w = f1.shape[2:]
    f2p = F.pad(f2, (radius, radius, radius, radius))  # [B, C, H+2r, W+2r]
    out = []
    for dy in range(2 * radius + 1):
        for dx in range(2 * radius + 1):
            out.append((f1 * f2p[:, :, dy : dy + h, dx : dx + w]).mean(1))  # [B, H, W]
    return torch.stack(out, dim=1)  # [B, 81, H, W]


def backward_warp(x: Tensor, flow: Tensor) -> Tensor:
    """Sample x [B, C, H, W] at pixel p + flow(p) (flow [B, 2, H, W] in this map's pixels), zeros outside."""
    b, _, h, w = x.shape
    ys, xs = torch.meshgrid(torch.arange(h, device=x.device, dtype=x.dtype),
                            torch.arange(w, device=x.device, dtype=x.dtype), indexing="ij")
    gx = (xs + flow[:, 0]) * (2.0 / max(w - 1, 1)) - 1.0  # align_corners=True: pixel centres at integers
    gy = (ys + flow[:, 1]) * (2.0 / max(h - 1, 1)) - 1.0
    grid = torch.stack((gx, gy), dim=-1)  # [B, H, W, 2]
    return F.grid_sample(x, grid, mode="bilinear", padding_mode="zeros", align_corners=True)


def resize_flow(flow: Tensor, hw: tuple[int, int]) -> Tensor:
    """Bilinear resize of a flow field [B, 2, h, w] to hw, scaling the vectors by the size ratio per axis."""
    h, w = flow.shape[2:]
    out = F.interpolate(flow, size=hw, mode="bilinear", align_corners=False)
    return out * out.new_tensor([hw[1] / w, hw[0] / h]).view(1, 2, 1, 1)


# --------------------------------------------------------------------------- the parallel-projection space
class ParallelSpace:
    """CamLiFlow's inverse-depth scaling (spec scene-flow.md, Inputs), for a batch of cameras.

    x' = u·s_w − (W'−1)/2, y' = v·s_h − (H'−1)/2, W' = round(W/32), s = (W'−1)/(W−1) and z' = (f·ln z + 1)·min(s_w,
    s_h), with (u, v) = the point's pixel in the network's (resized, padded) image of size H×W. `enabled=False`
    makes the space metric (the identity), so the same code runs both settings.
    """

    def __init__(self, K: Tensor, image_hw: tuple[int, int], stride: int = 32, enabled: bool = True):
        self.K = K  # [B, 3, 3] intrinsics of the network image
        self.enabled = enabled
        h, w = image_hw
        wp, hp = max(round(w / stride), 2), max(round(h / stride), 2)
        self.s_w, self.s_h = (wp - 1) / (w - 1), (hp - 1) / (h - 1)
        self.off_x, self.off_y = (wp - 1) / 2, (hp - 1) / 2
        self.s_z = min(self.s_w, self.s_h)

    def _cam(self):
        k = self.K
        return k[:, 0, 0, None], k[:, 1, 1, None], k[:, 0, 2, None], k[:, 1, 2, None]  # [B, 1] each

    def to_space(self, p: Tensor) -> Tensor:
        """Metric camera points [B, N, 3] (z > 0) -> space points [B, N, 3]."""
        if not self.enabled:
            return p
        fx, fy, cx, cy = self._cam()
        z = p[..., 2].clamp_min(1e-3)
        u = fx * p[..., 0] / z + cx
        v = fy * p[..., 1] / z + cy
        return torch.stack((u * self.s_w - self.off_x, v * self.s_h - self.off_y,
                            (fx * torch.log(z) + 1.0) * self.s_z), dim=-1)

    def to_metric(self, q: Tensor) -> Tensor:
        """The inverse: space points [B, N, 3] -> metric points [B, N, 3] (differentiable)."""
        if not self.enabled:
            return q
        fx, fy, cx, cy = self._cam()
        z = torch.exp((q[..., 2] / self.s_z - 1.0) / fx)
        u = (q[..., 0] + self.off_x) / self.s_w
        v = (q[..., 1] + self.off_y) / self.s_h
        return torch.stack(((u - cx) * z / fx, (v - cy) * z / fy, z), dim=-1)

    def flow_to_metric(self, p_metric: Tensor, q: Tensor, flow_space: Tensor) -> Tensor:
        """A flow predicted in the space at space points q (= to_space(p_metric)) -> metres: [B, N, 3]."""
        if not self.enabled:
            return flow_space
        return self.to_metric(q + flow_space) - p_metric


def pixel_uv(p: Tensor, K: Tensor) -> Tensor:
    """Pixel (u, v) of metric camera points [B, N, 3] in the image of intrinsics K [B, 3, 3] -> [B, N, 2]."""
    z = p[..., 2:3].clamp_min(1e-3)
    uv = p[..., :2] / z  # [B, N, 2]
    return uv * torch.stack((K[:, 0, 0], K[:, 1, 1]), -1)[:, None] + K[:, :2, 2][:, None]

