"""Solid procedural textures from the hit position and the surface (spec simulator.md, "Textures"), and shading.

Every texture is a function of the hit's world position, its face normal, its material and its object's random
parameters: brick courses and plaster with windows and doors, asphalt grain with lane markings and crosswalks,
paving slabs, grass and foliage noise, concrete panels with posters and graffiti, tiled tunnel walls with lamps.
Noise comes from one periodic value-noise tile (generated here, the spec's "small image atlas that the project
generates itself") sampled bilinearly at several scales. Patterns finer than ~2 px fade to their mean
(`_lod`), so distant surfaces do not alias into noise.

Shading is sun + ambient Lambertian (shadows are not simulated); inside tunnels the light comes from lamps that
repeat along the tunnel.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np
from scipy.ndimage import gaussian_filter

from dvlo.sim.config import HIGHWAY, SUBURBAN, TUNNEL, URBAN
from dvlo.sim.mesh import Material as M

TILE = 256


def _c(v) -> np.ndarray:
    """A constant colour / vector in float32, so texture arithmetic stays float32 (half the memory traffic)."""
    return np.asarray(v, dtype=np.float32)


SKY_ZENITH = _c([0.25, 0.45, 0.80])
SKY_HORIZON = _c([0.72, 0.78, 0.84])
SUN_COLOR = _c([1.05, 1.0, 0.92])
AMBIENT = _c([0.40, 0.43, 0.48])
LAMP_COLOR = _c([1.0, 0.86, 0.62])

# Near-infrared albedo scale per material: the LiDAR's reflectance (vegetation is bright in NIR, glass and
# tyres dark, paint and signs retro-reflective).
NIR_SCALE = np.ones(len(M))
for _m, _s in {M.FOLIAGE: 2.2, M.HEDGE: 2.0, M.CAR_GLASS: 0.4, M.TIRE: 0.6, M.SIGN: 2.5, M.METAL: 1.2}.items():
    NIR_SCALE[_m] = _s


@lru_cache(maxsize=1)
def noise_tile() -> np.ndarray:
    """[TILE, TILE] periodic smooth noise in [0, 1] with mean 0.5 (fixed: the texture atlas of every world)."""
    rng = np.random.default_rng(20240601)
    a = gaussian_filter(rng.standard_normal((TILE, TILE)), 1.6, mode="wrap")
    b = gaussian_filter(rng.standard_normal((TILE, TILE)), 5.0, mode="wrap")
    n = a / a.std() * 0.7 + b / b.std() * 0.3
    return np.clip(0.5 + 0.17 * n, 0.0, 1.0).astype(np.float32)


def noise(u: np.ndarray, v: np.ndarray, scale: float) -> np.ndarray:
    """Bilinear sample of the noise tile at (u, v) metres; one tile texel = `scale` metres."""
    t = noise_tile()
    x, y = u / scale, v / scale
    x0, y0 = np.floor(x), np.floor(y)
    fx, fy = (x - x0).astype(np.float32), (y - y0).astype(np.float32)
    i0, j0 = x0.astype(np.int64) & (TILE - 1), y0.astype(np.int64) & (TILE - 1)
    i1, j1 = (i0 + 1) & (TILE - 1), (j0 + 1) & (TILE - 1)
    top = t[i0, j0] * (1 - fy) + t[i0, j1] * fy
    bot = t[i1, j0] * (1 - fy) + t[i1, j1] * fy
    return top * (1 - fx) + bot * fx


def hash01(*ints: np.ndarray) -> np.ndarray:
    """Deterministic per-cell random numbers in [0, 1) from integer cell coordinates."""
    h = np.uint64(1469598103934665603)
    for i in ints:
        h = (h ^ np.asarray(i).astype(np.int64).astype(np.uint64)) * np.uint64(1099511628211)
        h ^= h >> np.uint64(29)
    return ((h * np.uint64(2654435761)) >> np.uint64(40)).astype(np.float32) / np.float32(1 << 24)


def _lod(size: float | np.ndarray, footprint: np.ndarray) -> np.ndarray:
    """Weight of a pattern of `size` metres seen with `footprint` metres per pixel: 1 when >= 3 px, 0 below 1.5."""
    return np.clip((np.asarray(size) / footprint - 1.5) / 1.5, 0.0, 1.0)


def _fract(x):
    return x - np.floor(x)


def _mix(a, b, w):
    w = np.asarray(w)[..., None] if np.ndim(w) else w
    return a * (1 - w) + b * w


def surface_coords(p: np.ndarray, n: np.ndarray, base_z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """2-D texture coordinates: along-face horizontal and height above the object's foot for walls, (x, y) else."""
    vertical = np.abs(n[:, 2]) < 0.5
    t = np.stack([-n[:, 1], n[:, 0]], 1)
    t /= np.maximum(np.linalg.norm(t, axis=1, keepdims=True), 1e-9)
    a = np.where(vertical, (p[:, :2] * t).sum(1), p[:, 0])
    b = np.where(vertical, p[:, 2] - base_z, p[:, 1])
    return a, b


