"""Per-frame rendering: the LiDAR scan, the image_2 picture and (optionally) the scene-flow extras of frame i.

A frame depends only on (world, frame index, seed): its random numbers come from a generator seeded by
(seed, sequence, frame), and its static scene is the chunk of its own arc length, so any worker renders it to
the same bytes.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dvlo.sim import camera, lidar, textures
from dvlo.sim.config import SimConfig
from dvlo.sim.raycast import ChunkedWorld, Hits, Scene, cast_both
from dvlo.sim.world import World

INV_TR = np.linalg.inv(camera.TR)
TONE_LUT_SIZE = 4096
_GAMMA_LUT = (np.linspace(0.0, 1.0, TONE_LUT_SIZE) ** (1 / 2.2) * 255.0).astype(np.float32)


@dataclass
class Surface:
    """Attributes of the surfaces hit by a batch of rays (hits only)."""

    p: np.ndarray  # [N, 3] world points
    n: np.ndarray  # [N, 3] unit normals facing the ray's origin
    mat: np.ndarray  # [N] material
    obj: np.ndarray  # [N] object id
    dynamic: np.ndarray  # [N] bool
    car: np.ndarray  # [N] moving car index, -1 for static surfaces
    tex_p: np.ndarray  # [N, 3] texture position (car body frame for moving cars, so their paint moves with them)
    tex_n: np.ndarray  # [N, 3] normal in the same frame as tex_p


@dataclass
class FrameData:
    scan: np.ndarray  # [N, 4] float32
    image: np.ndarray  # [H, W, 3] uint8
    depth: np.ndarray  # [H, W] float32, camera-z depth, 0 = sky
    flow: np.ndarray | None = None  # [H, W, 2] float32
    flow_occ: np.ndarray | None = None  # [H, W] uint8, 255 = occluded / out of view / sky
    scene_flow: np.ndarray | None = None  # [N, 3] float32
    moving: np.ndarray | None = None  # [N] bool


class FrameRenderer:
    def __init__(self, world: World, cfg: SimConfig, sequence_key: int):
        self.world, self.cfg, self.key = world, cfg, sequence_key
        self.chunks = ChunkedWorld(world.mesh, world.road, cfg.world.chunk_m, cfg.world.chunk_margin_m)
        H, W = cfg.camera.height, cfg.camera.width
        pix_dirs, self.pix_zfac = camera.pixel_rays(H, W)  # [H*W, 3], [H*W]
        self.pix_dirs = pix_dirs.astype(np.float32)  # Embree takes float32 rays anyway
        rng = np.random.default_rng(np.random.SeedSequence([cfg.seed, sequence_key, 7]))
        self._exposure_phase = rng.uniform(0, 2 * np.pi, 3)
        self._exposure_period = rng.uniform(4.0, 20.0, 3)  # s

    # ------------------------------------------------------------ poses and scenes
    @property
    def traj(self):
        return self.world.traj

    def lidar_pose(self, i: int) -> np.ndarray:
        return self.traj.lidar_poses[i]

    def cam0_pose(self, i: int) -> np.ndarray:
        """T_world_cam0 = T_world_lidar Tr^-1 (the rig is fixed)."""
        return self.traj.lidar_poses[i] @ INV_TR

    def time(self, i: int) -> float:
        return float(self.traj.times[i])

    def static_scene(self, i: int) -> Scene:
        return self.chunks.scene(self.chunks.chunk_of(float(self.traj.ego_s[i])))

    def dynamic_scene(self, t: float) -> tuple[Scene, np.ndarray, np.ndarray]:
        mesh, car_of_face, poses = self.world.dynamic_mesh(t)
        origin = self.traj.lidar_poses[0, :3, 3]
        return Scene(mesh, origin), car_of_face, poses

    def rng(self, i: int, stream: int) -> np.random.Generator:
        return np.random.default_rng(np.random.SeedSequence([self.cfg.seed, self.key, 100 + stream, i]))

    # ------------------------------------------------------------ hits
    def surfaces(self, hits: Hits, origin, dirs, static: Scene, dyn: Scene, car_of_face, car_poses) -> Surface:
        h = np.flatnonzero(hits.hit)
        t, face, dynm = hits.t[h], hits.face[h], hits.dynamic[h]
        d = dirs[h]  # [N, 3]
        p = origin + d * t[:, None]  # [N, 3] world hit points
        fs = np.where(dynm, 0, face)
        n = static.normals[fs]
        mat, obj = static.mesh.material[fs].astype(np.int64), static.mesh.obj[fs].astype(np.int64)
        car = np.full(len(h), -1, np.int64)
        if dynm.any():  # most rays hit the static world: patch the few that hit moving cars
            k = np.flatnonzero(dynm)
            fd = face[k]
            n[k], mat[k], obj[k], car[k] = dyn.normals[fd], dyn.mesh.material[fd], dyn.mesh.obj[fd], car_of_face[fd]
        flip = np.einsum("ij,ij->i", n, d) > 0
        n[flip] *= -1  # face the viewer
        tex_p, tex_n = p, n
        if dynm.any():
            tex_p, tex_n = p.copy(), n.copy()
            T = car_poses[car[k]]  # [K, 4, 4]
            tex_p[k] = np.einsum("kji,kj->ki", T[:, :3, :3], p[k] - T[:, :3, 3])  # car body frame
            tex_n[k] = np.einsum("kji,kj->ki", T[:, :3, :3], n[k])
        return Surface(p, n, mat, obj, dynm, car, tex_p, tex_n)

    def _albedo(self, s: Surface, footprint: np.ndarray) -> np.ndarray:
        return textures.albedo(self.world, s.tex_p, s.tex_n, s.mat, s.obj, footprint)

    # ------------------------------------------------------------ sensors
    def lidar(self, i: int, static=None, dyn=None) -> lidar.LidarReturns:
        cfg = self.cfg.lidar
        rng = self.rng(i, 0)
        static = static or self.static_scene(i)
        dyn = dyn or self.dynamic_scene(self.time(i))
        T = self.lidar_pose(i)
        dirs_l = lidar.ray_directions(cfg, rng.random())
        dirs_w = np.einsum("ij,nj->ni", T[:3, :3], dirs_l)  # einsum, not BLAS: no thread contention
        origin = T[:3, 3]
        hits = cast_both(static, dyn[0], origin, dirs_w, np.full(len(dirs_w), cfg.max_range, np.float32))
        hits.t[(hits.t < cfg.min_range) | lidar.ego_blocked(cfg, dirs_l)] = np.inf
        surf = self.surfaces(hits, origin, dirs_w, static, *dyn)
        t = hits.t[hits.hit]
        cos_inc = np.abs((surf.n * dirs_w[hits.hit]).sum(1))
        nir = textures.nir_albedo(self._albedo(surf, np.maximum(t * 0.003, 0.01)), surf.mat)
        keep = np.ones(len(t), bool)
        if cfg.dropouts:
            keep = rng.random(len(t)) < lidar.keep_probability(cfg, t, cos_inc, nir, surf.mat)
        noise = rng.standard_normal(len(t)) * cfg.range_noise
        d_l = dirs_l[hits.hit][keep]
        clean = d_l * t[keep, None]
        noisy = d_l * (t[keep] + noise[keep])[:, None]
        refl = lidar.reflectance(nir[keep], cos_inc[keep])
        scan = np.c_[noisy, refl].astype(np.float32)
        return lidar.LidarReturns(scan, clean, surf.p[keep], surf.dynamic[keep], surf.car[keep])

    def camera_hits(self, i: int, static=None, dyn=None):
        """Hits of every image_2 pixel: (Hits over all pixels, Surface of the hit ones, ray origin, world dirs)."""
        static = static or self.static_scene(i)
        dyn = dyn or self.dynamic_scene(self.time(i))
        T = self.cam0_pose(i)
        origin = T[:3, :3] @ camera.CAM2_CENTRE + T[:3, 3]
        dirs = np.einsum("ij,nj->ni", T[:3, :3].astype(np.float32), self.pix_dirs)  # [H*W, 3]
        tmax = np.full(len(dirs), self.cfg.camera.max_distance, np.float32)
        hits = cast_both(static, dyn[0], origin, dirs, tmax)
        return hits, self.surfaces(hits, origin, dirs, static, *dyn), origin, dirs

    def exposure(self, i: int) -> float:
        t = self.time(i)
        wave = np.sin(2 * np.pi * t / self._exposure_period + self._exposure_phase).sum() / np.sqrt(1.5)
        return float(np.exp(self.cfg.camera.exposure_variation * wave))

    def image(self, i: int, hits: Hits, surf: Surface, dirs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(image [H, W, 3] uint8, camera-z depth [H, W] float32 with 0 = sky)."""
        cfg = self.cfg.camera
        H, W = cfg.height, cfg.width
        h = hits.hit
        t = hits.t[h]
        cos = np.abs((surf.n * dirs[h]).sum(1))
        footprint = t / camera.FX / np.maximum(cos, 0.2)
        rad = textures.shade(self.world, self._albedo(surf, footprint), surf.p, surf.n, surf.mat)
        haze = (1 - np.exp(-t / cfg.haze_distance)).astype(np.float32)[:, None]
        rad = rad + (textures.SKY_HORIZON[None] - rad) * haze
        col = np.empty((len(dirs), 3), np.float32)
        col[~h] = textures.sky(self.world, dirs[~h])
        col[h] = rad
        rng = self.rng(i, 1)
        # Exposure, a soft shoulder instead of hard clipping, gamma 2.2 (through a lookup table), sensor noise.
        g = np.float32(self.exposure(i) * 1.15)
        c = col * g
        c = c / (1.0 + 0.22 * c)
        q = np.clip(c * (TONE_LUT_SIZE - 1), 0, TONE_LUT_SIZE - 1).astype(np.int32)
        c = _GAMMA_LUT[q] + rng.standard_normal(c.shape, dtype=np.float32) * np.float32(cfg.noise_sigma)
        img = np.clip(np.rint(c), 0, 255).astype(np.uint8).reshape(H, W, 3)
        depth = np.zeros(H * W, np.float32)
        depth[h] = (t * self.pix_zfac[h]).astype(np.float32)
        return img, depth.reshape(H, W)

    # ------------------------------------------------------------ one frame
    def render(self, i: int, with_flow: bool) -> FrameData:
        static = self.static_scene(i)
        dyn = self.dynamic_scene(self.time(i))
        ret = self.lidar(i, static, dyn)
        hits, surf, _, dirs = self.camera_hits(i, static, dyn)
        img, depth = self.image(i, hits, surf, dirs)
        out = FrameData(ret.scan, img, depth)
        if with_flow and i + 1 < len(self.traj.times):
            from dvlo.sim.extras import image_flow, scene_flow

            dyn1 = self.dynamic_scene(self.time(i + 1))
            out.flow, out.flow_occ = image_flow(self, i, hits, surf, dyn, static, dyn1)
            out.scene_flow = scene_flow(self, i, ret, dyn[2], dyn1[2])
            out.moving = ret.dynamic.copy()
        return out


__all__ = ["FrameData", "FrameRenderer", "Surface"]
