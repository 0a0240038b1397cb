"""Velodyne HDL-64E (spec simulator.md, "LiDAR"): 64 beams, 0.18 deg azimuth, 1-120 m, 2 cm range noise.

Beam layout (`LidarConfig.layout`, default "hdl64"): the real unit's upper block of 32 lasers from +2.0 deg to
-8.33 deg (1/3 deg spacing) and lower block of 32 from -8.83 deg to -24.8 deg (~0.515 deg spacing); "uniform"
spreads 64 beams evenly over +2.0..-24.8 deg. Every frame the firing azimuths shift by a random fraction of one
step (the spinning head never fires at the same angles twice).

Scans are motion-compensated like KITTI odometry scans: the whole scan is taken at the frame's pose.
Returns are lost at grazing incidence, on dark far surfaces, on car glass, into the ego car's roof and at
random; reflectance comes from the surface's near-infrared albedo and the incidence angle; the sky returns
nothing.
Output: velodyne frame (x forward, y left, z up), float32 x, y, z, reflectance, ring by ring from the top beam.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dvlo.sim.config import LidarConfig
from dvlo.sim.mesh import Material


def beam_elevations(cfg: LidarConfig) -> np.ndarray:
    """[beams] elevation angles (deg), top beam first."""
    if cfg.layout == "uniform":
        el = np.linspace(cfg.fov_up_deg, cfg.fov_down_deg, cfg.beams)
    else:
        half = cfg.beams // 2
        upper = np.linspace(cfg.fov_up_deg, cfg.fov_up_deg - (half - 1) / 3.0, half)  # 1/3 deg
        lower = np.linspace(upper[-1] - 0.5, cfg.fov_down_deg, cfg.beams - half)  # ~1/2 deg
        el = np.r_[upper, lower]
    # A fixed per-laser calibration error (the same for every simulated unit), end beams kept at the spec's limits.
    jitter = np.random.default_rng(64).uniform(-1.0, 1.0, cfg.beams) * cfg.beam_jitter_deg
    jitter[[0, -1]] = 0.0
    return el + jitter


def ego_blocked(cfg: LidarConfig, dirs: np.ndarray) -> np.ndarray:
    """Rays [N, 3] (velodyne frame) that hit the ego car's roof box below the sensor: no return [N]."""
    x0, x1, y0, y1, roof = cfg.ego_box
    down = dirs[:, 2] < -1e-6
    t = np.where(down, roof / np.where(down, dirs[:, 2], -1.0), np.inf)  # distance to the roof plane
    x, y = dirs[:, 0] * t, dirs[:, 1] * t
    return down & (x > x0) & (x < x1) & (y > y0) & (y < y1)


def ray_directions(cfg: LidarConfig, azimuth_offset: float = 0.0) -> np.ndarray:
    """[beams * azimuth_steps, 3] unit directions in the velodyne frame, ring-major, clockwise from behind."""
    el = np.radians(beam_elevations(cfg))[:, None]  # [B, 1]
    step = 2 * np.pi / cfg.azimuth_steps
    az = np.pi - (np.arange(cfg.azimuth_steps) + azimuth_offset) * step  # [A]
    d = np.stack(np.broadcast_arrays(np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)), -1)
    return d.reshape(-1, 3)  # [B*A, 3]


@dataclass
class LidarReturns:
    """Returns kept in the scan, in scan order."""

    scan: np.ndarray  # [N, 4] float32: noisy x, y, z, reflectance (what velodyne/NNNNNN.bin holds)
    clean: np.ndarray  # [N, 3] float64 noise-free points in the velodyne frame
    world: np.ndarray  # [N, 3] float64 noise-free points in the world
    dynamic: np.ndarray  # [N] bool: on a moving car
    car: np.ndarray  # [N] int: moving car index (-1 = static)


def keep_probability(cfg: LidarConfig, t, cos_inc, nir, mat) -> np.ndarray:
    """Chance that a return survives [N]: grazing incidence, dark far surfaces, glass, random loss."""
    p = np.full(len(t), 1.0 - cfg.random_dropout)
    p *= np.clip((cos_inc - cfg.grazing_cos) / cfg.grazing_cos, 0.0, 1.0)
    energy = nir * cos_inc / np.maximum(t / 10.0, 1.0) ** 2
    p *= np.clip((energy - cfg.dark_energy) / cfg.dark_energy, 0.0, 1.0)
    p *= np.where(mat == Material.CAR_GLASS, 1.0 - cfg.glass_dropout, 1.0)
    return p


def reflectance(nir: np.ndarray, cos_inc: np.ndarray) -> np.ndarray:
    """KITTI-like reflectance in [0, 1] from near-infrared albedo and incidence."""
    return np.clip(nir * (0.35 + 0.65 * cos_inc) * 1.1, 0.0, 1.0)
