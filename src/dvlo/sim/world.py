"""The procedural world, built around the road from a seed (spec simulator.md, "World").

Road surface (terrain grid following the road's height; asphalt, lane markings and roadside are texture), raised
sidewalks with curbs, and per stretch of scene type:

- urban: facades (brick or plaster, windows and doors are texture) at varying setbacks with gaps, walls and
  fences in the gaps, poles with signs, street trees, parked cars;
- suburban: detached houses far back, hedges, fences, many trees, a few parked cars;
- highway: median barrier, guard rails, noise walls on some stretches, light poles, sparse trees;
- tunnel: two long parallel walls and a ceiling with portals: no geometric variation along the driving direction.

Every structure is checked against the whole road (`Road.clearance`), so nothing stands on the road in sharp
turns or where a replayed trajectory passes twice. Oncoming traffic lives in traffic.py.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dvlo.sim.config import HIGHWAY, SUBURBAN, TUNNEL, URBAN, SimConfig
from dvlo.sim.mesh import Material, Mesh, MeshBuilder
from dvlo.sim.traffic import CAR, Traffic, car_poses, make_traffic
from dvlo.sim.trajectory import Trajectory, planned_duration

TUNNEL_HEIGHT = 6.0  # m, ceiling above the road
CURB_HEIGHT = 0.15  # m

# Base albedo palettes (linear RGB) per object kind; each object jitters its colour.
PALETTES = {
    "brick": [(0.50, 0.22, 0.16), (0.58, 0.32, 0.22), (0.42, 0.20, 0.16), (0.66, 0.52, 0.36), (0.48, 0.30, 0.24)],
    "plaster": [(0.82, 0.78, 0.68), (0.78, 0.70, 0.55), (0.66, 0.70, 0.74), (0.88, 0.84, 0.76), (0.74, 0.58, 0.48),
                (0.60, 0.66, 0.54), (0.85, 0.80, 0.60)],  # fmt: skip
    "car": [(0.85, 0.85, 0.85), (0.55, 0.56, 0.58), (0.08, 0.08, 0.09), (0.55, 0.08, 0.07), (0.10, 0.18, 0.42),
            (0.30, 0.30, 0.32), (0.72, 0.68, 0.55)],  # fmt: skip
    "foliage": [(0.16, 0.30, 0.09), (0.22, 0.36, 0.12), (0.28, 0.34, 0.13), (0.18, 0.26, 0.10), (0.35, 0.38, 0.14)],
    "concrete": [(0.55, 0.55, 0.53), (0.62, 0.60, 0.56), (0.48, 0.49, 0.50)],
    "fence": [(0.45, 0.32, 0.20), (0.35, 0.36, 0.36), (0.55, 0.45, 0.32)],
    "sign": [(0.10, 0.25, 0.65), (0.75, 0.10, 0.08), (0.85, 0.85, 0.82), (0.85, 0.65, 0.05)],
    "grey": [(0.5, 0.5, 0.5)],
}


@dataclass
class World:
    mesh: Mesh  # static geometry
    obj_color: np.ndarray  # [O, 3] base albedo of each object
    obj_base: np.ndarray  # [O] height of the object's foot (facade texture coordinates start there)
    obj_param: np.ndarray  # [O, 4] uniform [0, 1) numbers that vary an object's texture (window grid, posters)
    traffic: Traffic
    traj: Trajectory
    sun: np.ndarray  # [3] unit vector towards the sun

    @property
    def road(self):
        return self.traj.road

    @property
    def has_tunnel(self) -> bool:
        return bool((self.road.kind == TUNNEL).any())

    def dynamic_mesh(self, t: float) -> tuple[Mesh, np.ndarray, np.ndarray]:
        """The moving cars at time t, in the world: (mesh, car index per face [F], their poses [K, 4, 4])."""
        poses, present = self.traffic.poses(self.road, t)
        near = present & self._near_path(poses[:, :2, 3])
        k = np.flatnonzero(near)
        nv, nf = len(CAR.vertices), len(CAR.faces)
        v = np.einsum("kij,vj->kvi", poses[k, :3, :3], CAR.vertices) + poses[k, None, :3, 3]  # [K, V, 3]
        f = CAR.faces[None] + (np.arange(len(k)) * nv)[:, None, None]
        mesh = Mesh(v.reshape(-1, 3), f.reshape(-1, 3).astype(np.int32), np.tile(CAR.material, len(k)),
                    np.repeat(self.traffic.obj[k], nf).astype(np.int32))  # fmt: skip
        return mesh, np.repeat(k, nf), poses

    def _near_path(self, xy: np.ndarray) -> np.ndarray:
        d, _ = self.road.tree.query(xy, distance_upper_bound=30.0)
        return np.isfinite(d)


class _Objects:
    """The object table, filled while placing structures."""

    def __init__(self, rng: np.random.Generator) -> None:
        self.rng = rng
        self.color: list[np.ndarray] = [np.array([[0.5, 0.5, 0.5]])]  # object 0: the terrain
        self.base: list[np.ndarray] = [np.zeros(1)]
        self.param: list[np.ndarray] = [np.full((1, 4), 0.5)]
        self.n = 1

    def new(self, n: int, palette: str, base: np.ndarray | float = 0.0) -> np.ndarray:
        pal = np.asarray(PALETTES[palette])
        col = pal[self.rng.integers(0, len(pal), n)] * self.rng.uniform(0.88, 1.12, (n, 1))
        self.color.append(np.clip(col, 0, 1))
        self.base.append(np.broadcast_to(np.asarray(base, dtype=np.float64), (n,)).copy())
        self.param.append(self.rng.random((n, 4)))
        ids = np.arange(self.n, self.n + n)
        self.n += n
        return ids


def build_world(cfg: SimConfig, traj: Trajectory, seed_seq: np.random.SeedSequence) -> World:
    rng = np.random.default_rng(seed_seq)
    road = traj.road
    road._grid  # build the nearest-sample raster once here, before worker processes fork
    objs = _Objects(rng)
    mb = MeshBuilder()
    _terrain(mb, road, cfg)
    _road_edges(mb, road, objs)
    kinds = road.kind
    starts = np.flatnonzero(np.diff(np.r_[-1, kinds]) != 0)
    ends = np.r_[starts[1:], len(kinds)]
    placers = {URBAN: _urban, SUBURBAN: _suburban, HIGHWAY: _highway, TUNNEL: _tunnel}
    for a, b in zip(starts, ends):
        placers[int(kinds[a])](mb, rng, road, int(a), int(b), objs)
    traffic = make_traffic(rng, road, max(traj.times[-1] + 1.0, planned_duration(cfg)), cfg,
                           lambda n, _: objs.new(n, "car"))  # fmt: skip
    az, el = rng.uniform(0, 2 * np.pi), np.radians(rng.uniform(25, 60))
    sun = np.array([np.cos(az) * np.cos(el), np.sin(az) * np.cos(el), np.sin(el)])
    return World(mb.build(), np.concatenate(objs.color), np.concatenate(objs.base), np.concatenate(objs.param),
                 traffic, traj, sun)  # fmt: skip


# ---------------------------------------------------------------- ground


def _terrain(mb: MeshBuilder, road, cfg: SimConfig) -> None:
    """A height grid over the road's neighbourhood: fine cells near the road, coarse cells out to the horizon.

    Height = the road's height (inverse-distance weighted over the nearest centreline samples), plus hills
    away from urban roads and steep banks beside tunnels (the tunnel 'mountain').
    """
    w = cfg.world
    for cell, reach, inner, drop in ((w.terrain_fine_m, w.terrain_fine_reach, -1.0, 0.0),
                                     (w.terrain_far_m, w.terrain_far_reach, w.terrain_fine_reach - 2 * w.terrain_far_m, 0.05)):  # fmt: skip
        lo = road.xy.min(0) - reach
        hi = road.xy.max(0) + reach
        gx = np.arange(lo[0], hi[0] + cell, cell)
        gy = np.arange(lo[1], hi[1] + cell, cell)
        X, Y = np.meshgrid(gx, gy, indexing="ij")  # [NX, NY]
        pts = np.stack([X.ravel(), Y.ravel()], 1)
        dist, _ = road.tree.query(pts, distance_upper_bound=reach + 1.5 * cell)
        inside = np.isfinite(dist).reshape(X.shape)
        # A cell is kept when one corner is near the road; the coarse grid skips the fine grid's interior.
        keep = inside[:-1, :-1] | inside[1:, :-1] | inside[:-1, 1:] | inside[1:, 1:]
        if inner > 0:
            c = np.stack([(X[:-1, :-1] + cell / 2).ravel(), (Y[:-1, :-1] + cell / 2).ravel()], 1)
            dc, _ = road.tree.query(c, distance_upper_bound=inner)
            keep &= ~np.isfinite(dc).reshape(keep.shape)
        i, j = np.nonzero(keep)
        ny = X.shape[1]
        v00, v10, v01, v11 = i * ny + j, (i + 1) * ny + j, i * ny + j + 1, (i + 1) * ny + j + 1
        faces = np.concatenate([np.stack([v00, v10, v11], 1), np.stack([v00, v11, v01], 1)])
        used, remap = np.unique(faces, return_inverse=True)
        z = _ground_height(road, pts[used]) - drop  # heights only where the grid is used
        verts = np.c_[pts[used], z]
        mb.add(verts, remap.reshape(-1, 3), Material.TERRAIN, 0)


def _ground_height(road, xy: np.ndarray) -> np.ndarray:
    dist, k = road.tree.query(xy, k=6)  # [K, 6]
    wgt = 1.0 / (dist + 0.5) ** 2
    z = (road.z[k] * wgt).sum(1) / wgt.sum(1)
    kk, _, d = road.local(xy, exact=True)
    off = np.abs(d) - road.half_width[kk] - road.sidewalk[kk]
    kind = road.kind[kk]
    # Rolling hills away from the road outside towns: three fixed sinusoids (smooth, no extra noise state).
    hills = 2.5 * (np.sin(xy[:, 0] / 37.0) * np.cos(xy[:, 1] / 53.0) + 0.6 * np.sin((xy[:, 0] + xy[:, 1]) / 91.0) + 0.4)
    amp = np.where((kind == SUBURBAN) | (kind == HIGHWAY), 1.0, 0.0) * np.clip((off - 15.0) / 30.0, 0.0, 1.0)
    bank = np.where(kind == TUNNEL, np.clip((off - 2.0) * 2.0, 0.0, TUNNEL_HEIGHT + 3.0), 0.0)
    return z + amp * np.maximum(hills, 0.0) + bank


def _offset_line(road, a: int, b: int, d: np.ndarray | float, height: float | np.ndarray = 0.0, step: int = 2):
    """Polyline at lateral offset d over samples a..b (every `step` samples): (points [K, 3], sample index [K])."""
    k = np.arange(a, b, step)
    if len(k) and k[-1] != b - 1:
        k = np.r_[k, b - 1]
    dd = np.broadcast_to(np.asarray(d, dtype=np.float64), (len(road.s),))[k] if np.ndim(d) else np.full(len(k), d)
    xy = road.xy[k] + dd[:, None] * road.normal[k]
    return np.c_[xy, road.z[k] + height], k


def _clear(road, pts_xy: np.ndarray, own_offset: np.ndarray) -> np.ndarray:
    """Points that no other stretch of road comes closer to than their own (lateral offset minus curb)."""
    return road.clearance(pts_xy) >= own_offset - 0.3


def _road_edges(mb: MeshBuilder, road, objs: _Objects) -> None:
    """Curbs (a vertical step) and raised sidewalks on both sides wherever the road has them."""
    hw, sw = road.half_width, road.sidewalk
    for side in (1.0, -1.0):
        foot, k = _offset_line(road, 0, len(road.s), side * hw, step=1)
        top, _ = _offset_line(road, 0, len(road.s), side * hw, CURB_HEIGHT, step=1)
        outer, _ = _offset_line(road, 0, len(road.s), side * (hw + sw), CURB_HEIGHT, step=1)
        ok = _clear(road, foot[:, :2], np.zeros(len(k))) & (sw[k] > 0)
        ok = ok & np.r_[ok[1:], False] & (road.kind[k] == np.r_[road.kind[k][1:], -1])
        mb.add_strips(foot, top, ok, Material.CURB, 0)
        ok2 = ok & _clear(road, outer[:, :2], sw[k])
        mb.add_strips(top, outer, ok2 & np.r_[ok2[1:], False], Material.SIDEWALK, 0)


# ---------------------------------------------------------------- structures


def _row(rng, a: int, b: int, width: tuple[float, float], gap: tuple[float, float], p_gap: float):
    """Consecutive objects along s in [a, b): (centre sample, width) of each object, gaps between some."""
    out, s = [], a + rng.uniform(0, 5)
    while s < b - width[0]:
        w = rng.uniform(*width)
        if rng.random() < p_gap:
            s += rng.uniform(*gap)
            continue
        if s + w <= b:
            out.append((s + w / 2, w))
        s += w + rng.uniform(0.0, 1.5)
    return np.asarray(out).reshape(-1, 2)


def _place(road, centres: np.ndarray, d: np.ndarray):
    """Ground point, height and heading at arc-length samples `centres` [B] and lateral offsets d [B]."""
    xy, z, h = road.frame_at(centres, d)
    return np.c_[xy, z], h


def _keep(road, base: np.ndarray, yaw: np.ndarray, size: np.ndarray, min_clear: float) -> np.ndarray:
    """Footprints (four corners) outside the road by `min_clear` and not inside a tunnel stretch."""
    c, s = np.cos(yaw), np.sin(yaw)
    ok = np.ones(len(base), bool)
    for fx, fy in ((0.5, 0.5), (0.5, -0.5), (-0.5, 0.5), (-0.5, -0.5)):
        x = base[:, 0] + c * fx * size[:, 0] - s * fy * size[:, 1]
        y = base[:, 1] + s * fx * size[:, 0] + c * fy * size[:, 1]
        xy = np.c_[x, y]
        ok &= road.clearance(xy) >= min_clear
        _, k = road.tree.query(xy)
        ok &= road.kind[k] != TUNNEL
    return ok


def _boxes(mb, road, objs, centres, d, size, side_mat, top_mat, palette, min_clear, sink=0.5):
    base, yaw = _place(road, centres, d)
    keep = _keep(road, base, yaw, size, min_clear)
    base, yaw, size = base[keep], yaw[keep], size[keep]
    side_mat = np.broadcast_to(side_mat, keep.shape)[keep]
    base[:, 2] -= sink  # sink into the ground so slopes leave no gap
    size = size + np.c_[np.zeros((len(size), 2)), np.full(len(size), sink)]
    ids = objs.new(len(base), palette, base[:, 2] + sink)
    mb.add_boxes(base, yaw, size, side_mat, top_mat, ids)
    return base, yaw


def _facades(mb, rng, road, a, b, objs, side, setback, width, depth, height, p_gap, p_brick):
    row = _row(rng, a, b, width, (3.0, 14.0), p_gap)
    n = len(row)
    if n == 0:
        return row
    k = road.index(row[:, 0])
    D = rng.uniform(*depth, n)
    front = road.half_width[k] + road.sidewalk[k] + rng.uniform(*setback, n)
    size = np.c_[row[:, 1], D, rng.uniform(*height, n)]
    brick = rng.random(n) < p_brick
    mat = np.where(brick, int(Material.BRICK), int(Material.PLASTER))
    for m, pal in ((Material.BRICK, "brick"), (Material.PLASTER, "plaster")):
        sel = mat == int(m)
        _boxes(mb, road, objs, row[sel, 0], side * (front[sel] + D[sel] / 2), size[sel], int(m), Material.ROOF, pal,
               min_clear=0.3)  # fmt: skip
    return row


def _poles(mb, rng, road, a, b, objs, side, spacing, height, p_sign):
    s = np.arange(a + rng.uniform(0, spacing), b, spacing)
    k = road.index(s)
    d = side * (road.half_width[k] + 0.6)
    base, yaw = _place(road, s, d)
    keep = _keep(road, base, yaw, np.full((len(s), 3), 0.3), 0.2)
    base, yaw, s = base[keep], yaw[keep], s[keep]
    mb.add_cylinders(base, np.full(len(base), 0.09), np.full(len(base), height), Material.METAL,
                     objs.new(len(base), "grey"))  # fmt: skip
    sign = rng.random(len(base)) < p_sign
    plate = base[sign] + np.c_[np.zeros((sign.sum(), 2)), rng.uniform(2.0, 2.8, sign.sum())]
    plate[:, :2] -= side * 0.35 * np.c_[-np.sin(yaw[sign]), np.cos(yaw[sign])]
    n = len(plate)
    mb.add_boxes(plate, yaw[sign], np.c_[np.full(n, 0.06), np.full(n, 0.75), np.full(n, 0.75)], Material.SIGN,
                 Material.SIGN, objs.new(n, "sign", plate[:, 2]))  # fmt: skip


def _trees(mb, rng, road, a, b, objs, side, spacing, offset, p):
    s = np.arange(a + rng.uniform(0, spacing), b, spacing)
    s = s[rng.random(len(s)) < p]
    n = len(s)
    if n == 0:
        return
    k = road.index(s)
    d = side * (road.half_width[k] + road.sidewalk[k] + rng.uniform(*offset, n))
    base, yaw = _place(road, s, d)
    r = rng.uniform(1.4, 3.2, n)
    keep = _keep(road, base, yaw, np.c_[2 * r, 2 * r, r], 0.2)
    base, r = base[keep], r[keep]
    n = len(base)
    trunk_h = rng.uniform(1.8, 3.5, n)
    mb.add_cylinders(base - [0, 0, 0.3], rng.uniform(0.12, 0.3, n), trunk_h + 0.3 + 0.5 * r, Material.BARK,
                     objs.new(n, "fence", base[:, 2]), sides=7, cap=False)  # fmt: skip
    centre = base + np.c_[np.zeros((n, 2)), trunk_h + 0.8 * r]
    radii = np.c_[r, r, r * rng.uniform(0.8, 1.2, n)]
    mb.add_blobs(centre, radii, Material.FOLIAGE, objs.new(n, "foliage", base[:, 2]), rng)


def _parked(mb, rng, road, a, b, objs, side, p):
    slots = np.arange(a + 3.0, b - 3.0, 5.8)
    slots = slots[rng.random(len(slots)) < p]
    k = road.index(slots)
    d = side * (road.half_width[k] - 1.15)
    base, yaw = _place(road, slots, d)
    yaw = yaw + (side > 0) * np.pi + rng.normal(0, 0.03, len(yaw))
    keep = _keep(road, base, yaw, np.full((len(base), 3), 0.0) + [4.3, 1.8, 0], -road.lane_width * 0.9)
    poses = car_poses(base[keep, :2], base[keep, 2], yaw[keep])
    ids = objs.new(len(poses), "car")
    v = np.einsum("kij,vj->kvi", poses[:, :3, :3], CAR.vertices) + poses[:, None, :3, 3]
    f = CAR.faces[None] + (np.arange(len(poses)) * len(CAR.vertices))[:, None, None]
    mb.add(v.reshape(-1, 3), f.reshape(-1, 3), np.tile(CAR.material, len(poses)), np.repeat(ids, len(CAR.faces)))


def _wall(mb, road, objs, a, b, d, height, material, palette, step=2):
    """A wall strip along the road at lateral offset d (scalar or per sample) with its own object id."""
    foot, k = _offset_line(road, a, b, d, -0.3, step)
    top, _ = _offset_line(road, a, b, d, height, step)
    dd = np.abs(np.broadcast_to(np.asarray(d, float), (len(road.s),))[k]) if np.ndim(d) else np.full(len(k), abs(d))
    ok = _clear(road, foot[:, :2], dd - road.half_width[k])
    mb.add_strips(foot, top, ok & np.r_[ok[1:], False], material, objs.new(1, palette, float(road.z[a]))[0])


def _fences(mb, rng, road, a, b, objs, side, offset, p):
    """Fences in some gaps: posts every 2.5 m and two rails (the LiDAR sees through them)."""
    for s0 in np.arange(a, b - 20, 20.0)[rng.random(max(0, len(np.arange(a, b - 20, 20.0)))) < p]:
        s1 = min(b, int(s0) + int(rng.uniform(8, 20)))
        k = road.index(np.arange(s0, s1, 2.5))
        d = side * (road.half_width[k] + road.sidewalk[k] + offset)
        base, yaw = _place(road, np.arange(s0, s1, 2.5), d)
        keep = _keep(road, base, yaw, np.full((len(base), 3), 0.2), 0.1)
        h = rng.uniform(1.0, 1.8)
        ids = objs.new(1, "fence", float(base[:, 2].min(initial=0)))
        mb.add_boxes(base[keep], yaw[keep], np.c_[np.full(keep.sum(), 0.1), np.full(keep.sum(), 0.1), np.full(keep.sum(), h)],
                     Material.FENCE, Material.FENCE, np.repeat(ids, keep.sum()))  # fmt: skip
        dl = float(d[0])
        for z0 in (0.35 * h, 0.85 * h):
            lo, kk = _offset_line(road, int(s0), int(s1), dl, z0, 2)
            hi, _ = _offset_line(road, int(s0), int(s1), dl, z0 + 0.12, 2)
            ok = _clear(road, lo[:, :2], abs(dl) - road.half_width[kk])
            mb.add_strips(lo, hi, ok & np.r_[ok[1:], False], Material.FENCE, ids[0])


def _urban(mb, rng, road, a, b, objs):
    for side in (1.0, -1.0):
        _facades(mb, rng, road, a, b, objs, side, (0.0, 6.0), (8.0, 28.0), (10.0, 18.0), (7.0, 22.0), 0.25, 0.45)
        _poles(mb, rng, road, a, b, objs, side, rng.uniform(22, 35), rng.uniform(6.0, 8.0), 0.35)
        _trees(mb, rng, road, a, b, objs, side, 12.0, (-1.2, -0.8), 0.3)
        _parked(mb, rng, road, a, b, objs, side, 0.45)
        _fences(mb, rng, road, a, b, objs, side, 0.3, 0.25)
        if rng.random() < 0.5:  # a wall along part of the stretch, just behind the sidewalk (posters, graffiti)
            s0 = int(rng.uniform(a, max(a + 1, b - 60)))
            _wall(mb, road, objs, s0, min(b, s0 + 40), side * (road.half_width + road.sidewalk + 0.2),
                  rng.uniform(2.0, 3.0), Material.CONCRETE, "concrete")  # fmt: skip


def _suburban(mb, rng, road, a, b, objs):
    for side in (1.0, -1.0):
        _facades(mb, rng, road, a, b, objs, side, (5.0, 12.0), (8.0, 14.0), (8.0, 12.0), (5.0, 8.5), 0.45, 0.3)
        _trees(mb, rng, road, a, b, objs, side, 7.0, (0.5, 12.0), 0.6)
        _trees(mb, rng, road, a, b, objs, side, 9.0, (12.0, 30.0), 0.5)
        _poles(mb, rng, road, a, b, objs, side, 40.0, 7.0, 0.2)
        _parked(mb, rng, road, a, b, objs, side, 0.15)
        _fences(mb, rng, road, a, b, objs, side, 0.5, 0.35)
        hedge = _row(rng, a, b, (6.0, 20.0), (5.0, 25.0), 0.5)
        if len(hedge):
            k = road.index(hedge[:, 0])
            d = side * (road.half_width[k] + road.sidewalk[k] + 1.0)
            size = np.c_[hedge[:, 1], np.full(len(k), 0.9), rng.uniform(1.0, 1.8, len(k))]
            _boxes(mb, road, objs, hedge[:, 0], d, size, Material.HEDGE, Material.HEDGE, "foliage", 0.3)


def _highway(mb, rng, road, a, b, objs):
    # Median barrier (jersey wall) just left of the centreline; guard rails at both outer edges.
    for d in (0.25, -0.25):
        _wall(mb, road, objs, a, b, d, 0.8, Material.CONCRETE, "concrete")
    for side in (1.0, -1.0):
        rail = side * (road.half_width + 0.4)
        foot, k = _offset_line(road, a, b, rail, 0.45)
        top, _ = _offset_line(road, a, b, rail, 0.8)
        ok = _clear(road, foot[:, :2], np.full(len(k), 0.4))
        mb.add_strips(foot, top, ok & np.r_[ok[1:], False], Material.METAL, objs.new(1, "grey")[0])
        if rng.random() < 0.4:
            _wall(mb, road, objs, a, b, side * (road.half_width + 4.0), rng.uniform(3.0, 4.5), Material.CONCRETE,
                  "concrete")  # fmt: skip
        _trees(mb, rng, road, a, b, objs, side, 10.0, (10.0, 40.0), 0.35)
    _poles(mb, rng, road, a, b, objs, 1.0, 50.0, 10.0, 0.0)


def _tunnel(mb, rng, road, a, b, objs):
    """Straight parallel walls and a ceiling (lamps and posters are texture), portals at both ends."""
    W = road.half_width + road.sidewalk + 0.3  # [M] walls just behind the raised walkways
    ids = objs.new(3, "concrete", float(road.z[a]))
    for side, oid in ((1.0, ids[0]), (-1.0, ids[1])):
        foot, k = _offset_line(road, a, b, side * W, -0.3, 1)
        top, _ = _offset_line(road, a, b, side * W, TUNNEL_HEIGHT, 1)
        mb.add_strips(foot, top, np.ones(len(k), bool), Material.TUNNEL_WALL, oid)
    left, _ = _offset_line(road, a, b, W, TUNNEL_HEIGHT, 1)
    right, _ = _offset_line(road, a, b, -W, TUNNEL_HEIGHT, 1)
    mb.add_strips(left, right, np.ones(len(left), bool), Material.TUNNEL_CEILING, ids[2])
    for k in (a, b - 1):  # portal: blocks left and right of the opening and a lintel over it
        w = float(W[k])
        centres = np.array([k, k, k], dtype=float)
        d = np.array([w + 7.0, -(w + 7.0), 0.0])
        base, yaw = _place(road, centres, d)
        base[2, 2] += TUNNEL_HEIGHT
        size = np.array([[1.5, 14.0, TUNNEL_HEIGHT + 4.0], [1.5, 14.0, TUNNEL_HEIGHT + 4.0], [1.5, 2 * w, 4.0]])
        mb.add_boxes(base - [0, 0, 0.3], yaw, size + [0, 0, 0.3], Material.CONCRETE, Material.CONCRETE,
                     objs.new(3, "concrete", base[:, 2]))  # fmt: skip
