"""Triangle soup with per-triangle material and object id, built in batches (no loops over primitives).

Every primitive family (boxes, cylinders, blobs, ribbons along the road) is a template transformed for a whole
batch at once; `MeshBuilder.build()` concatenates them into one `Mesh` for the ray caster.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum

import numpy as np


class Material(IntEnum):
    """Surface kinds: textures.py shades each, lidar.py gives each a near-infrared albedo."""

    TERRAIN = 0  # road (asphalt + markings) or roadside (grass, paving), decided from the road coordinates
    SIDEWALK = 1
    CURB = 2
    BRICK = 3
    PLASTER = 4
    ROOF = 5
    CONCRETE = 6  # walls, barriers, noise walls (posters and graffiti on some)
    TUNNEL_WALL = 7
    TUNNEL_CEILING = 8
    BARK = 9
    FOLIAGE = 10
    METAL = 11
    SIGN = 12
    CAR_PAINT = 13
    CAR_GLASS = 14
    TIRE = 15
    FENCE = 16
    HEDGE = 17


N_MATERIALS = len(Material)


@dataclass
class Mesh:
    vertices: np.ndarray  # [V, 3] float64
    faces: np.ndarray  # [F, 3] int32
    material: np.ndarray  # [F] int8
    obj: np.ndarray  # [F] int32, index into the world's object table

    @property
    def normals(self) -> np.ndarray:  # [F, 3] unit face normals
        v = self.vertices[self.faces]  # [F, 3, 3]
        n = np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])
        return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)

    def subset(self, faces_mask: np.ndarray) -> "Mesh":
        return Mesh(self.vertices, self.faces[faces_mask], self.material[faces_mask], self.obj[faces_mask])


def _box_template() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Unit box [-.5, .5]^2 x [0, 1] without its bottom: (vertices [8, 3], faces [10, 3], face is top [10])."""
    v = np.array([[x, y, z] for z in (0, 1) for y in (-0.5, 0.5) for x in (-0.5, 0.5)], dtype=np.float64)
    quads = [(4, 5, 7, 6), (0, 1, 5, 4), (2, 6, 7, 3), (0, 4, 6, 2), (1, 3, 7, 5)]  # top, -y, +y, -x, +x
    f = np.array([t for a, b, c, d in quads for t in ((a, b, c), (a, c, d))], dtype=np.int64)
    return v, f, np.array([True, True] + [False] * 8)


def _icosphere(subdiv: int = 1) -> tuple[np.ndarray, np.ndarray]:
    p = (1 + 5**0.5) / 2
    v = np.array(
        [[-1, p, 0], [1, p, 0], [-1, -p, 0], [1, -p, 0], [0, -1, p], [0, 1, p], [0, -1, -p], [0, 1, -p],
         [p, 0, -1], [p, 0, 1], [-p, 0, -1], [-p, 0, 1]], dtype=np.float64)  # fmt: skip
    f = np.array(
        [[0, 11, 5], [0, 5, 1], [0, 1, 7], [0, 7, 10], [0, 10, 11], [1, 5, 9], [5, 11, 4], [11, 10, 2], [10, 7, 6],
         [7, 1, 8], [3, 9, 4], [3, 4, 2], [3, 2, 6], [3, 6, 8], [3, 8, 9], [4, 9, 5], [2, 4, 11], [6, 2, 10],
         [8, 6, 7], [9, 8, 1]])  # fmt: skip
    for _ in range(subdiv):
        edges = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
        uniq, inv = np.unique(edges, axis=0, return_inverse=True)
        mid = len(v) + inv.reshape(3, -1).T  # [F, 3] midpoints of edges 01, 12, 20
        v = np.concatenate([v, (v[uniq[:, 0]] + v[uniq[:, 1]]) / 2])
        a, b, c = f.T
        ab, bc, ca = mid.T
        f = np.concatenate([np.stack(t, 1) for t in ((a, ab, ca), (b, bc, ab), (c, ca, bc), (ab, bc, ca))])
    return v / np.linalg.norm(v, axis=1, keepdims=True), f


BOX_V, BOX_F, BOX_TOP = _box_template()
ICO_V, ICO_F = _icosphere(1)


def _yaw_matrix(yaw: np.ndarray) -> np.ndarray:  # [B] -> [B, 3, 3]
    c, s = np.cos(yaw), np.sin(yaw)
    R = np.zeros((len(yaw), 3, 3))
    R[:, 0, 0], R[:, 0, 1], R[:, 1, 0], R[:, 1, 1], R[:, 2, 2] = c, -s, s, c, 1.0
    return R


