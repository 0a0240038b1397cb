"""Scene-flow extras (spec simulator.md, "Output"), written beside the KITTI files with `--with-flow`.

A fixed contract (the scene-flow reader relies on it):

```
ROOT/extras/XX/depth_2/NNNNNN.npy     float32 [H, W]    camera-z depth (m) of the surface seen at each image_2
                                                        pixel, 0 = sky / no hit                (every frame)
ROOT/extras/XX/flow_2/NNNNNN.npy      float32 [H, W, 2] optical flow (du, dv) in px of image_2, frame i -> i+1
ROOT/extras/XX/flow_occ_2/NNNNNN.png  uint8 [H, W]      255 where the pixel's surface is occluded or out of view
                                                        in frame i+1 (or sky), else 0
ROOT/extras/XX/scene_flow/NNNNNN.npy  float32 [N, 3]    per point of velodyne/NNNNNN.bin (same order, noise-free
                                                        correspondence): (position at i+1 in LiDAR frame i+1)
                                                        - (position at i in LiDAR frame i); static points:
                                                        (T_{i+1}^-1 T_i - I) p
ROOT/extras/XX/moving/NNNNNN.npy      bool [N]          the point lies on a moving car
```

Flow extras exist for frames 0..n-2 (pairs i -> i+1); depth_2 for every frame. A surface point moves with its
object: static points stay put in the world, points on a moving car follow the car's known pose.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from dvlo.sim import camera
from dvlo.sim.raycast import cast_both

EXTRA_DIRS = ("depth_2", "flow_2", "flow_occ_2", "scene_flow", "moving")


def advance(points: np.ndarray, car: np.ndarray, poses0: np.ndarray, poses1: np.ndarray) -> np.ndarray:
    """World points [N, 3] at time i -> time i+1: unchanged when static (car -1), carried by their car otherwise."""
    out = points.copy()
    m = car >= 0
    if m.any():
        motion = poses1[car[m]] @ np.linalg.inv(poses0[car[m]])  # [K, 4, 4]: T_car(i+1) T_car(i)^-1
        out[m] = np.einsum("kij,kj->ki", motion[:, :3, :3], points[m]) + motion[:, :3, 3]
    return out


def image_flow(r, i: int, hits, surf, dyn0, static, dyn1) -> tuple[np.ndarray, np.ndarray]:
    """Optical flow [H, W, 2] float32 and occlusion mask [H, W] uint8 of image_2 from frame i to frame i+1."""
    H, W = r.cfg.camera.height, r.cfg.camera.width
    h = hits.hit
    p1 = advance(surf.p, surf.car, dyn0[2], dyn1[2])
    T1 = r.cam0_pose(i + 1)
    X1 = np.einsum("ji,nj->ni", T1[:3, :3], p1 - T1[:3, 3])  # cam0 coordinates at i+1, [N, 3]
    uv1, depth1 = camera.project(X1)
    rr, cc = np.divmod(np.flatnonzero(h), W)
    flow = np.zeros((H * W, 2), np.float32)
    flow[h] = (uv1 - np.stack([cc, rr], 1)).astype(np.float32)
    # Occluded: behind the camera, out of the image, or another surface in front along the ray from camera i+1.
    inview = (depth1 > 0.1) & (uv1[:, 0] > -0.5) & (uv1[:, 0] < W - 0.5) & (uv1[:, 1] > -0.5) & (uv1[:, 1] < H - 0.5)
    o1 = T1[:3, :3] @ camera.CAM2_CENTRE + T1[:3, 3]
    ray = p1 - o1
    dist = np.linalg.norm(ray, axis=1)
    dirs = ray / np.maximum(dist, 1e-9)[:, None]
    idx = np.flatnonzero(inview)
    blocked = np.zeros(len(p1), bool)
    if len(idx):
        tmax = (dist[idx] - np.maximum(0.03, 0.003 * dist[idx])).astype(np.float32)
        vis = cast_both(static, dyn1[0], o1, dirs[idx], np.maximum(tmax, 0.0))
        blocked[idx] = vis.hit
    occ = np.full(H * W, 255, np.uint8)
    occ[np.flatnonzero(h)] = np.where(inview & ~blocked, 0, 255).astype(np.uint8)
    return flow.reshape(H, W, 2), occ.reshape(H, W)


def scene_flow(r, i: int, ret, poses0: np.ndarray, poses1: np.ndarray) -> np.ndarray:
    """[N, 3] float32: the point at i+1 in LiDAR frame i+1 minus the point at i in LiDAR frame i (noise-free)."""
    p1 = advance(ret.world, ret.car, poses0, poses1)
    T1 = r.lidar_pose(i + 1)
    local1 = np.einsum("ji,nj->ni", T1[:3, :3], p1 - T1[:3, 3])
    return (local1 - ret.clean).astype(np.float32)


def extras_dir(root: str | Path, sequence: str) -> Path:
    return Path(root) / "extras" / sequence
