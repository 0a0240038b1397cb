"""Ego motion (spec simulator.md, "Motion"): a road from a kinematic bicycle model, or a replayed KITTI trajectory.

The world is built around the road (spec "World"): `Road` is its centreline sampled every metre of arc length,
with the scene type of each stretch. The ego vehicle drives on it:

- generated: the route is the path of a kinematic bicycle (curvature = tan(steer) / wheelbase, with bounded
  steering and steering rate, i.e. clothoid transitions), driven with a speed profile limited by acceleration,
  braking and lateral acceleration, with stops; lane changes are a smooth lateral offset from the lane centre;
  the road grade is gentle and smooth;
- replayed: the LiDAR follows a KITTI cam0 trajectory exactly and the road is laid under it (ego in the right
  lane).

World frame: z up, metres. The LiDAR (velodyne: x forward, y left, z up) sits `LidarConfig.height` above the
road; cam0 poses follow from the fixed rig calibration Tr (velodyne -> cam0).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import numpy as np
from scipy.ndimage import gaussian_filter1d, uniform_filter1d
from scipy.spatial import cKDTree

from dvlo.errors import DvloInputError
from dvlo.sim.config import HIGHWAY, PRESET_MIX, SUBURBAN, TUNNEL, URBAN, SimConfig

DS = 1.0  # m, arc-length step of the centreline samples
BEHIND_M = 80.0  # m of road laid behind the start (the LiDAR sees all around)
AHEAD_M = 200.0  # m of road laid beyond the last frame
GRID_MARGIN_M = 80.0  # m around the road covered by the nearest-sample raster
PLAN_BLOCK_S = 60.0  # s: the road is planned for whole blocks of driving time, so runs of up to 600 frames
# with one seed share one world and their common frames are identical (a 3-frame test = the demo's first frames)


def planned_duration(cfg: SimConfig) -> float:
    """Driving time the road and traffic are laid out for: the sequence's duration rounded up to whole blocks."""
    return float(np.ceil(cfg.frames / cfg.motion.rate_hz / PLAN_BLOCK_S) * PLAN_BLOCK_S)

# Lanes each way and the road's outer parts per scene type (m): (lanes, parking/shoulder, sidewalk).
CROSS_SECTION = {URBAN: (1, 2.3, 3.5), SUBURBAN: (1, 2.0, 2.0), HIGHWAY: (3, 3.0, 0.0), TUNNEL: (1, 1.5, 1.0)}
# Cruise speed range (m/s) per scene type.
CRUISE = {URBAN: (8.0, 13.0), SUBURBAN: (10.0, 15.0), HIGHWAY: (17.0, 20.0), TUNNEL: (13.0, 18.0)}