def albedo(world, p, n, mat, obj, footprint) -> np.ndarray:
    """Linear RGB albedo [N, 3] of hits at p [N, 3] with facing normals n [N, 3], material [N], object [N]."""
    out = np.empty((len(p), 3), np.float32)
    color, base, param = _object_tables(world)
    order = np.argsort(mat.astype(np.int8), kind="stable")  # one radix sort instead of a pass per material
    sorted_mat = mat[order]
    cuts = np.flatnonzero(np.r_[True, sorted_mat[1:] != sorted_mat[:-1], True])
    for lo, hi in zip(cuts[:-1], cuts[1:]):
        i = order[lo:hi]
        o = obj[i]
        pi, ni = p[i].astype(np.float32), n[i].astype(np.float32)
        a, b = surface_coords(pi, ni, base[o])
        fn = _SHADERS.get(int(sorted_mat[lo]), _plain)
        out[i] = fn(world, pi, ni, a, b, color[o], param[o], o, footprint[i].astype(np.float32))
    return np.clip(out, 0.0, 1.0)


def _object_tables(world) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """float32 copies of the world's object tables (colour [O, 3], foot height [O], parameters [O, 4]), cached."""
    cached = getattr(world, "_tables32", None)
    if cached is None:
        cached = tuple(np.asarray(t, np.float32) for t in (world.obj_color, world.obj_base, world.obj_param))
        world._tables32 = cached
    return cached


def _plain(world, p, n, a, b, col, par, obj, fp):
    return col * (0.85 + 0.3 * noise(a, b, 0.3))[:, None]


