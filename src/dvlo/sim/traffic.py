"""Cars: the template mesh (parked and moving cars share it) and oncoming traffic with known motion.

A moving car drives along the road centreline at constant speed in an oncoming lane: its pose at any time is
known exactly, which gives the scene-flow ground truth (spec simulator.md, "some moving cars, with known motion").
Cars are not generated inside tunnel stretches (they would give the LiDAR-degenerate tunnel a longitudinal
constraint) and vanish when they reach one.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dvlo.sim.config import HIGHWAY, TUNNEL, SimConfig
from dvlo.sim.mesh import BOX_F, BOX_TOP, BOX_V, Material, Mesh
from dvlo.sim.trajectory import Road

CAR_LENGTH, CAR_WIDTH = 4.3, 1.8  # m


def car_template() -> Mesh:
    """A car in its own frame (x forward, y left, z up, origin on the ground at its centre): body, cabin, wheels.

    obj 0 = body (paint), cabin sides are glass; the caller re-labels obj with the car's id.
    """
    parts = [  # (centre x, z base, length, width, height, side material, top material)
        (0.0, 0.32, CAR_LENGTH, CAR_WIDTH, 0.78, Material.CAR_PAINT, Material.CAR_PAINT),
        (-0.25, 1.10, 2.3, 1.62, 0.52, Material.CAR_GLASS, Material.CAR_PAINT),
    ] + [(x, 0.0, 0.66, 0.24, 0.66, Material.TIRE, Material.TIRE) for x in (1.35, -1.35) for _ in (0, 1)]
    wheel_y = [0.0, 0.0, 0.8, -0.8, 0.8, -0.8]  # wheels stand 2 cm proud of the body (no coplanar faces)
    vs, fs, ms = [], [], []
    for k, ((x, zb, L, W, H, side, top), y) in enumerate(zip(parts, wheel_y)):
        vs.append(BOX_V * np.array([L, W, H]) + np.array([x, y, zb]))
        fs.append(BOX_F + 8 * k)
        ms.append(np.where(BOX_TOP, int(top), int(side)))
    faces = np.concatenate(fs).astype(np.int32)
    return Mesh(np.concatenate(vs), faces, np.concatenate(ms).astype(np.int8), np.zeros(len(faces), np.int32))


CAR = car_template()


def car_poses(xy: np.ndarray, z: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """[K, 4, 4] poses of cars standing at xy [K, 2], ground height z [K], heading yaw [K]."""
    T = np.tile(np.eye(4), (len(yaw), 1, 1))
    c, s = np.cos(yaw), np.sin(yaw)
    T[:, 0, 0], T[:, 0, 1], T[:, 1, 0], T[:, 1, 1] = c, -s, s, c
    T[:, 0, 3], T[:, 1, 3], T[:, 2, 3] = xy[:, 0], xy[:, 1], z
    return T


@dataclass
class Traffic:
    """Oncoming cars: car k is at arc length s0[k] - speed[k] * t, lateral offset d[k] (left of the centreline)."""

    s0: np.ndarray  # [K] m
    speed: np.ndarray  # [K] m/s
    d: np.ndarray  # [K] m
    obj: np.ndarray  # [K] object ids (colour, texture variation)

    def poses(self, road: Road, t: float) -> tuple[np.ndarray, np.ndarray]:
        """Poses [K, 4, 4] of all cars at time t and which of them are on the road (present [K] bool)."""
        s = self.s0 - self.speed * t
        d = np.minimum(self.d, (road.lanes[road.index(s)] - 0.5) * road.lane_width)  # fewer lanes: move over
        xy, z, h = road.frame_at(s, d)
        present = (s > road.s[0] + 5) & (s < road.s[-1] - 5) & (road.kind[road.index(s)] != TUNNEL)
        return car_poses(xy, z, h + np.pi), present


def make_traffic(rng: np.random.Generator, road: Road, duration: float, cfg: SimConfig, new_objects) -> Traffic:
    """Spread oncoming cars over the road so that cars keep coming during the whole sequence."""
    span = road.s[-1] + 20.0 * duration  # cars start up to `duration` seconds of driving beyond the road's end
    n = rng.poisson(cfg.world.moving_cars_per_km * span / 1000.0)
    s0 = np.sort(rng.uniform(road.s[0], span, n))
    k = road.index(np.minimum(s0, road.s[-1]))
    highway = road.kind[k] == HIGHWAY
    speed = np.where(highway, rng.uniform(18.0, 24.0, n), rng.uniform(7.0, 14.0, n))
    lane = np.where(highway, rng.integers(0, 3, n), 0)
    d = (lane + 0.5) * road.lane_width
    return Traffic(s0, speed, d, new_objects(n, "car"))
