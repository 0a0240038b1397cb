"""Embree ray casting (spec simulator.md, "Qualities": ray casting is the cost, so it is Embree-backed).

trimesh's Embree wrapper (`trimesh.ray.ray_pyembree`, backed by embreex) rescales the scene and returns only
triangle ids; we call the same embreex scene API directly to get the hit distance and the triangle in one
query. Vertices go to Embree in float32 relative to a local origin, so precision stays ~0.1 mm.

The static world is split into chunks along the path (each frame always uses the chunk of its own arc length,
so results do not depend on which worker renders which frame); moving cars form a tiny scene per frame.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from embreex import rtcore_scene
from embreex.mesh_construction import TriangleMesh

from dvlo.sim.mesh import Mesh

MISS = np.inf


class Scene:
    """One Embree scene over a mesh; `cast` gives the distance to and triangle of the first hit of each ray."""

    def __init__(self, mesh: Mesh, origin: np.ndarray):
        self.mesh = mesh
        self.origin = np.asarray(origin, dtype=np.float64)
        self.empty = len(mesh.faces) == 0
        self.normals = (mesh.normals if not self.empty else np.zeros((0, 3))).astype(np.float32)  # [F, 3]
        if not self.empty:
            self._scene = rtcore_scene.EmbreeScene()
            TriangleMesh(
                scene=self._scene,
                vertices=(mesh.vertices - self.origin).astype(np.float32),
                indices=np.ascontiguousarray(mesh.faces, dtype=np.int32),
            )

    def cast(self, origins: np.ndarray, dirs: np.ndarray, tmax: np.ndarray | None = None):
        """origins [N, 3] (or [3]), unit dirs [N, 3] -> (t [N] float64, inf on a miss; face [N] int64, -1 on a miss)."""
        n = len(dirs)
        if self.empty or n == 0:
            return np.full(n, MISS), np.full(n, -1, np.int64)
        o = np.broadcast_to(np.asarray(origins, dtype=np.float64) - self.origin, (n, 3)).astype(np.float32)
        kwargs = {} if tmax is None else {"dists": np.asarray(tmax, dtype=np.float32)}
        out = self._scene.run(o, np.ascontiguousarray(dirs, dtype=np.float32), output=1, **kwargs)
        face = out["primID"].astype(np.int64)
        t = np.where(face >= 0, out["tfar"].astype(np.float64), MISS)
        return t, face


@dataclass
class Hits:
    """First hits of a batch of rays against the static world and the moving cars."""

    t: np.ndarray  # [N] distance along the unit ray, inf = no hit (sky)
    face: np.ndarray  # [N] face index into the static chunk's mesh or the dynamic mesh, -1 = none
    dynamic: np.ndarray  # [N] bool: the hit is on a moving car

    @property
    def hit(self) -> np.ndarray:
        return np.isfinite(self.t)


def cast_both(static: Scene, dynamic: Scene, origins, dirs, tmax=None) -> Hits:
    ts, fs = static.cast(origins, dirs, tmax)
    td, fd = dynamic.cast(origins, dirs, tmax)
    dyn = td < ts
    return Hits(np.where(dyn, td, ts), np.where(dyn, fd, fs), dyn)


class ChunkedWorld:
    """Static scenes per stretch of path, built lazily (each worker builds the chunks it needs)."""

    def __init__(self, mesh: Mesh, road, chunk_m: float, margin_m: float, keep: int = 2):
        self.mesh, self.road, self.chunk_m, self.margin_m, self.keep = mesh, road, chunk_m, margin_m, keep
        self._cache: dict[int, Scene] = {}
        v = mesh.vertices[mesh.faces]  # [F, 3, 3]
        self._centroid = v.mean(1)[:, :2]  # [F, 2]
        self._radius = np.linalg.norm(v[:, :, :2] - self._centroid[:, None], axis=-1).max(1)  # [F]

    def chunk_of(self, s: float) -> int:
        return int(np.floor(s / self.chunk_m))

    def scene(self, chunk: int) -> Scene:
        if chunk not in self._cache:
            if len(self._cache) >= self.keep:
                self._cache.pop(next(iter(self._cache)))
            k = (self.road.s >= (chunk - 0.1) * self.chunk_m) & (self.road.s <= (chunk + 1.1) * self.chunk_m)
            path = self.road.xy[k] if k.any() else self.road.xy[[-1]]
            from scipy.spatial import cKDTree

            dist, _ = cKDTree(path).query(self._centroid, distance_upper_bound=self.margin_m + self._radius.max())
            sel = dist <= self.margin_m + self._radius
            self._cache[chunk] = Scene(self.mesh.subset(sel), origin=np.r_[path.mean(0), 0.0])
            self._cache[chunk].face_index = np.flatnonzero(sel)  # chunk face -> world face
        return self._cache[chunk]
