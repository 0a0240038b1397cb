"""The rectified left colour camera image_2 with KITTI sequence 00's calibration (spec simulator.md, "Camera").

Pixel convention: pixel (row r, column c) is the ray through image point (u, v) = (c, r), so a world point X in
cam0 coordinates lands at pixel round(P2 · [X; 1]) (the test checks exactly this). Cameras 0-3 share K and the
rectified orientation of cam0; camera k's centre in cam0 is -K^-1 P_k[:, 3].
"""

from __future__ import annotations

import numpy as np

from dvlo.data.calib import Calib

FX = FY = 718.856
CX, CY = 607.1928, 185.2157
K = np.array([[FX, 0.0, CX], [0.0, FY, CY], [0.0, 0.0, 1.0]])
# 4th columns of P0..P3 of KITTI sequence 00 (spec "Camera").
P_COL4 = {
    "P0": np.array([0.0, 0.0, 0.0]),
    "P1": np.array([-386.1448, 0.0, 0.0]),
    "P2": np.array([45.38225, -0.1130887, 0.003779761]),
    "P3": np.array([-337.2877, 2.369057, 0.004915215]),
}
# Velodyne -> cam0 of KITTI sequence 00 (spec "Camera", the real Tr).
TR = np.array(
    [
        [4.276802385584e-04, -9.999672484946e-01, -8.084491683471e-03, -1.198459927713e-02],
        [-7.210626507497e-03, 8.081198471645e-03, -9.999413164504e-01, -5.403984729748e-02],
        [9.999738645903e-01, 4.859485810390e-04, -7.206933692422e-03, -2.921968648686e-01],
        [0.0, 0.0, 0.0, 1.0],
    ]
)


def projection(name: str) -> np.ndarray:
    return np.c_[K, P_COL4[name]]


def kitti_calib() -> Calib:
    """calib.txt of every simulated sequence: all four projections and Tr."""
    return Calib(projection("P0"), projection("P1"), projection("P2"), projection("P3"), TR.copy())


# image_2's centre in cam0 coordinates: P2 = K [I | t] with t = K^-1 P2[:, 3], centre = -t.
CAM2_CENTRE = -np.linalg.solve(K, P_COL4["P2"])


def pixel_rays(height: int, width: int) -> tuple[np.ndarray, np.ndarray]:
    """Rays of every pixel in cam0 axes: (unit directions [H*W, 3], z of the unnormalised ray [H*W]).

    The unnormalised ray K^-1 [c, r, 1] has z = 1, so camera-z depth = distance * (1 / |K^-1 [c, r, 1]|).
    """
    r, c = np.meshgrid(np.arange(height, dtype=np.float64), np.arange(width, dtype=np.float64), indexing="ij")
    d = np.stack([(c - CX) / FX, (r - CY) / FY, np.ones_like(c)], -1).reshape(-1, 3)  # [H*W, 3]
    norm = np.linalg.norm(d, axis=1)
    return d / norm[:, None], 1.0 / norm


def project(points_cam0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """cam0 points [N, 3] -> (image_2 pixel coordinates (u, v) [N, 2], depth = third row of P2 · [X; 1] [N])."""
    img = np.einsum("ij,nj->ni", K, points_cam0) + projection("P2")[:, 3]  # einsum: no BLAS threads
    depth = img[:, 2]
    return img[:, :2] / np.where(np.abs(depth) < 1e-9, 1e-9, depth)[:, None], depth
