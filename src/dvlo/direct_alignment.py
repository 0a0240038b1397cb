"""Direct alignment: refine the network's relative pose against the camera images and the LiDAR scans.

Not in the paper; an inference-time option of `dvlo.Odometry` (`alignment=AlignmentConfig()`, `dvlo odometry
--align`), off by default so that the default is the paper's network. README and MODEL_CARD give both numbers.

Why: where the LiDAR sees no structure along the motion (a straight tunnel, an open highway) the motion is still in
the images at every LiDAR point (`benchmarks/feature_probe.py`: camera colour at every point finds a tunnel's
forward motion to 0.014 m), while the network's fused features, pooled onto sparse level points, do not carry it.

The pose T (LiDAR points of frame i -> frame i−1) is refined by Gauss-Newton from the network's estimate over a
left increment ξ = (ω, ν) in frame i−1's LiDAR frame and an affine brightness change (a, b) for the exposure, with
Huber weights, coarse to fine on a grey image pyramid. The cost has two terms:

- photometric: frame i's LiDAR points seen by the colour camera, r_k = I_{i−1}(π(T p_k)) − (a · I_i(π(p_k)) + b);
- point-to-plane (`geometry_weight`): frame i's points all around the car against frame i−1's range image and its
  normals (projective association), r_k = n · (T p_k − y_k), n the mean of both frames' normals
  (`geometry_normals`) and none across a crease (`normal_crease_ratio`): both against a pitch bias. Its
  Gauss-Newton curvature along the motion is spurious where surfaces run along it (re-association at every step),
  and would pin a tunnel's or a highway's length to the network's estimate; `geometry_along_motion="measured"`
  scales it to the curvature the cost really has there, so that the images decide that direction where the LiDAR
  cannot.

Frame i's points that one of the two cameras cannot see are left out of the photometric term (`occlusion_ratio`):
a point behind a nearer one, as that camera sees the frame's own LiDAR points, at a coarse level. Why: the camera
sits 0.27 m ahead of the LiDAR and frame i−1's camera a step behind, so some points lie on a surface the image
does not show there, and those residuals pull the pose along the motion (simulated suburban, images only: a
forward bias of 7.7 mm a frame; none with the simulator's true visibility, 0.2 mm with this test).

The result is kept only if it raises the photometric cost by at most `photometric_tolerance`, moves less than the
limits from the network's pose, and does not raise the LiDAR range residual by more than `geometry_tolerance`: a
large moving vehicle near the camera can pull the image term onto itself (validation 07, images only: 0.4-1.2 m off
where the network was within 0.1 m; the range residual rose by 0.07-0.15 m there, and moved by under 0.003 m on
good alignments). With `constant_velocity_start`, `Odometry` also hands in the previous frame's motion as a second
start, and of the kept results the one with the lower photometric cost wins: the network can be a metre off on a
highway, beyond the alignment's reach.

Layout: every point set is planar, `[3, n]` (x, y and z each a contiguous row), as the network's range grid is.
The elementwise work of a Gauss-Newton step then runs along rows of n floats; on interleaved `[n, 3]` rows an op
over the 3-wide axis (a cross product, a dot product, a norm) does not vectorise (8000 points, one thread: the
point-to-plane system 3.0 → 1.6 ms).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import Literal

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from dvlo.data.calib import Calib
from dvlo.geometry.projection import CylindricalGrid, cylindrical_index, cylindrical_pixels_planar, project_planar
from dvlo.geometry.se3 import axis_angle_to_matrix, rotation_angle


@dataclass(frozen=True)
class AlignmentConfig:
    """Direct alignment settings. Defaults chosen on validation sequences (docs/training-log.md, "Direct alignment")."""

    levels: int = 5  # grey pyramid levels, each half the size of the one below (4 misses 0.8 m errors, measured)
    finest_level: int = 1  # the finest level iterated (0 = full resolution)
    iterations: int = 8  # at most, Gauss-Newton steps per level
    converged: float = 1e-3  # a level stops once a step moves the translation less than this (m; 1e-4: the
    # same t_rel on validation 07, 25, 40, a quarter slower)
    max_points: int = 4000  # frame-i LiDAR points used (a fixed random subset of those the camera sees)
    min_depth: float = 1.0  # m in front of the camera
    huber: float = 0.04  # Huber threshold on the photometric residual (grey level in [0, 1])
    damping: float = 1e-4  # Levenberg-Marquardt damping, relative to the diagonal
    max_translation: float = 3.0  # m: a refinement moving the translation further than this is refused
    max_rotation_deg: float = 6.0  # ... and the rotation further than this (3.0 until 2026-12-18: the same poses
    # on the nine validation drives and on real 0009, but a network that missed a sharp turn's 4.8° was kept)
    geometry_weight: float = 10.0  # weight of the LiDAR point-to-plane term beside the images; 0: images only
    geometry_huber: float = 0.05  # m, Huber threshold of the point-to-plane residual (0.1 until the second start
    # below: validation mean t_rel 0.22 with 0.1, 0.14 % with 0.05; without that start 0.05 lost the highway)
    max_pair_distance: float = 1.0  # m: farther point pairs of the point-to-plane term are not pairs
    normal_step: tuple[int, int] = (1, 1)  # (rows, columns) to the neighbours that give a range pixel's normal
    normal_crease_ratio: float | None = 3.0  # no normal where the beam above lies this many times farther than
    # the one below, or nearer (a wall's foot, a curb): a normal across a crease is tilted and biased the pitch
    geometry_normals: Literal["target", "symmetric"] = "symmetric"  # the plane of a pair: frame i−1's normal
    # ("target": frame i's raw points against it), or the mean of both frames' normals ("symmetric": frame i's
    # range-image points), whose residual is less biased by the surfaces' curvature
    geometry_along_motion: Literal["full", "measured", "none"] = "measured"  # how much the point-to-plane term
    # may move the translation along the motion: "full" (plain Gauss-Newton), "none" (left to the images), or
    # "measured": its Gauss-Newton curvature along the motion scaled down to the cost's measured curvature there
    curvature_step: float = 0.3  # m: the step of that measurement (second difference of the cost)
    geometry_tolerance: float | None = 0.01  # m: how much the LiDAR range residual may rise; None: no check
    constant_velocity_start: bool = True  # `Odometry` also starts from the previous frame's motion, where the
    # alignment from the network's T ends farther than `prior_gap` from it (on a highway the network can be a metre
    # off, outside the alignment's reach; validation 25: t_rel 0.67 → 0.09 %)
    prior_gap: float = 0.1  # m
    photometric_tolerance: float = 0.05  # how much (relative) the photometric cost may rise where the LiDAR term
    # moved the pose (a strict "lower" refused a LiDAR-led 0.14 m correction of validation 07's frame 86 for a 1 %
    # rise, the images there pulling forward)
    geometry_truncation: float = 0.5  # m: range residuals are truncated here (and empty pixels count this)
    geometry_points: int = 8000  # frame-i points of each LiDAR term (a fixed random subset of the whole scan or,
    # for symmetric normals' point-to-plane term, of its range image)
    seed: int = 0  # of the point subsets (deterministic)
    occlusion_ratio: float | None = 0.15  # a point is hidden from a camera if it lies this much (relative) farther
    # than the nearest of that frame's own LiDAR points around its pixel; None: no occlusion test
    occlusion_level: int = 2  # the pyramid level of that depth buffer: a pixel covers 4×4 image pixels, about one
    # LiDAR row apart
    occlusion_window: int = 3  # the depth buffer's pixels look for the nearest point over this window
    # The scanner's range image for the LiDAR terms: one row per beam, and the beams' vertical field of view
    # (top, bottom). The defaults are the HDL-64E's (KITTI and the simulator); another scanner needs its own, e.g.
    # a 16-beam unit spanning +15°..−15° at 0.2°: lidar_grid (16, 1800), lidar_fov_deg (15.0, −15.0).
    lidar_grid: tuple[int, int] = (64, 1800)
    lidar_fov_deg: tuple[float, float] = (2.0, -24.8)

    def __post_init__(self) -> None:
        if min(self.lidar_grid) < 2:
            raise ValueError(f"lidar_grid must be at least 2×2 (rows, columns), got {self.lidar_grid}")
        if not self.lidar_fov_deg[0] > self.lidar_fov_deg[1]:
            raise ValueError(f"lidar_fov_deg must be (top, bottom) with top > bottom, got {self.lidar_fov_deg}")

    @classmethod
    def from_json(cls, text: str) -> "AlignmentConfig":
        """A JSON object of some of the fields; the others keep their defaults. Raises ValueError (for a wrong type
        or value a pydantic ValidationError, whose first field `dvlo.fileio.read_config_file` names)."""
        import json

        from pydantic import TypeAdapter

        try:
            data = json.loads(text)
        except json.JSONDecodeError as e:
            raise ValueError(f"not JSON: {e.msg} at line {e.lineno}") from None
        if not isinstance(data, dict):
            raise ValueError("expected a JSON object of AlignmentConfig fields")
        unknown = sorted(set(data) - {f.name for f in fields(cls)})
        if unknown:
            raise ValueError(f"unknown field {unknown[0]!r}")
        return TypeAdapter(cls).validate_python(data)  # checks types, tuples' lengths, the Literal choices


@dataclass(frozen=True)
class AlignFrame:
    """What the alignment keeps of one frame: its scan, its grey pyramid, and its range image with normals."""

    scan: Tensor  # [3, N] LiDAR points (planar)
    pyramid: list[Tensor] | None  # per level [3, H_l, W_l] (or [1, H_l, W_l] below the finest level); None: no image
    grid_xyz: Tensor  # [3, H·W] the point of each range-image pixel (row-major), NaN where empty
    normals: Tensor  # [3, H·W] unit normals, 0 where the neighbours do not give one (such pairs then weigh 0)
    ranges: Tensor  # [H·W] the range of each pixel's point, NaN where empty
    depth_buffer: Tensor | None  # [H_z, W_z] nearest camera depth of the frame's points around each pixel (inf: none)


def grey_pyramid(image: np.ndarray, levels: int, first: int = 0) -> list[Tensor]:
    """H×W×3 uint8 -> `levels` maps `[3, H_l, W_l]` (grey in [0, 1], ∂I/∂u, ∂I/∂v), level 0 the full image, 2×2
    means above; levels below `first` (not iterated) hold the grey image only, `[1, H_l, W_l]`. Computed once per
    frame: a frame's pyramid is the template of one step and the target of the next."""
    # Planar channels (of a writable copy): the weighted sum over interleaved [H, W, 3] rows took twice as long.
    red, green, blue = torch.from_numpy(np.array(image, copy=True)).permute(2, 0, 1).float()  # [H, W] each
    greys = [(red * 0.299 + green * 0.587 + blue * 0.114) / 255.0]  # [H, W]
    for _ in range(levels - 1):
        g = greys[-1]
        # The 2×2 mean as avg_pool2d sums it (the same bits), from four strided views: 6× faster on a 376×1241 image.
        greys.append((g[0:-1:2, 0:-1:2] + g[0:-1:2, 1::2] + g[1::2, 0:-1:2] + g[1::2, 1::2]) / 4)
    return [_with_gradients(g) if l >= first else g[None] for l, g in enumerate(greys)]


