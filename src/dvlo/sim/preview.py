"""Contact sheet of a simulated sequence (spec simulator.md, "Qualities"): a person can see that it is right.

Top: image_2 of the first, middle and last frames with that frame's LiDAR points projected through the WRITTEN
calib.txt (x = P2 · Tr · X), coloured by depth. Bottom: a bird's-eye view of the world (structures coloured by
material, roads grey) with the driven path and the first scan.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from dvlo.data.kitti import KittiOdometrySequence
from dvlo.fileio import atomic_path
from dvlo.sim.mesh import Material

BEV_COLORS = {
    Material.BRICK: "#a0522d", Material.PLASTER: "#d2b48c", Material.ROOF: "#7a6a60", Material.CONCRETE: "#999999",
    Material.TUNNEL_WALL: "#c8c0a0", Material.TUNNEL_CEILING: "#555560", Material.FOLIAGE: "#3c7a2a",
    Material.HEDGE: "#2f5f22", Material.CAR_PAINT: "#3050c0", Material.FENCE: "#8b6b45", Material.METAL: "#333333",
    Material.SIGN: "#d02020", Material.SIDEWALK: "#c8c8c8",
}  # fmt: skip


def contact_sheet(root: str | Path, sequence: str, world, out_png: str | Path, frames: list[int] | None = None) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.collections import PolyCollection

    seq = KittiOdometrySequence(root, sequence)  # reads the files as written, calib.txt included
    n = len(seq)
    frames = frames or sorted({0, n // 2, n - 1})
    fig = plt.figure(figsize=(16, 4.9 * len(frames) + 8), dpi=80)
    gs = fig.add_gridspec(len(frames) + 1, 2, height_ratios=[4.9] * len(frames) + [8])
    P2, Tr = seq.calib.P2, seq.calib.Tr
    for row, i in enumerate(frames):
        ax = fig.add_subplot(gs[row, :])
        img, scan = seq.image(i), seq.scan(i)
        cam = scan[:, :3] @ Tr[:3, :3].T + Tr[:3, 3]
        pix = cam @ P2[:, :3].T + P2[:, 3]
        z = pix[:, 2]
        ok = z > 0.5
        uv = pix[ok, :2] / z[ok, None]
        H, W = img.shape[:2]
        inside = (uv[:, 0] >= 0) & (uv[:, 0] < W) & (uv[:, 1] >= 0) & (uv[:, 1] < H)
        ax.imshow(img)
        sc = ax.scatter(uv[inside, 0], uv[inside, 1], c=z[ok][inside], s=0.4, cmap="turbo", vmin=0, vmax=60)
        ax.set_xlim(0, W)
        ax.set_ylim(H, 0)
        ax.set_title(f"sequence {sequence}, frame {i}: image_2 with {inside.sum()} of {len(scan)} LiDAR points "
                     "projected through calib.txt (colour = depth, m)", fontsize=9)  # fmt: skip
        ax.axis("off")
        fig.colorbar(sc, ax=ax, fraction=0.012, pad=0.005)

    ax = fig.add_subplot(gs[len(frames), 0])
    _bev(ax, world, seq, PolyCollection, zoom=False)
    ax = fig.add_subplot(gs[len(frames), 1])
    _bev(ax, world, seq, PolyCollection, zoom=True)
    fig.tight_layout()
    with atomic_path(out_png) as tmp:
        fig.savefig(tmp)
    plt.close(fig)
    return Path(out_png)


def _bev(ax, world, seq, PolyCollection, zoom: bool) -> None:
    mesh = world.mesh
    path = world.traj.lidar_poses[:, :3, 3]
    v = mesh.vertices[mesh.faces]  # [F, 3, 3]
    road = world.road
    lo, hi = path[:, :2].min(0) - 60, path[:, :2].max(0) + 60
    if zoom:
        lo, hi = path[0, :2] - 60, path[0, :2] + 60
    centre = v.mean(1)[:, :2]
    vis = np.all((centre > lo - 30) & (centre < hi + 30), axis=1)
    k = np.flatnonzero(road.kind >= 0)
    ax.fill(*_road_outline(road), color="#bbbbbb", lw=0)
    for m, color in BEV_COLORS.items():
        sel = vis & (mesh.material == m) & (np.abs(mesh.normals[:, 2]) > 0.3)
        if m in (Material.TUNNEL_WALL, Material.FENCE, Material.CONCRETE, Material.METAL):
            sel = vis & (mesh.material == m)  # walls are vertical: draw their footprints as lines
            ax.plot(*np.swapaxes(v[sel][:, :2, :2], 1, 2).transpose(1, 2, 0), color=color, lw=0.8)
            continue
        ax.add_collection(PolyCollection(v[sel][:, :, :2], facecolors=color, edgecolors="none"))
    ax.plot(path[:, 0], path[:, 1], "r-", lw=1.5, label="ego path (LiDAR)")
    ax.plot(path[0, 0], path[0, 1], "ko", ms=4, label="frame 0")
    scan = seq.scan(0)
    T = world.traj.lidar_poses[0]
    pts = scan[::7, :3] @ T[:3, :3].T + T[:3, 3]
    if zoom:
        ax.scatter(pts[:, 0], pts[:, 1], s=0.2, c="#1f3fff", alpha=0.5, label="scan 0 (world)")
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[1], hi[1])
    ax.set_aspect("equal")
    ax.set_title(("around frame 0 with scan 0" if zoom else "bird's-eye view of the world and the path")
                 + f"  (kinds along the road: {sorted(set(road.kind[k].tolist()))}, 0 urban 1 suburban 2 highway 3 tunnel)",
                 fontsize=8)  # fmt: skip
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.legend(loc="upper right", fontsize=7)


def _road_outline(road) -> tuple[np.ndarray, np.ndarray]:
    left = road.xy + road.normal * road.half_width[:, None]
    right = road.xy - road.normal * road.half_width[:, None]
    ring = np.concatenate([left, right[::-1]])
    return ring[:, 0], ring[:, 1]