def _facade(world, p, n, a, b, col, par, obj, fp, brick: bool):
    if brick:
        row = np.floor(b / 0.075)
        x = a / 0.225 + 0.5 * (row % 2)
        cell = np.floor(x)
        mortar = (_fract(b / 0.075) < 0.14) | (_fract(x) < 0.045)
        var = 0.82 + 0.36 * hash01(row, cell, obj)
        wall = col * var[:, None]
        wall = _mix(wall, _c([0.62, 0.6, 0.56]), mortar * 1.0)
        mean = col * 0.85 + 0.15 * _c([0.62, 0.6, 0.56])
        wall = _mix(mean[None] if mean.ndim == 1 else mean, wall, _lod(0.075, fp))
        wall = wall * (0.9 + 0.2 * noise(a, b, 0.8))[:, None]
    else:
        wall = col * (0.86 + 0.18 * noise(a, b, 0.15) * _lod(0.15, fp) + 0.14 * noise(a + 91, b, 1.2))[:, None]
        wall = wall * (1.0 - 0.25 * np.clip(1.0 - b / 1.2, 0, 1) * noise(a, b, 0.4))[:, None]  # grime at the foot
    # Windows and doors: a grid of bays and floors set by the object's parameters.
    floor_h = 3.0 + 0.6 * par[:, 0]
    bay = 2.4 + 1.8 * par[:, 1]
    win_w = 0.38 + 0.3 * par[:, 2]
    fa, fb = _fract(a / bay), _fract(b / floor_h)
    floor, bay_i = np.floor(b / floor_h), np.floor(a / bay)
    in_x = np.abs(fa - 0.5) < win_w / 2
    in_y = (fb > 0.28) & (fb < 0.82)
    frame_x = np.abs(np.abs(fa - 0.5) - win_w / 2) < 0.06 / bay
    frame_y = (np.abs(fb - 0.28) < 0.06 / floor_h) | (np.abs(fb - 0.82) < 0.06 / floor_h)
    door = (floor == 0) & (hash01(bay_i, obj, 7) < 0.22) & (np.abs(fa - 0.5) < 0.2) & (fb < 0.72)
    window = (floor >= 0) & in_x & in_y & ~((floor == 0) & door)
    frame = (floor >= 0) & ((frame_x & (in_y | frame_y)) | (frame_y & in_x)) & ~window
    lit = hash01(bay_i, floor, obj)
    glass = _c([0.07, 0.09, 0.12]) + (0.12 + 0.25 * fb)[:, None] * _c([0.55, 0.65, 0.8])
    glass = glass * (0.6 + 0.8 * lit)[:, None] + (lit > 0.9)[:, None] * _c([0.35, 0.3, 0.15])
    frame_col = np.where((par[:, 3] < 0.5)[:, None], _c([0.85, 0.85, 0.82]), _c([0.25, 0.2, 0.16]))
    wall = np.where(frame[:, None], frame_col, wall)
    wall = np.where(window[:, None], glass, wall)
    wall = np.where(door[:, None], _c([0.28, 0.18, 0.1]) * (0.8 + 0.4 * hash01(bay_i, obj))[:, None], wall)
    return wall


def _brick(*args):
    return _facade(*args, brick=True)


def _plaster(*args):
    return _facade(*args, brick=False)