def grid_normals(xyz: Tensor, step: tuple[int, int] = (1, 1), crease_ratio: float | None = None) -> Tensor:
    """Normals of a planar range image `[3, H, W]` (NaN where empty) from its neighbours `step` = (rows, columns) away:
    the cross product of the azimuth difference (columns wrap) and the beam difference (rows do not). NaN at the top
    and bottom and across depth jumps, where a neighbour lies farther than 0.1·range + 0.5 m from the pixel's point.
    With `crease_ratio`, also NaN where the beam neighbours' distances differ by more than that factor (a crease).
    Why the step: with 2 cm of range noise, neighbours 0.2° apart give normals tilted by several degrees, and those
    tilts pin the pose along directions the scene does not constrain (a tunnel's or a highway's length)."""
    sh, sw = step
    left, right = xyz.roll(sw, dims=2), xyz.roll(-sw, dims=2)
    nan_rows = torch.full_like(xyz[:, :sh], float("nan"))
    up, down = torch.cat((nan_rows, xyz[:, :-sh]), 1), torch.cat((xyz[:, sh:], nan_rows), 1)
    limit = 0.1 * _norm(xyz) + 0.5  # [H, W]
    d_left, d_right, d_up, d_down = (_norm(nb - xyz) for nb in (left, right, up, down))  # [H, W] each
    far = (d_left > limit) | (d_right > limit) | (d_up > limit) | (d_down > limit)
    if crease_ratio is not None:  # a crease: the beam above and the one below lie at very different distances
        far |= torch.maximum(d_up, d_down) > crease_ratio * torch.minimum(d_up, d_down)
    n = _cross(right - left, down - up)
    n = n / _norm(n)
    return torch.where(far | torch.isnan(n) | torch.isnan(xyz[:1]), torch.full_like(n, float("nan")), n)