@dataclass
class Road:
    """Centreline of the road, one sample per `DS` metres of arc length."""

    s: np.ndarray  # [M] arc length (m)
    xy: np.ndarray  # [M, 2] centreline position
    z: np.ndarray  # [M] road surface height
    heading: np.ndarray  # [M] rad, direction of travel
    kind: np.ndarray  # [M] int scene type (config.URBAN ...)
    lane_width: float

    @cached_property
    def tangent(self) -> np.ndarray:  # [M, 2]
        return np.stack([np.cos(self.heading), np.sin(self.heading)], axis=1)

    @cached_property
    def normal(self) -> np.ndarray:  # [M, 2], pointing left
        return np.stack([-np.sin(self.heading), np.cos(self.heading)], axis=1)

    @cached_property
    def tree(self) -> cKDTree:
        return cKDTree(self.xy)

    @cached_property
    def lanes(self) -> np.ndarray:  # [M] lanes each way
        return np.array([CROSS_SECTION[int(k)][0] for k in range(4)])[self.kind]

    @cached_property
    def half_width(self) -> np.ndarray:  # [M] centre to curb (m): lanes plus parking lane / shoulder
        shoulder = np.array([CROSS_SECTION[k][1] for k in range(4)])[self.kind]
        return self.lanes * self.lane_width + shoulder

    @cached_property
    def sidewalk(self) -> np.ndarray:  # [M] sidewalk width beyond the curb (m)
        return np.array([CROSS_SECTION[k][2] for k in range(4)])[self.kind]

    def index(self, s: np.ndarray) -> np.ndarray:
        return np.clip(np.round(np.asarray(s) / DS).astype(np.int64), 0, len(self.s) - 1)

    def frame_at(self, s: np.ndarray, d: np.ndarray | float = 0.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Point at arc length s and lateral offset d (left +): (xy [K, 2], z [K], heading [K]), interpolated."""
        s = np.clip(np.asarray(s, dtype=np.float64), self.s[0], self.s[-1])
        x = np.interp(s, self.s, self.xy[:, 0])
        y = np.interp(s, self.s, self.xy[:, 1])
        h = np.interp(s, self.s, np.unwrap(self.heading))
        xy = np.stack([x, y], axis=-1) + np.asarray(d)[..., None] * np.stack([-np.sin(h), np.cos(h)], axis=-1)
        return xy, np.interp(s, self.s, self.z), h

    @cached_property
    def _grid(self) -> tuple[np.ndarray, float, np.ndarray]:
        """Nearest centreline sample on a 1 m raster around the road: (origin [2], cell, index [NX, NY]); -1 marks
        cells farther than GRID_MARGIN_M from the road (looked up exactly instead)."""
        cell = 1.0
        lo = self.xy.min(0) - GRID_MARGIN_M
        n = np.ceil((self.xy.max(0) + GRID_MARGIN_M - lo) / cell).astype(int) + 1
        gx, gy = np.meshgrid(lo[0] + cell * np.arange(n[0]), lo[1] + cell * np.arange(n[1]), indexing="ij")
        _, k = self.tree.query(np.stack([gx.ravel(), gy.ravel()], 1), distance_upper_bound=GRID_MARGIN_M)
        k = np.where(k >= len(self.s), -1, k)  # the tree returns len(s) for cells beyond the bound
        return lo, cell, k.reshape(gx.shape).astype(np.int32)

    def nearest(self, xy: np.ndarray) -> np.ndarray:
        """Index of the nearest centreline sample [K]: raster lookup near the road (exact to ~1 m), k-d tree beyond."""
        lo, cell, grid = self._grid
        ij = np.floor((xy - lo) / cell + 0.5).astype(np.int64)
        i = np.clip(ij[:, 0], 0, grid.shape[0] - 1)
        j = np.clip(ij[:, 1], 0, grid.shape[1] - 1)
        k = grid[i, j].astype(np.int64)
        far = (k < 0) | (ij[:, 0] != i) | (ij[:, 1] != j)
        if far.any():
            k[far] = self.tree.query(xy[far])[1]
        return k

    def local(self, xy: np.ndarray, exact: bool = False) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Road coordinates of points: (sample index [K], arc length s [K], signed lateral offset d [K]).

        exact=False uses the raster (points within GRID_MARGIN_M of the road); exact=True the k-d tree.
        """
        k = self.tree.query(xy)[1] if exact else self.nearest(xy)
        rel = xy - self.xy[k]
        s = self.s[k] + (rel * self.tangent[k]).sum(-1)
        d = (rel * self.normal[k]).sum(-1)
        return k, s, d

    def clearance(self, xy: np.ndarray) -> np.ndarray:
        """How far points stand outside the road's curbs (m, negative inside), against every stretch of road.

        Checking all nearby centreline samples (not only the nearest) keeps structures off the road in sharp
        turns and where a replayed trajectory passes the same place twice.
        """
        dist, k = self.tree.query(xy, k=8, distance_upper_bound=60.0)  # [K, 8]
        hw = np.where(np.isfinite(dist), self.half_width[np.minimum(k, len(self.s) - 1)], 0.0)
        gap = np.where(np.isfinite(dist), dist - hw, np.inf)
        return gap.min(axis=1)


@dataclass
class Trajectory:
    """Ego motion of one sequence: LiDAR poses in the world, and the KITTI cam0 poses written to poses/XX.txt."""

    lidar_poses: np.ndarray  # [n, 4, 4] T_world_lidar
    cam_poses: np.ndarray  # [n, 4, 4] cam0 pose in cam0 of frame 0 (pose 0 = I)
    times: np.ndarray  # [n] s
    ego_s: np.ndarray  # [n] arc length of the ego vehicle along the road
    road: Road


def _segment_kinds(rng: np.random.Generator, length: float, preset: str, seg_m: tuple[float, float]) -> np.ndarray:
    """Stretches of scene types along the road: [(s_start, kind)] as an [S, 2] array. The first stretch (where
    the sequence starts) has the preset's main type, so short sequences show what the preset is about."""
    mix = np.asarray(PRESET_MIX[preset])
    out, s, kind = [], 0.0, int(np.argmax(mix))
    while s < length:
        seg = rng.uniform(*seg_m) * (1.6 if kind == TUNNEL else 1.0)
        if not out:
            seg += BEHIND_M + 200.0  # the start is well inside the first stretch
        out.append((s, kind))
        s += seg
        kind = int(rng.choice(4, p=mix / mix.sum()))
    return np.asarray(out)


def _kinds_at(segments: np.ndarray, s: np.ndarray) -> np.ndarray:
    return segments[np.searchsorted(segments[:, 0], s, side="right") - 1, 1].astype(np.int64)


def _curvature(rng: np.random.Generator, kind: np.ndarray, cfg: SimConfig) -> np.ndarray:
    """Curvature profile of the bicycle's path: straights, gentle curves and (urban, suburban) 90-degree turns."""
    M = len(kind)
    kappa = np.zeros(M)
    k = int(BEHIND_M + 60)  # keep the start straight
    while k < M:
        t = int(kind[k])
        r = rng.random()
        if t == TUNNEL:
            n, c = 40, 0.0  # tunnels are straight: the LiDAR-degenerate case (spec "Scene types")
        elif t in (URBAN, SUBURBAN) and r < 0.25:
            radius = rng.uniform(14.0, 25.0)
            n = int(round(np.pi / 2 * radius / DS))  # a 90-degree turn
            c = rng.choice([-1.0, 1.0]) / radius
        elif r < 0.6:
            n, c = int(rng.uniform(40, 160)), 0.0
        else:
            radius = rng.uniform(800, 2500) if t == HIGHWAY else rng.uniform(120, 500)
            n, c = int(rng.uniform(50, 150)), rng.choice([-1.0, 1.0]) / radius
        kappa[k : k + n] = c
        k += n + int(rng.uniform(20, 60))  # a straight piece after every manoeuvre
    # Bounded steering angle, then bounded steering rate: a 12 m box filter turns steps into clothoid ramps.
    max_kappa = np.tan(np.radians(cfg.motion.max_steer_deg)) / cfg.motion.wheelbase
    kappa = uniform_filter1d(np.clip(kappa, -max_kappa, max_kappa), size=int(12 / DS), mode="nearest")
    return np.where(kind == TUNNEL, kappa * (uniform_filter1d((kind != TUNNEL) * 1.0, 30) > 0.5), kappa)


def _grade(rng: np.random.Generator, kind: np.ndarray, cfg: SimConfig) -> np.ndarray:
    """Gentle, smooth grades (a sum of long sinusoids), flat in tunnels."""
    s = np.arange(len(kind)) * DS
    g = sum(rng.uniform(-1, 1) * np.sin(2 * np.pi * s / rng.uniform(200, 900) + rng.uniform(0, 6.3)) for _ in range(3))
    g = g / 3 * cfg.motion.max_grade
    flat = gaussian_filter1d((kind != TUNNEL) * 1.0, 20.0)
    return g * flat


def _speed_profile(rng: np.random.Generator, road: Road, kappa: np.ndarray, s0: float, cfg: SimConfig):
    """Speed along the road (m/s), limited by cruise speed, lateral acceleration, acceleration and braking."""
    m = cfg.motion
    M = len(road.s)
    seg_id = np.cumsum(np.r_[0, np.diff(road.kind) != 0])
    cruise_of_seg = {int(i): rng.uniform(*CRUISE[int(road.kind[np.argmax(seg_id == i)])]) for i in np.unique(seg_id)}
    cap = np.array([cruise_of_seg[int(i)] for i in seg_id])
    cap = np.minimum(cap, np.sqrt(m.lateral_accel / np.maximum(np.abs(kappa), 1e-6)))
    cap = np.minimum(cap, m.max_speed)
    # Stops (traffic lights) in urban and suburban stretches, not right at the start.
    stops = []
    s = s0 + rng.exponential(m.stop_every_m) + 40.0
    while s < road.s[-1] - 50:
        k = int(s / DS)
        if road.kind[k] in (URBAN, SUBURBAN):
            stops.append(k)
            cap[k] = 0.0
        s += rng.exponential(m.stop_every_m) + 60.0
    v = cap.copy()
    k0 = int(s0 / DS)
    v[k0] = min(cap[k0], 0.7 * cap[k0] + 0.3 * cap.max())
    for k in range(k0 + 1, M):  # acceleration limit: v^2 <= v_prev^2 + 2 a ds
        v[k] = min(v[k], np.sqrt(v[k - 1] ** 2 + 2 * m.accel * DS))
    for k in range(M - 2, k0 - 1, -1):  # braking limit
        v[k] = min(v[k], np.sqrt(v[k + 1] ** 2 + 2 * m.decel * DS))
    dwell = {k: rng.uniform(*m.stop_seconds) for k in stops}
    return v, dwell


def generate_trajectory(cfg: SimConfig, seed_seq: np.random.SeedSequence) -> Trajectory:
    """Drive a kinematic bicycle along a procedurally generated road for `cfg.frames` frames."""
    rng = np.random.default_rng(seed_seq)
    length = BEHIND_M + cfg.motion.max_speed * planned_duration(cfg) + AHEAD_M
    s = np.arange(0.0, length + DS, DS)
    segments = _segment_kinds(rng, length, cfg.world.preset, cfg.world.segment_m)
    kind = _kinds_at(segments, s)
    kappa = _curvature(rng, kind, cfg)
    heading = np.cumsum(kappa) * DS
    xy = np.cumsum(np.stack([np.cos(heading), np.sin(heading)], 1), 0) * DS
    xy -= xy[int(BEHIND_M / DS)]
    z = np.cumsum(_grade(rng, kind, cfg)) * DS
    z -= z[int(BEHIND_M / DS)]
    road = Road(s, xy, z, heading, kind, cfg.world.lane_width)

    # Lane changes: the ego holds a lane of its side of the road and now and then moves to another
    # (multi-lane stretches only); the 50 m filter makes each change a smooth ~3 s manoeuvre.
    lane = np.zeros(len(s))
    k = 0
    while k < len(s):
        n = int(rng.uniform(150, 400))
        lanes = int(road.lanes[k])
        lane[k : k + n] = rng.integers(0, lanes) if road.kind[k] == HIGHWAY else 0
        k += n
    lane = np.minimum(lane, road.lanes - 1)
    offset = uniform_filter1d(-(lane + 0.5) * road.lane_width, size=int(50 / DS), mode="nearest")

    s0 = BEHIND_M
    v, dwell = _speed_profile(rng, road, kappa, s0, cfg)
    k0 = int(s0 / DS)
    vk = v[k0:]
    dt = 2 * DS / np.maximum(vk[:-1] + vk[1:], 1e-6)  # exact for constant acceleration between samples
    t_s = np.r_[0.0, np.cumsum(dt)]
    ss = s[k0:]
    # A stop is the same arc length at two times (arrival, departure).
    for kk in sorted(dwell, reverse=True):
        j = kk - k0
        if 0 <= j < len(ss):
            t_s = np.r_[t_s[: j + 1], t_s[j:] + dwell[kk]]
            ss = np.r_[ss[: j + 1], ss[j:]]
    times = np.arange(cfg.frames) / cfg.motion.rate_hz
    ego_s = np.interp(times, t_s, ss)

    d = np.interp(ego_s, s, offset)
    dd = np.interp(ego_s, s, np.gradient(offset, DS))
    xy_e, z_e, h_e = road.frame_at(ego_s, d)
    yaw = h_e + np.arctan(dd)
    pitch = np.arctan(np.interp(ego_s, s, np.gradient(road.z, DS)))
    lidar = _lidar_poses(xy_e, z_e + cfg.lidar.height, yaw, pitch)
    return Trajectory(lidar, _cam_poses(lidar), times, ego_s, road)


def _lidar_poses(xy: np.ndarray, z: np.ndarray, yaw: np.ndarray, pitch: np.ndarray) -> np.ndarray:
    """T_world_lidar [n, 4, 4] = [Rz(yaw) Ry(-pitch) | (x, y, z)]: nose up when climbing."""
    cy, sy, cp, sp = np.cos(yaw), np.sin(yaw), np.cos(-pitch), np.sin(-pitch)
    T = np.tile(np.eye(4), (len(yaw), 1, 1))
    T[:, 0, :3] = np.stack([cy * cp, -sy, cy * sp], 1)
    T[:, 1, :3] = np.stack([sy * cp, cy, sy * sp], 1)
    T[:, 2, :3] = np.stack([-sp, np.zeros_like(sp), cp], 1)
    T[:, 0, 3], T[:, 1, 3], T[:, 2, 3] = xy[:, 0], xy[:, 1], z
    return T


def _cam_poses(lidar: np.ndarray) -> np.ndarray:
    """KITTI poses: P_i = Tr T_wl0^-1 T_wl_i Tr^-1, the cam0 pose in cam0 of frame 0."""
    from dvlo.sim.camera import TR

    rel = np.linalg.inv(lidar[0]) @ lidar
    return TR @ rel @ np.linalg.inv(TR)


def replay_trajectory(cfg: SimConfig, poses_path: str | Path, seed_seq: np.random.SeedSequence) -> Trajectory:
    """Follow a KITTI cam0 trajectory (its first `cfg.frames` poses) and lay the road under it."""
    from dvlo.sim.camera import TR
    from dvlo.trajectory import read_kitti_poses

    path = Path(poses_path)
    poses = read_kitti_poses(path)
    if len(poses) < cfg.frames:
        raise DvloInputError(path, f"holds {len(poses)} poses but {cfg.frames} frames were asked for")
    P = np.linalg.inv(poses[0]) @ poses[: cfg.frames]  # re-based so pose 0 = I (a no-op for KITTI files)
    if not np.allclose(P[:, :3, :3] @ P[:, :3, :3].transpose(0, 2, 1), np.eye(3), atol=1e-4):
        raise DvloInputError(path, "a pose's rotation block is not a rotation matrix")
    lidar = np.linalg.inv(TR) @ P @ TR  # T_world_lidar with world = LiDAR frame 0 (z up)
    rng = np.random.default_rng(seed_seq)

    # Road under the path: resample the ego path by arc length, extend it straight behind and ahead.
    pos = lidar[:, :3, 3]
    step = np.linalg.norm(np.diff(pos[:, :2], axis=0), axis=1)
    keep = np.r_[True, step > 0.02]
    p, arc = pos[keep], np.r_[0.0, np.cumsum(step[keep[1:]])]
    fwd0 = lidar[0, :2, 0] / np.linalg.norm(lidar[0, :2, 0])
    fwd1 = lidar[-1, :2, 0] / np.linalg.norm(lidar[-1, :2, 0])
    s_path = np.arange(0.0, arc[-1] + 1e-9, DS) if arc[-1] > 0 else np.zeros(1)
    core = np.stack([np.interp(s_path, arc, p[:, i]) for i in range(3)], 1)
    back = core[0] - np.r_[fwd0, 0.0] * np.arange(BEHIND_M, 0, -DS)[:, None]
    ahead = core[-1] + np.r_[fwd1, 0.0] * np.arange(DS, AHEAD_M, DS)[:, None]
    ego_line = np.concatenate([back, core, ahead])
    smooth = gaussian_filter1d(ego_line[:, :2], 2.0, axis=0, mode="nearest")
    heading = np.unwrap(np.arctan2(*np.gradient(smooth, axis=0).T[::-1]))
    s = np.arange(len(ego_line)) * DS
    normal = np.stack([-np.sin(heading), np.cos(heading)], 1)
    centre = ego_line[:, :2] + normal * cfg.world.lane_width / 2  # ego in the right lane of a two-lane road
    kappa = np.gradient(heading, DS)
    segments = _segment_kinds(rng, s[-1] + DS, cfg.world.preset, cfg.world.segment_m)
    kind = _kinds_at(segments, s)
    # Tunnels only where the replayed path is straight enough for straight parallel walls.
    for k0 in np.flatnonzero(np.diff(np.r_[-1, kind]) != 0):
        k1 = k0 + np.argmax(np.r_[kind[k0:] != kind[k0], True])
        if kind[k0] == TUNNEL and np.abs(kappa[k0:k1]).max(initial=0) > 1 / 400:
            kind[k0:k1] = URBAN
    road = Road(s, centre, ego_line[:, 2] - cfg.lidar.height, heading, kind, cfg.world.lane_width)
    ego_s = BEHIND_M + np.interp(np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(pos[:, :2], axis=0), axis=1))], arc, arc)
    times = np.arange(cfg.frames) / cfg.motion.rate_hz
    return Trajectory(lidar, P, times, ego_s, road)