def road_markings(world, p: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(paint mask [N], on-road mask [N], road sample [N], lateral offset d [N]) of ground points p [N, 3]."""
    road = world.road
    k, s, d = road.local(p[:, :2])
    hw, kind, lanes, w = road.half_width[k], road.kind[k], road.lanes[k], road.lane_width
    on_road = np.abs(d) <= hw
    paint = np.zeros(len(p), bool)
    ad = np.abs(d)
    # Centre line: dashed 3 m / 6 m in towns, solid double in tunnels; highways have a barrier instead.
    centre = ad < 0.07
    dash_town = _fract(s / 9.0) < 1 / 3
    paint |= centre & (((kind == URBAN) | (kind == SUBURBAN)) & dash_town | (kind == TUNNEL))
    # Lane lines between lanes of one direction: dashed 6 m / 12 m.
    lane_pos = np.abs(ad / w - np.round(ad / w)) * w < 0.075
    inner = (np.round(ad / w) >= 1) & (np.round(ad / w) <= lanes - 1)
    paint |= lane_pos & inner & (_fract(s / 18.0) < 1 / 3)
    # Solid edge lines at the outer lanes (highway, tunnel) and the parking lane line in towns.
    edge = np.abs(ad - lanes * w) < 0.08
    paint |= edge & ((kind == HIGHWAY) | (kind == TUNNEL) | (_fract(s / 2.0) < 0.5))
    # Crosswalks in towns every ~120 m: stripes across the road.
    cw_cell = np.floor(s / 120.0)
    cw = (kind == URBAN) & (hash01(cw_cell, 3) < 0.6) & (np.abs(_fract(s / 120.0) * 120.0 - 60.0) < 2.0)
    paint |= cw & (_fract(d / 1.0) < 0.5) & (ad < lanes * w)
    return paint & on_road, on_road, k, d


def _terrain(world, p, n, a, b, col, par, obj, fp):
    paint, on_road, k, d = road_markings(world, p)
    kind = world.road.kind[k]
    x, y = p[:, 0], p[:, 1]
    grain = 0.5 + (noise(x, y, 0.03) - 0.5) * _lod(0.06, fp) * 2.0
    patch = noise(x + 37, y - 11, 1.5)
    asphalt = (0.17 + 0.09 * grain + 0.08 * patch)[:, None] * _c([1.0, 1.0, 1.02])
    asphalt = _mix(asphalt, _c([0.78, 0.78, 0.74]) * (0.85 + 0.15 * grain)[:, None], paint * 1.0)
    g1, g2 = noise(x, y, 0.08) * _lod(0.16, fp) + 0.5 * (1 - _lod(0.16, fp)), noise(x - 5, y + 9, 2.0)
    grass = _c([0.17, 0.28, 0.08]) * (0.6 + 0.8 * g1)[:, None] * (0.7 + 0.6 * g2)[:, None]
    dirt = _c([0.38, 0.32, 0.24]) * (0.75 + 0.5 * g1)[:, None]
    grass = _mix(grass, dirt, np.clip((g2 - 0.62) * 6, 0, 1))
    paving = _c([0.5, 0.48, 0.45]) * (0.8 + 0.4 * noise(x, y, 0.2))[:, None]
    off = np.where((kind == URBAN)[:, None], paving, grass)
    return np.where(on_road[:, None], asphalt, off)


def _sidewalk(world, p, n, a, b, col, par, obj, fp):
    x, y = p[:, 0], p[:, 1]
    seam = ((_fract(x / 0.6) < 0.04) | (_fract(y / 0.6) < 0.04)) * _lod(0.6, fp)
    base = (0.52 + 0.12 * noise(x, y, 0.1) * _lod(0.1, fp) + 0.08 * noise(x, y, 1.0))
    return (base * (1 - 0.35 * seam))[:, None] * _c([1.0, 0.98, 0.94])


def _curb(world, p, n, a, b, col, par, obj, fp):
    return (0.6 + 0.1 * noise(a, b, 0.1))[:, None] * _c([1.0, 1.0, 0.97])


def _roof(world, p, n, a, b, col, par, obj, fp):
    tint = np.where((par[:, 0] < 0.4)[:, None], _c([0.42, 0.2, 0.15]), _c([0.28, 0.28, 0.29]))
    return tint * (0.8 + 0.4 * noise(a, b, 0.25))[:, None]


def _posters_graffiti(a, b, obj, base):
    """Posters (coloured rectangles with stripes and 'text' lines) and graffiti blobs on walls below 3 m."""
    cell = np.floor(a / 4.0)
    h = hash01(cell, obj, 11)
    fa = _fract(a / 4.0) * 4.0
    poster = (h < 0.35) & (fa > 0.5) & (fa < 2.9) & (b > 0.7) & (b < 2.2)
    hue = np.stack([hash01(cell, obj, k) for k in (1, 2, 3)], 1)
    stripes = (_fract(b * (1 + 3 * hash01(cell, 5)) + fa * hash01(cell, 6)) < 0.5)[:, None]
    text = ((_fract(b / 0.12) < 0.5) & (_fract(fa / 0.09) < 0.6) & (b < 1.2))[:, None]
    pcol = np.where(stripes, hue, 1 - hue) * 0.9
    pcol = np.where(text, 0.1, pcol)
    out = np.where(poster[:, None], pcol, base)
    g = noise(a + 13 * obj, b, 0.35)
    graffiti = (hash01(cell, obj, 21) < 0.3) & (b < 2.6) & (g > 0.6)
    gcol = np.stack([noise(a, b + k * 50, 1.5) for k in range(3)], 1) * 1.6 - 0.3
    gcol = np.where((g < 0.63)[:, None], 0.05, np.clip(gcol, 0.05, 1.0))  # dark outline
    return np.where(graffiti[:, None], gcol, out)


def _concrete(world, p, n, a, b, col, par, obj, fp):
    seam = (_fract(a / 3.0) < 0.012) * _lod(0.05, fp)
    streak = noise(a * 4.0, b * 0.15, 1.0)
    base = col * (0.85 + 0.2 * noise(a, b, 0.12) * _lod(0.12, fp) + 0.2 * (streak - 0.5))[:, None]
    base = base * (1 - 0.5 * seam)[:, None]
    return _posters_graffiti(a, b, obj, base)


def _tunnel_wall(world, p, n, a, b, col, par, obj, fp):
    tile = ((_fract(a / 0.25) < 0.06) | (_fract(b / 0.25) < 0.06)) * _lod(0.25, fp)
    base = _c([0.78, 0.76, 0.68]) * (0.9 + 0.15 * noise(a, b, 0.15))[:, None] * (1 - 0.3 * tile)[:, None]
    grime = np.clip(1.0 - b / 2.2, 0, 1) * noise(a * 0.5, b * 2, 0.6)
    base = base * (1 - 0.6 * grime)[:, None]
    band = (b > 0.2) & (b < 0.6)  # a painted band along the wall, interrupted by black/yellow hazard marks
    hazard = _fract((a + b) / 0.6) < 0.5
    base = np.where(band[:, None], np.where(hazard[:, None], _c([0.8, 0.65, 0.05]), 0.05), base)
    # Ads every ~30 m and green emergency signs every ~60 m.
    cell = np.floor(a / 30.0)
    fa = _fract(a / 30.0) * 30.0
    ad = (hash01(cell, obj, 4) < 0.7) & (fa > 4) & (fa < 10) & (b > 1.2) & (b < 3.4)
    hue = np.stack([hash01(cell, obj, k) for k in (1, 2, 3)], 1)
    motif = (_fract(fa * (0.5 + hash01(cell, 8)) + np.sin(b * 3.0 * (1 + hash01(cell, 9)))) < 0.5)[:, None]
    base = np.where(ad[:, None], np.where(motif, hue, hue[:, [2, 0, 1]] * 0.6), base)
    sign = (np.abs(_fract(a / 60.0) * 60 - 20.0) < 0.5) & (b > 2.2) & (b < 2.8)
    return np.where(sign[:, None], _c([0.05, 0.5, 0.15]), base)


def _tunnel_ceiling(world, p, n, a, b, col, par, obj, fp):
    _, s, d = world.road.local(p[:, :2])
    lamp = (np.abs(_fract(s / 8.0) - 0.5) < 0.12) & (np.abs(np.abs(d) - 2.5) < 0.3)
    base = _c([0.3, 0.3, 0.31]) * (0.8 + 0.4 * noise(p[:, 0], p[:, 1], 0.5))[:, None]
    return np.where(lamp[:, None], 1.0, base)


def _foliage(world, p, n, a, b, col, par, obj, fp):
    x, y, z = p[:, 0], p[:, 1], p[:, 2]
    leaf = noise(x + 0.6 * z, y - 0.4 * z, 0.05) * _lod(0.1, fp) + 0.5 * (1 - _lod(0.1, fp))
    clump = noise(x - 0.5 * z + 17, y + 0.7 * z, 0.35)
    return col * (0.45 + 0.7 * leaf + 0.6 * (clump - 0.5))[:, None]


def _hedge(*args):
    return _foliage(*args) * 0.8


def _bark(world, p, n, a, b, col, par, obj, fp):
    return _c([0.3, 0.22, 0.15]) * (0.7 + 0.6 * noise(a * 6.0, p[:, 2] * 0.5, 0.4))[:, None]


def _sign(world, p, n, a, b, col, par, obj, fp):
    border = (b < 0.07) | (b > 0.68)
    bar = (b > 0.3) & (b < 0.45)
    face = np.where(border[:, None] | bar[:, None], 0.9, col)
    return face


def _car_paint(world, p, n, a, b, col, par, obj, fp):
    return col * (0.95 + 0.1 * noise(a, b, 0.5))[:, None]


def _car_glass(world, p, n, a, b, col, par, obj, fp):
    return _c([0.05, 0.06, 0.08]) + 0.15 * noise(a, b, 0.4)[:, None] * _c([0.6, 0.7, 0.8])


def _tire(world, p, n, a, b, col, par, obj, fp):
    return np.full((len(p), 3), 0.04, np.float32)


def _fence(world, p, n, a, b, col, par, obj, fp):
    plank = _fract(a / 0.14) < 0.12
    return col * (0.8 + 0.4 * noise(a * 3, b * 0.3, 0.3) - 0.3 * plank)[:, None]


def _metal(world, p, n, a, b, col, par, obj, fp):
    return (0.45 + 0.1 * noise(a, b, 0.2))[:, None] * _c([1.0, 1.0, 1.03])


_SHADERS = {
    M.TERRAIN: _terrain, M.SIDEWALK: _sidewalk, M.CURB: _curb, M.BRICK: _brick, M.PLASTER: _plaster,
    M.ROOF: _roof, M.CONCRETE: _concrete, M.TUNNEL_WALL: _tunnel_wall, M.TUNNEL_CEILING: _tunnel_ceiling,
    M.BARK: _bark, M.FOLIAGE: _foliage, M.METAL: _metal, M.SIGN: _sign, M.CAR_PAINT: _car_paint,
    M.CAR_GLASS: _car_glass, M.TIRE: _tire, M.FENCE: _fence, M.HEDGE: _hedge,
}  # fmt: skip


def indoor(world, p: np.ndarray, mat: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Hits lit by tunnel lamps instead of the sun: (mask [N], along-road arc length s [N])."""
    k, s, d = world.road.local(p[:, :2])
    road = world.road
    inside = (road.kind[k] == TUNNEL) & (np.abs(d) < road.half_width[k] + road.sidewalk[k] + 0.5)
    return inside | (mat == M.TUNNEL_WALL) | (mat == M.TUNNEL_CEILING), s


def shade(world, albedo_rgb, p, n, mat) -> np.ndarray:
    """Radiance [N, 3]: albedo times (ambient + sun Lambert) outdoors, times periodic lamp light in tunnels."""
    n = n.astype(np.float32)
    sun = np.clip(np.einsum("nj,j->n", n, world.sun.astype(np.float32)), 0.0, None)
    light = AMBIENT[None] * (0.8 + 0.2 * n[:, 2:3]) + SUN_COLOR[None] * sun[:, None]
    if world.has_tunnel:
        inside, s = indoor(world, p, mat)
        lamp = (0.35 + 0.65 * np.cos(np.pi * _fract(s / 8.0) - np.pi / 2) ** 2).astype(np.float32)  # peak under lamps
        light = np.where(inside[:, None], LAMP_COLOR[None] * (0.25 + 0.75 * lamp)[:, None], light)
    lamp_face = (mat == M.TUNNEL_CEILING) & (albedo_rgb.min(1) > 0.99)
    return np.where(lamp_face[:, None], 2.0, albedo_rgb * light)


def sky(world, dirs: np.ndarray) -> np.ndarray:
    """Sky radiance [N, 3] for unit world directions: horizon-to-zenith gradient, clouds, the sun's glow."""
    el = np.clip(dirs[:, 2], -1, 1)
    w = np.clip(el / 0.45, 0.0, 1.0) ** 0.6
    col = _mix(SKY_HORIZON[None], SKY_ZENITH[None], w)
    up = np.maximum(el, 0.03)
    cu, cv = dirs[:, 0] / up * 200.0, dirs[:, 1] / up * 200.0
    cloud = np.clip((noise(cu, cv, 12.0) * 0.6 + noise(cu + 500, cv, 45.0) * 0.6 - 0.55) * 3.0, 0, 1)
    col = _mix(col, _c([0.93, 0.93, 0.95]), cloud * np.clip(el * 8, 0, 1))
    glow = np.clip(np.einsum("nj,j->n", dirs, world.sun), 0, 1) ** 64
    return col + glow[:, None] * _c([0.5, 0.45, 0.3])


def nir_albedo(rgb: np.ndarray, mat: np.ndarray) -> np.ndarray:
    """LiDAR (905 nm) albedo [N] from the visible albedo and the material."""
    lum = np.einsum("nj,j->n", rgb, _c([0.3, 0.5, 0.2]))
    return np.clip(lum * NIR_SCALE[mat], 0.0, 1.0)