def _level_projection(P: np.ndarray, level: int) -> np.ndarray:
    """P2 for pyramid level l: pixel k of level l covers pixels 2k, 2k+1 below, so u_l = (u + 0.5) / 2^l − 0.5."""
    s = 0.5**level
    S = np.array([[s, 0.0, 0.5 * s - 0.5], [0.0, s, 0.5 * s - 0.5], [0.0, 0.0, 1.0]])
    return S @ P


def _sample(maps: Tensor, uv: Tensor) -> Tensor:
    """Bilinear samples of `maps` `[C, H, W]` at pixel coordinates `uv` `[2, N]` -> `[C, N]` (border-clamped)."""
    h, w = maps.shape[-2:]
    grid = torch.stack((2 * uv[0] / (w - 1) - 1, 2 * uv[1] / (h - 1) - 1), -1)  # [N, 2], align_corners=True
    return F.grid_sample(maps[None], grid[None, None], align_corners=True, padding_mode="border")[0, :, 0]


def _with_gradients(grey: Tensor) -> Tensor:
    """[H, W] -> `[3, H, W]`: intensity, ∂I/∂u, ∂I/∂v (central differences)."""
    g = F.pad(grey[None, None], (1, 1, 1, 1), mode="replicate")[0, 0]
    du = 0.5 * (g[1:-1, 2:] - g[1:-1, :-2])
    dv = 0.5 * (g[2:, 1:-1] - g[:-2, 1:-1])
    return torch.stack((grey, du, dv))