class MeshBuilder:
    def __init__(self) -> None:
        self._v: list[np.ndarray] = []
        self._f: list[np.ndarray] = []
        self._m: list[np.ndarray] = []
        self._o: list[np.ndarray] = []
        self._nv = 0

    def add(self, vertices: np.ndarray, faces: np.ndarray, material: np.ndarray, obj: np.ndarray) -> None:
        """Add a batch: vertices [V, 3], faces [F, 3] indexing them, material [F], obj [F]."""
        if len(faces) == 0:
            return
        self._v.append(np.asarray(vertices, dtype=np.float64))
        self._f.append(np.asarray(faces, dtype=np.int64) + self._nv)
        self._m.append(np.broadcast_to(np.asarray(material, dtype=np.int8), (len(faces),)))
        self._o.append(np.broadcast_to(np.asarray(obj, dtype=np.int32), (len(faces),)))
        self._nv += len(vertices)

    def add_template(self, tv, tf, centre, R, scale, material, obj) -> None:
        """One template (tv [T, 3], tf [G, 3]) placed B times: x' = R (scale * x) + centre.

        centre [B, 3], R [B, 3, 3], scale [B, 3]; material [B, G] (or broadcastable), obj [B].
        """
        B = len(centre)
        if B == 0:
            return
        v = np.einsum("bij,btj->bti", R, tv[None] * scale[:, None, :]) + centre[:, None, :]  # [B, T, 3]
        f = tf[None] + (np.arange(B) * len(tv))[:, None, None]  # [B, G, 3]
        mat = np.broadcast_to(np.asarray(material), (B, len(tf)))
        ob = np.broadcast_to(np.asarray(obj)[:, None], (B, len(tf)))
        self.add(v.reshape(-1, 3), f.reshape(-1, 3), mat.reshape(-1), ob.reshape(-1))

    def add_boxes(self, base, yaw, size, side_mat, top_mat, obj) -> None:
        """Boxes standing on `base` [B, 3] (bottom centre), turned by yaw [B]; size [B, 3] = (length, width, height)."""
        side_mat, top_mat = np.broadcast_to(side_mat, (len(base),)), np.broadcast_to(top_mat, (len(base),))
        mat = np.where(BOX_TOP[None], top_mat[:, None], side_mat[:, None])
        self.add_template(BOX_V, BOX_F, base, _yaw_matrix(yaw), size, mat, obj)

    def add_cylinders(self, base, radius, height, material, obj, sides: int = 8, cap: bool = True) -> None:
        """Vertical prisms with `sides` faces (poles, trunks): base [B, 3], radius [B], height [B]."""
        a = np.arange(sides) * 2 * np.pi / sides
        ring = np.stack([np.cos(a), np.sin(a)], 1)
        tv = np.concatenate([np.c_[ring, np.zeros(sides)], np.c_[ring, np.ones(sides)], [[0, 0, 1]]])
        i = np.arange(sides)
        j = (i + 1) % sides
        tf = np.concatenate([np.stack([i, j, j + sides], 1), np.stack([i, j + sides, i + sides], 1)])
        if cap:
            tf = np.concatenate([tf, np.stack([i + sides, j + sides, np.full(sides, 2 * sides)], 1)])
        scale = np.stack([radius, radius, height], 1)
        self.add_template(tv, tf, base, np.broadcast_to(np.eye(3), (len(base), 3, 3)), scale, material, obj)

    def add_blobs(self, centre, radii, material, obj, rng: np.random.Generator, jitter: float = 0.18) -> None:
        """Lumpy ellipsoids (tree canopies, bushes): an icosphere with per-vertex radial jitter."""
        B = len(centre)
        if B == 0:
            return
        bumps = 1 + jitter * rng.uniform(-1, 1, size=(B, len(ICO_V), 1))
        v = ICO_V[None] * bumps * radii[:, None, :] + centre[:, None, :]
        f = ICO_F[None] + (np.arange(B) * len(ICO_V))[:, None, None]
        self.add(v.reshape(-1, 3), f.reshape(-1, 3), np.broadcast_to(material, (B * len(ICO_F),)),
                 np.repeat(obj, len(ICO_F)))  # fmt: skip

    def add_strips(self, a: np.ndarray, b: np.ndarray, valid: np.ndarray, material, obj) -> None:
        """Quads between two polylines a [K, 3] and b [K, 3]: segment k joins samples k and k+1 where valid[k].

        Along the road these are walls (a = foot, b = top), curbs, sidewalks and tunnel ceilings.
        """
        k = np.flatnonzero(valid[: len(a) - 1])
        if len(k) == 0:
            return
        K = len(a)
        v = np.concatenate([a, b])
        f = np.concatenate([np.stack([k, k + 1, K + k + 1], 1), np.stack([k, K + k + 1, K + k], 1)])
        ob = np.broadcast_to(np.asarray(obj), (K,))
        self.add(v, f, material, np.concatenate([ob[k], ob[k]]))

    def build(self) -> Mesh:
        if not self._f:
            return Mesh(np.zeros((0, 3)), np.zeros((0, 3), np.int32), np.zeros(0, np.int8), np.zeros(0, np.int32))
        return Mesh(
            np.concatenate(self._v),
            np.concatenate(self._f).astype(np.int32),
            np.concatenate(self._m).astype(np.int8),
            np.concatenate(self._o).astype(np.int32),
        )