def _inside(uv: Tensor, depth: Tensor, hw: tuple[int, int], min_depth: float, margin: float = 1.0) -> Tensor:
    h, w = hw
    u, v = uv
    return (depth > min_depth) & (u >= margin) & (u <= w - 1 - margin) & (v >= margin) & (v <= h - 1 - margin)


def _subset(p: Tensor, n: int, seed: int) -> Tensor:
    """At most n columns (points) of a planar p `[C, N]`, a fixed random choice."""
    if p.shape[1] <= n:
        return p
    return p.index_select(1, torch.randperm(p.shape[1], generator=torch.Generator().manual_seed(seed))[:n])


def _moved(T: Tensor, points: Tensor) -> Tensor:
    """Planar points `[3, n]` (float32) moved by the float64 pose T `[4, 4]`."""
    T = T.float()
    return torch.addmm(T[:3, 3:], T[:3, :3], points)


def _norm(x: Tensor) -> Tensor:
    """|x| of planar 3-vectors `[3, ...]` -> `[...]`. NaN stays NaN."""
    return (x * x).sum(0).sqrt()


def _cross(a: Tensor, b: Tensor) -> Tensor:
    """a × b of planar 3-vectors `[3, ...]` (`linalg.cross` wants the 3-wide axis last: 8000 points 128 µs, this
    form 25 µs, one thread)."""
    return torch.stack((a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]))


def _huber(r: Tensor, delta: float) -> Tensor:
    """The Huber loss of each residual."""
    a = r.abs()
    return torch.where(a <= delta, 0.5 * a**2, delta * (a - 0.5 * delta))


def _huber_weights(r: Tensor, delta: float) -> Tensor:
    """IRLS weights of the Huber loss: 1 inside ±delta, delta / |r| outside."""
    return torch.where(r.abs() <= delta, torch.ones_like(r), delta / r.abs())


class DirectAligner:
    """Refines T(i) given frame i's and frame i−1's `AlignFrame`s (one colour camera, one calib)."""

    def __init__(self, calib: Calib, config: AlignmentConfig | None = None):
        self.config = config if config is not None else AlignmentConfig()
        # Per-point work in float32 (profiled: float64 doubled the time); poses and normal equations in float64.
        self.Tr = torch.as_tensor(calib.Tr, dtype=torch.float32)
        self.P = [torch.as_tensor(_level_projection(calib.P2, l), dtype=torch.float32)
                  for l in range(self.config.levels)]
        self.grid = CylindricalGrid(*self.config.lidar_grid, *self.config.lidar_fov_deg)  # for the LiDAR terms
        self.refused = 0  # refinements refused so far (the input pose was handed back)

    def frame(self, scan: np.ndarray, image: np.ndarray | None) -> AlignFrame:
        """One frame's alignment inputs, computed once: it is frame i of one step and frame i−1 of the next."""
        rows = torch.as_tensor(np.asarray(scan)[:, :3], dtype=torch.float32)  # [N, 3]
        p = rows.T.contiguous()  # [3, N]
        pyramid = None if image is None else grey_pyramid(image, self.config.levels, self.config.finest_level)
        index = cylindrical_index(rows[None], torch.ones(1, len(rows), dtype=torch.bool), self.grid)[0]  # [H, W]
        picked = p.index_select(1, index.view(-1).clamp_min(0)).view(3, *index.shape)  # [3, H, W]
        xyz = torch.where(index >= 0, picked, math.nan)
        normals = grid_normals(xyz, self.config.normal_step, self.config.normal_crease_ratio).nan_to_num(0.0)
        zbuf = None
        if pyramid is not None and self.config.occlusion_ratio is not None:
            zbuf = self._depth_buffer(p, tuple(pyramid[self.config.occlusion_level].shape[-2:]))
        return AlignFrame(p, pyramid, xyz.view(3, -1), normals.view(3, -1), _norm(xyz).view(-1), zbuf)

    def _project(self, X: Tensor, P: Tensor) -> tuple[Tensor, Tensor]:
        """Planar LiDAR points `[3, n]` through a level's P2 -> (u', v' `[2, n]`, depth `[n]`)."""
        uv, depth, _ = project_planar(X[None], P[None], self.Tr[None])
        return uv[0], depth[0]

    def _buffer_pixels(self, X: Tensor, hw: tuple[int, int]) -> tuple[Tensor, Tensor, Tensor]:
        """Points `[3, n]` (LiDAR) -> (row-major pixel `[n]` at the occlusion level, camera depth `[n]`, in view
        `[n]`)."""
        uv, depth = self._project(X, self.P[self.config.occlusion_level])
        u, v = uv.round().long()
        ok = (depth > self.config.min_depth) & (u >= 0) & (u < hw[1]) & (v >= 0) & (v < hw[0])
        return (v * hw[1] + u) * ok, depth, ok

    def _depth_buffer(self, p: Tensor, hw: tuple[int, int]) -> Tensor:
        """The nearest camera depth of points p around each pixel of the occlusion level `[H_z, W_z]`."""
        pix, depth, ok = self._buffer_pixels(p, hw)
        z = torch.full((hw[0] * hw[1],), math.inf).scatter_reduce(0, pix[ok], depth[ok], "amin")
        k = self.config.occlusion_window
        return -F.max_pool2d(-z.view(1, 1, *hw), k, 1, k // 2)[0, 0]  # a min filter

    def visible(self, X: Tensor, frame: AlignFrame) -> Tensor:
        """Points `[3, n]` in a frame's LiDAR coordinates -> `[n]` True unless hidden in that frame's image: farther
        than `1 + occlusion_ratio` times the nearest depth in its depth buffer."""
        if frame.depth_buffer is None:
            return torch.ones(X.shape[1], dtype=torch.bool)
        pix, depth, ok = self._buffer_pixels(X, tuple(frame.depth_buffer.shape))
        nearest = frame.depth_buffer.view(-1).index_select(0, pix)
        return ~ok | (depth <= nearest * (1.0 + self.config.occlusion_ratio))

    def refine(self, T: np.ndarray, cur: AlignFrame, prev: AlignFrame, prior: np.ndarray | None = None
               ) -> np.ndarray:
        """T `[4, 4]` (frame i -> i−1, LiDAR) -> the refined T; the input T where the alignment is refused.
        `prior` `[4, 4]`: a second start where the alignment from T ends farther than `prior_gap` from it
        (`Odometry` passes the previous frame's motion with `constant_velocity_start`); of the accepted results the
        one with the lower photometric cost is kept."""
        cfg = self.config
        if cur.pyramid is None or prev.pyramid is None:
            return T
        p = cur.scan  # [3, N] LiDAR frame i
        uv0, d0 = self._project(p, self.P[0])
        p = p[:, _inside(uv0, d0, tuple(cur.pyramid[0].shape[-2:]), cfg.min_depth, margin=2.0)]
        p = p[:, self.visible(p, cur)]
        if p.shape[1] < 50:  # nothing to align: a black image, or no point in front of the camera
            return T
        p = _subset(p, cfg.max_points, cfg.seed)  # [3, n] the photometric points
        if float(_sample(cur.pyramid[0][:1], self._project(p, self.P[0])[0]).std()) < 1e-3:
            return T  # a black or flat image: nothing for the images to see
        q = _subset(cur.scan, cfg.geometry_points, cfg.seed + 1)  # [3, m] the LiDAR points, all around
        x, xn = self._plane_points(cur, q)  # [3, m'] those of the point-to-plane term, their normals [3, m'] or None

        T_net = torch.as_tensor(T, dtype=torch.float64)  # poses stay float64; `_moved` applies them in float32
        accepted = self._kept(T_net, T_net, p, q, x, xn, cur, prev)  # [(Tk, a, b)] of the results kept
        if prior is not None:
            reached = accepted[0][0] if accepted else T_net  # where the network's start ended
            T_prior = torch.as_tensor(prior, dtype=torch.float64)
            if float((T_prior[:3, 3] - reached[:3, 3]).norm()) > cfg.prior_gap:  # the prior is another guess
                accepted += self._kept(T_prior, T_net, p, q, x, xn, cur, prev)
        if not accepted:
            self.refused += 1
            return T
        if len(accepted) > 1:  # compared over the points frame i−1's camera sees from every result
            seen = torch.stack([self.visible(_moved(Tk, p), prev) for Tk, _, _ in accepted]).all(0)
            accepted.sort(key=lambda r: self._cost(r[0], r[1], r[2], p[:, seen], cur, prev))
        return accepted[0][0].numpy()

    def _kept(self, T0, T_net, p, q, x, xn, cur: AlignFrame, prev: AlignFrame) -> list[tuple[Tensor, float, float]]:
        """Gauss-Newton from T0: [(Tk, a, b)] if the acceptance keeps its result, else []."""
        Tk, a, b = self._solve(T0, p, x, xn, cur, prev)
        return [(Tk, a, b)] if self._accept(T0, Tk, a, b, p, q, cur, prev, T_net) else []

    def _solve(self, T0: Tensor, p: Tensor, x: Tensor, xn: Tensor | None, cur: AlignFrame, prev: AlignFrame
               ) -> tuple[Tensor, float, float]:
        """Gauss-Newton from T0, coarse to fine -> (Tk `[4, 4]` float64, exposure gain a, offset b)."""
        cfg = self.config
        keep = self._along_motion(T0, x, xn, prev) if cfg.geometry_weight > 0 else None  # [6, 6]
        Tk, a, b = T0.clone(), 1.0, 0.0
        for level in range(cfg.levels - 1, cfg.finest_level - 1, -1):  # coarse to fine
            P = self.P[level]
            pl = p[:, self.visible(_moved(Tk, p), prev)]  # [3, n_l] those frame i−1's camera sees too
            template = _sample(cur.pyramid[level][:1], self._project(pl, P)[0])[0]  # [n_l] I_i at p_k
            for _ in range(cfg.iterations):
                H, g = self._photometric_system(Tk, a, b, pl, template, prev.pyramid[level], P)
                if cfg.geometry_weight > 0:
                    Hg, gg = self._geometric_system(Tk, x, xn, prev)
                    H[:6, :6] += cfg.geometry_weight * (keep @ Hg @ keep)
                    g[:6] += cfg.geometry_weight * (keep @ gg)
                H = H + cfg.damping * torch.diag(H.diagonal().clamp_min(1e-12))
                try:
                    delta = -torch.linalg.solve(H, g)
                except RuntimeError:  # singular (no textured point in view): leave the estimate as it is
                    break
                inc = torch.eye(4, dtype=torch.float64)
                inc[:3, :3] = axis_angle_to_matrix(delta[None, :3])[0]
                inc[:3, 3] = delta[3:6]
                Tk, a, b = inc @ Tk, a + float(delta[6]), b + float(delta[7])
                if float(delta[3:6].norm()) < cfg.converged:
                    break
        return Tk, a, b

    def _pixel(self, X: Tensor) -> Tensor:
        """Row-major range-image pixel `[m]` of each point `[3, m]`."""
        v, u = cylindrical_pixels_planar(X, self.grid)
        return v * self.grid.width + u

    def _plane_points(self, cur: AlignFrame, q: Tensor) -> tuple[Tensor, Tensor | None]:
        """Frame i's points of the point-to-plane term: the raw points q of the range check (normals None), or with
        symmetric normals a fixed random subset of its range image's points that have a normal, with those
        normals. (The range check keeps the raw points: on a tunnel's walls, seen at grazing angles, the range-image
        points raised its residual at the right pose by just over 1 cm and so refused 9 of validation 41's tunnel
        frames.)"""
        cfg = self.config
        if cfg.geometry_normals == "target":
            return q, None
        has = (cur.normals != 0).any(0) & ~cur.grid_xyz[0].isnan()  # (an empty pixel may get a normal from its
        # neighbours; it has no point)
        both = _subset(torch.cat((cur.grid_xyz[:, has], cur.normals[:, has])), cfg.geometry_points, cfg.seed + 1)
        return both[:3], both[3:]

    def _along_motion(self, T0: Tensor, q: Tensor, qn: Tensor | None, prev: AlignFrame) -> Tensor:
        """The map `[6, 6]` applied to the point-to-plane system: identity but for the translation along the
        motion d, scaled by √κ. κ = 1 ("full"), 0 ("none"), or ("measured") the cost's second difference along d
        over the one its Gauss-Newton curvature predicts, clamped to [0, 1]. Why: re-associating the points at
        every step makes the Gauss-Newton curvature along a tunnel's or highway's length spurious (validation 25:
        it predicted a rise of 585 for a 0.3 m step where the cost rose by 3-10), and that curvature pins the
        translation to the network's where only the images see the motion."""
        cfg = self.config
        keep = torch.eye(6, dtype=torch.float64)
        if cfg.geometry_along_motion == "full" or T0[:3, 3].norm() < 0.1:
            return keep
        d = T0[:3, 3] / T0[:3, 3].norm()
        kappa = 0.0
        if cfg.geometry_along_motion == "measured":
            h = cfg.curvature_step
            Hg, _ = self._geometric_system(T0, q, qn, prev)
            predicted = h * h * float(d @ Hg[3:, 3:] @ d)
            costs = []
            for step in (-h, 0.0, h):
                T = T0.clone()
                T[:3, 3] += step * d
                costs.append(self._geometric_cost(T, q, qn, prev))
            kappa = min(max((costs[0] + costs[2] - 2 * costs[1]) / max(predicted, 1e-12), 0.0), 1.0)
        keep[3:, 3:] -= (1.0 - math.sqrt(kappa)) * torch.outer(d, d)
        return keep

    def _accept(self, T0, Tk, a, b, p, q, cur: AlignFrame, prev: AlignFrame, T_net) -> bool:
        """The alignment from T0 is kept if it does not raise the photometric cost by more than
        `photometric_tolerance` (relative; strictly lower with images only), lies within the move limits of the
        network's T_net (they bound the correction, whichever the start: validation 25's frame 74, a 3.4° kink,
        was refused from the previous motion though it landed 4 mm from the truth) and, with the check on, does not
        raise the LiDAR range residual by more than `geometry_tolerance`."""
        cfg = self.config
        p = p[:, self.visible(_moved(T0, p), prev) & self.visible(_moved(Tk, p), prev)]  # the same points for both
        rise = 1.0 + (cfg.photometric_tolerance if cfg.geometry_weight > 0 else 0.0)
        if not self._cost(Tk, a, b, p, cur, prev) < rise * self._cost(T0, 1.0, 0.0, p, cur, prev):
            return False
        dT = torch.linalg.inv(T_net) @ Tk
        if dT[:3, 3].norm() > cfg.max_translation:
            return False
        if torch.rad2deg(rotation_angle(dT[None, :3, :3]))[0] > cfg.max_rotation_deg:
            return False
        tol = cfg.geometry_tolerance
        return tol is None or self.range_residual(Tk, q, prev) <= self.range_residual(T0, q, prev) + tol

    def range_residual(self, T: Tensor, q: Tensor, prev: AlignFrame) -> float:
        """Mean truncated |range| difference between points q of frame i moved by T and frame i−1's range image
        at the pixels they land on (m)."""
        X = _moved(T, q)
        d = (_norm(X) - prev.ranges.index_select(0, self._pixel(X))).abs()
        tau = self.config.geometry_truncation
        return float(torch.where(torch.isnan(d), torch.full_like(d, tau), d.clamp_max(tau)).mean())

    def _photometric_system(self, Tk, a, b, p, template, target, P) -> tuple[Tensor, Tensor]:
        """Gauss-Newton normal equations `[8, 8]`, `[8]` of the Huber photometric cost over (ω, ν, a, b), each
        residual in units of the Huber threshold."""
        cfg = self.config
        X = _moved(Tk, p)  # [3, n] frame i's points in LiDAR frame i−1
        uv, depth = self._project(X, P)
        ok = _inside(uv, depth, tuple(target.shape[-2:]), cfg.min_depth)
        keep = ok.nonzero().squeeze(1)  # [m]: one nonzero for all five (a boolean index computes its own)
        s = _sample(target, uv).index_select(1, keep)  # [3, m]: I, ∂I/∂u, ∂I/∂v of frame i−1
        X, uv = X.index_select(1, keep), uv.index_select(1, keep)
        template, h2 = template.index_select(0, keep), depth.index_select(0, keep)  # h2: the depth, h's third row
        r = (s[0] - (a * template + b)) / cfg.huber
        # ∂(u, v)/∂cam through the projection h = P[:, :3] · cam + P[:, 3]: (P_0 − u P_2) / h_2, (P_1 − v P_2) / h_2
        du = (P[0, :3, None] - uv[0] * P[2, :3, None]) / h2  # [3, m]
        dv = (P[1, :3, None] - uv[1] * P[2, :3, None]) / h2
        g_X = self.Tr[:3, :3].T @ (s[1] * du + s[2] * dv)  # [3, m] ∂I/∂X (LiDAR frame i−1)
        # X' = exp(ω) X + ν: ∂X/∂ω = −[X]×, so ∂I/∂ω = X × ∂I/∂X; ∂I/∂ν = ∂I/∂X
        J = torch.cat((_cross(X, g_X), g_X, -template[None], -torch.ones_like(r)[None]))  # [8, m]
        Jw = J * (_huber_weights(r, 1.0) / cfg.huber)
        return (Jw @ J.T / cfg.huber).double(), (Jw @ r).double()

    def _point_to_plane(self, Tk, q, qn, prev: AlignFrame) -> tuple[Tensor, Tensor, Tensor]:
        """Points q of frame i moved by Tk, paired by projective association with frame i−1's range image:
        (moved points `[3, m]`, normals `[3, m]`, residuals n · (X − y) `[m]` in units of the Huber threshold).
        With q's own normals qn, n is the mean of both normals (Rusinkiewicz's symmetric objective, its Jacobian
        taken with n fixed): on a curved surface X and y lie on either side of one pair's tangent planes. On a
        simulated suburban drive from the true pose, the target's normals alone left 2.1 mdeg of pitch a frame,
        both 1.05 (with the crease check on in both)."""
        cfg = self.config
        X = _moved(Tk, q)  # [3, m]
        pix = self._pixel(X)
        y, n = prev.grid_xyz.index_select(1, pix), prev.normals.index_select(1, pix)
        d = X - y  # [3, m]
        ok = (_norm(d) < cfg.max_pair_distance) & (n != 0).any(0)  # empty pixels fail both (NaN, 0)
        keep = ok.nonzero().squeeze(1)  # one nonzero for every selection below
        X, d, n = X.index_select(1, keep), d.index_select(1, keep), n.index_select(1, keep)
        if qn is not None:
            nx = Tk[:3, :3].float() @ qn.index_select(1, keep)  # frame i's normals in frame i−1
            n = n + torch.where((nx * n).sum(0) < 0, -nx, nx)
            n = n / _norm(n).clamp_min(1e-12)
        return X, n, (d * n).sum(0) / cfg.geometry_huber

    def _geometric_system(self, Tk, q, qn, prev: AlignFrame) -> tuple[Tensor, Tensor]:
        """Normal equations `[6, 6]`, `[6]` of the Huber point-to-plane cost over (ω, ν)."""
        X, n, r = self._point_to_plane(Tk, q, qn, prev)
        J = torch.cat((_cross(X, n), n)) / self.config.geometry_huber  # [6, m] ∂r/∂(ω, ν)
        Jw = J * _huber_weights(r, 1.0)
        return (Jw @ J.T).double(), (Jw @ r).double()

    def _geometric_cost(self, Tk, q, qn, prev: AlignFrame) -> float:
        """The Huber point-to-plane cost (residuals in units of the threshold), summed over the pairs."""
        return float(_huber(self._point_to_plane(Tk, q, qn, prev)[2], 1.0).sum())

    def _cost(self, Tk, a, b, p, cur: AlignFrame, prev: AlignFrame) -> float:
        """Mean Huber cost at the finest iterated level over the points visible there (points leaving count as
        the Huber cost of a residual of 1, so that a pose pushing points out of view does not look cheap)."""
        cfg = self.config
        level = cfg.finest_level
        P = self.P[level]
        template = _sample(cur.pyramid[level][:1], self._project(p, P)[0])[0]
        target = prev.pyramid[level][:1]
        uv, depth = self._project(_moved(Tk, p), P)
        ok = _inside(uv, depth, tuple(target.shape[-2:]), cfg.min_depth)
        hub = _huber(_sample(target, uv)[0] - (a * template + b), cfg.huber)
        out = cfg.huber * (1 - 0.5 * cfg.huber)  # the Huber loss of a residual of 1
        return float(torch.where(ok, hub, torch.full_like(hub, out)).mean())


__all__ = ["AlignFrame", "AlignmentConfig", "DirectAligner", "grey_pyramid", "grid_normals"]
