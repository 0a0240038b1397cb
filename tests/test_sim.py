"""The simulator writes KITTI odometry sequences whose sensors, poses and extras agree with each other.

One small simulated root (3 frames with flow, full resolution) is shared by most tests; geometry checks use the
Python API with noise-free LiDAR where they need exact numbers.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
from conftest import ODOM_POSES, assert_clean_error, assert_real_plot
from scipy.spatial import cKDTree

from dvlo.data.calib import read_calib
from dvlo.data.kitti import KittiOdometrySequence, read_image, read_scan
from dvlo.sim import SimConfig, build_sequence
from dvlo.sim.camera import CAM2_CENTRE, TR, kitti_calib
from dvlo.sim.render import FrameRenderer

FRAMES = 3
SEED = 7


@pytest.fixture(scope="module")
def sim_roots(tmp_path_factory):
    """The same sequence simulated twice, with 1 and with 2 workers (through the real CLI entry point)."""
    from dvlo.cli import main

    roots = []
    for workers in (1, 2):
        root = tmp_path_factory.mktemp(f"sim_w{workers}")
        args = ["simulate", "--out", str(root), "--sequences", "00", "--frames", str(FRAMES), "--seed", str(SEED),
                "--with-flow", "--workers", str(workers)]  # fmt: skip
        try:
            main(args)
        except SystemExit as e:
            assert e.code in (0, None)
        roots.append(root)
    return roots


@pytest.fixture(scope="module")
def renderer():
    cfg = SimConfig.for_preset("urban", seed=SEED, frames=FRAMES)
    return FrameRenderer(build_sequence(cfg, "00"), cfg, 0)


def _files(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def test_layout_and_byte_identical_across_workers(sim_roots):
    a, b = (_files(r) for r in sim_roots)
    assert a.keys() == b.keys()
    differing = [k for k in a if a[k] != b[k]]
    assert not differing, differing[:5]
    expected = {"sequences/00/calib.txt", "sequences/00/times.txt", "poses/00.txt"}
    for i in range(FRAMES):
        expected |= {f"sequences/00/velodyne/{i:06d}.bin", f"sequences/00/image_2/{i:06d}.png",
                     f"extras/00/depth_2/{i:06d}.npy"}  # fmt: skip
    for i in range(FRAMES - 1):
        for name in ("flow_2/{}.npy", "flow_occ_2/{}.png", "scene_flow/{}.npy", "moving/{}.npy"):
            expected.add("extras/00/" + name.format(f"{i:06d}"))
    assert set(a) == expected
    assert not any(Path(k).name.startswith(".") for k in a)  # no temporary files left behind


def test_same_seed_same_bytes_and_other_seed_differs(sim_roots, tmp_path, run_cli):
    root = tmp_path / "again"
    r = run_cli("simulate", "--out", root, "--sequences", "00", "--frames", "2", "--seed", SEED)
    assert r.code == 0, r.err
    first = _files(sim_roots[0])
    again = _files(root)
    # Runs of up to 600 frames share the world: a shorter run is the first frames of a longer one, byte for byte.
    for k in ("velodyne/000000.bin", "velodyne/000001.bin", "image_2/000001.png", "calib.txt"):
        assert first["sequences/00/" + k] == again["sequences/00/" + k], k
    r = run_cli("simulate", "--out", tmp_path / "other", "--sequences", "00", "--frames", "2", "--seed", SEED + 1)
    assert r.code == 0, r.err
    other = _files(tmp_path / "other")
    assert other["sequences/00/velodyne/000000.bin"] != again["sequences/00/velodyne/000000.bin"]
    assert other["sequences/00/image_2/000000.png"] != again["sequences/00/image_2/000000.png"]
    # Another sequence name is another world.
    r = run_cli("simulate", "--out", tmp_path / "seq01", "--sequences", "01", "--frames", "1", "--seed", SEED)
    assert r.code == 0, r.err
    assert (tmp_path / "seq01/sequences/01/velodyne/000000.bin").read_bytes() != again["sequences/00/velodyne/000000.bin"]


def test_kitti_files_calib_times_poses(sim_roots, renderer):
    root = sim_roots[0]
    seq = KittiOdometrySequence(root, "00")
    assert len(seq) == FRAMES and seq.image_size == (376, 1241)
    calib = read_calib(root / "sequences/00/calib.txt")
    ref = kitti_calib()
    for k in ("P0", "P1", "P2", "P3"):
        np.testing.assert_allclose(getattr(calib, k), getattr(ref, k), rtol=0, atol=1e-9)
    np.testing.assert_allclose(calib.P2[:, 3], [45.38225, -0.1130887, 0.003779761], atol=1e-12)
    np.testing.assert_allclose(calib.Tr, TR, atol=1e-12)
    np.testing.assert_allclose(seq.times, np.arange(FRAMES) / 10.0, atol=1e-9)
    np.testing.assert_allclose(seq.poses[0], np.eye(4), atol=1e-12)
    np.testing.assert_allclose(seq.poses, renderer.traj.cam_poses, atol=1e-9)
    for i in range(FRAMES):
        scan = seq.scan(i)
        assert 90_000 < len(scan) < 135_000  # KITTI scans hold 110k-130k points
        assert (scan[:, 3] >= 0).all() and (scan[:, 3] <= 1).all()
        r = np.linalg.norm(scan[:, :3], axis=1)
        assert r.min() > 0.9 and r.max() < 120.2


def test_output_passes_inspect(sim_roots, run_cli):
    r = run_cli("inspect", "--data", sim_roots[0], "--sequence", "00")
    assert r.code == 0, r.err
    assert "OK" in r.out


def test_contact_sheet(sim_roots, renderer, tmp_path):
    from dvlo.sim.preview import contact_sheet

    png = contact_sheet(sim_roots[0], "00", renderer.world, tmp_path / "sheet.png")
    assert_real_plot(png, min_hw=(1000, 1000), max_hw=(20_000, 20_000))


def _lidar_camera_agreement(root: Path, renderer: FrameRenderer, i: int, Tr: np.ndarray) -> tuple[float, int]:
    """Share of visible LiDAR returns whose projection through (P2, Tr) meets the depth_2 surface at the same depth."""
    calib = read_calib(root / "sequences/00/calib.txt")
    scan = read_scan(root / f"sequences/00/velodyne/{i:06d}.bin")[:, :3].astype(np.float64)
    depth_img = np.load(root / f"extras/00/depth_2/{i:06d}.npy")
    H, W = depth_img.shape
    cam = scan @ Tr[:3, :3].T + Tr[:3, 3]
    pix = cam @ calib.P2[:, :3].T + calib.P2[:, 3]
    z = pix[:, 2]
    uv = pix[:, :2] / np.maximum(z, 1e-9)[:, None]
    inside = (z > 1.0) & (uv[:, 0] >= 0) & (uv[:, 0] <= W - 1) & (uv[:, 1] >= 0) & (uv[:, 1] <= H - 1)
    # Parallax: the camera sees a point only if nothing stands between image_2's centre and the point.
    T_wl = renderer.lidar_pose(i)
    world = scan[inside] @ T_wl[:3, :3].T + T_wl[:3, 3]
    T_wc = renderer.cam0_pose(i)
    o = T_wc[:3, :3] @ CAM2_CENTRE + T_wc[:3, 3]
    ray = world - o
    dist = np.linalg.norm(ray, axis=1)
    from dvlo.sim.raycast import cast_both

    dyn = renderer.dynamic_scene(renderer.time(i))[0]
    vis = ~cast_both(renderer.static_scene(i), dyn, o, ray / dist[:, None], (dist - 0.15).astype(np.float32)).hit
    uv, z = uv[inside][vis], z[inside][vis]
    # The 2x2 pixels around the projection: its depth must lie within their range (slanted surfaces) +- tolerance.
    u0, v0 = np.floor(uv[:, 0]).astype(int), np.floor(uv[:, 1]).astype(int)
    u1, v1 = np.minimum(u0 + 1, W - 1), np.minimum(v0 + 1, H - 1)
    quad = np.stack([depth_img[v0, u0], depth_img[v0, u1], depth_img[v1, u0], depth_img[v1, u1]], 1)
    tol = 0.08 + 0.005 * z  # 4 sigma of the 2 cm range noise, plus float32 depth
    ok = (z >= quad.min(1) - tol) & (z <= quad.max(1) + tol) & (quad.min(1) > 0)
    return float(ok.mean()), int(len(z))


def test_lidar_and_camera_agree_through_written_calib(sim_roots, renderer):
    root = sim_roots[0]
    calib = read_calib(root / "sequences/00/calib.txt")
    for i in (0, FRAMES - 1):
        share, n = _lidar_camera_agreement(root, renderer, i, calib.Tr)
        assert n > 8000
        assert share >= 0.99, (i, share)
    # Negative control: a Tr off by 30 cm sideways breaks the agreement.
    bad = calib.Tr.copy()
    bad[0, 3] += 0.3
    share, _ = _lidar_camera_agreement(root, renderer, 0, bad)
    assert share < 0.95


def _plane_distances(src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """Distance of each src point to the plane through its 8 nearest dst points (planar, within 0.2 m)."""
    tree = cKDTree(dst)
    dist, idx = tree.query(src, k=8)
    nb = dst[idx]  # [N, 8, 3]
    c = nb.mean(1)
    cov = np.einsum("nki,nkj->nij", nb - c[:, None], nb - c[:, None]) / 8
    w, v = np.linalg.eigh(cov)
    planar = (w[:, 0] < 1e-6) & (w[:, 1] > 1e-4) & (dist[:, -1] < 0.2)
    return np.abs(((src - c) * v[:, :, 0]).sum(1))[planar]


def test_poses_agree_with_tr_and_scans():
    cfg = SimConfig.for_preset("urban", seed=SEED, frames=12).with_noise_free_lidar()
    r = FrameRenderer(build_sequence(cfg, "00"), cfg, 0)
    P = r.traj.cam_poses
    i, j = 0, 8  # 0.8 s apart: several metres of driving
    ri, rj = r.lidar(i), r.lidar(j)
    calib = kitti_calib()
    T = calib.cam_to_lidar(np.linalg.inv(P[i]) @ P[j])  # LiDAR frame j -> LiDAR frame i
    assert np.linalg.norm(T[:3, 3]) > 2.0
    pj = rj.clean[~rj.dynamic][::3]
    src = pj @ T[:3, :3].T + T[:3, 3]
    d = _plane_distances(src, ri.clean[~ri.dynamic])
    assert len(d) > 5000
    # A few points of frame j sit next to a different plane of scan i (occlusion edges, thin objects).
    assert (d < 0.01).mean() > 0.95 and np.median(d) < 1e-4, ((d < 0.01).mean(), np.median(d))
    # Exact version against the world: seen from LiDAR i, frame j's points lie on the first surface along their
    # ray (|t - |p|| < 1 cm) or behind it (occluded from i); none may float in free space in front of it.
    free, on = _free_space(r, i, src)
    assert free < 0.002 and on > 0.6, (free, on)
    # Negative control: 5 cm of error in the pose is seen by both checks.
    bad = T.copy()
    bad[1:3, 3] += 0.05  # sideways (facades) and up (road)
    bad_src = pj @ bad[:3, :3].T + bad[:3, 3]
    assert (_plane_distances(bad_src, ri.clean[~ri.dynamic]) < 0.01).mean() < 0.6
    free_bad, _ = _free_space(r, i, bad_src)
    assert free_bad > 0.1


def _free_space(r: FrameRenderer, i: int, pts_lidar: np.ndarray) -> tuple[float, float]:
    """(share of points in free space, share on the first surface) seen from LiDAR i along their rays."""
    from dvlo.sim.raycast import cast_both

    T = r.lidar_pose(i)
    rng = np.linalg.norm(pts_lidar, axis=1)
    dirs = (pts_lidar / rng[:, None]) @ T[:3, :3].T
    hits = cast_both(r.static_scene(i), r.dynamic_scene(r.time(i))[0], T[:3, 3], dirs)
    return float((hits.t > rng + 0.01).mean()), float((np.abs(hits.t - rng) < 0.01).mean())


def test_scene_flow_moving_and_static():
    from dvlo.sim.extras import scene_flow
    from dvlo.sim.traffic import CAR

    base = SimConfig.for_preset("urban", seed=3, frames=40)
    cfg = dataclasses.replace(base, world=dataclasses.replace(base.world, moving_cars_per_km=80.0))
    cfg = cfg.with_noise_free_lidar()
    r = FrameRenderer(build_sequence(cfg, "00"), cfg, 0)
    for i in range(0, 39, 3):
        ret = r.lidar(i)
        if ret.dynamic.sum() > 300:
            break
    assert ret.dynamic.sum() > 300, "no moving car near the path"
    poses0 = r.world.traffic.poses(r.world.road, r.time(i))[0]
    poses1 = r.world.traffic.poses(r.world.road, r.time(i + 1))[0]
    flow = scene_flow(r, i, ret, poses0, poses1)
    assert flow.shape == (len(ret.scan), 3) and flow.dtype == np.float32
    # Static points: the ego-motion formula (T_{i+1}^-1 T_i - I) p.
    Ti, Tj = r.lidar_pose(i), r.lidar_pose(i + 1)
    ego = np.linalg.inv(Tj) @ Ti
    st = ~ret.dynamic
    expect = ret.clean[st] @ ego[:3, :3].T + ego[:3, 3] - ret.clean[st]
    np.testing.assert_allclose(flow[st], expect, atol=1e-4)
    # Moving points: warped by their flow, they lie on their car's surface at time i+1 (LiDAR frame i+1)...
    warped = ret.clean[ret.dynamic] + flow[ret.dynamic]
    cars = ret.car[ret.dynamic]
    T_car = np.linalg.inv(poses1[cars]) @ Tj  # LiDAR frame i+1 -> each point's car frame
    body = np.einsum("kij,kj->ki", T_car[:, :3, :3], warped) + T_car[:, :3, 3]
    boxes = CAR.vertices.reshape(-1, 8, 3)  # the car is a union of boxes
    lo, hi = boxes.min(1), boxes.max(1)
    c, h = (lo + hi) / 2, (hi - lo) / 2
    q = np.abs(body[:, None] - c[None]) - h[None]  # [N, boxes, 3]
    outside = np.linalg.norm(np.maximum(q, 0), axis=-1)
    inside = np.minimum(-q.max(-1), 0)
    surf = np.where(q.max(-1) > 0, outside, -q.max(-1)).min(1)  # distance to the nearest box face
    assert np.quantile(surf, 0.99) < 0.01, np.quantile(surf, 0.99)
    del inside
    # ...and near the moving points of scan i+1 (the flow is not just the ego-motion).
    nxt = r.lidar(i + 1)
    nn, _ = cKDTree(nxt.clean[nxt.dynamic]).query(warped)
    ego_only = ret.clean[ret.dynamic] @ ego[:3, :3].T + ego[:3, 3]
    nn_ego, _ = cKDTree(nxt.clean[nxt.dynamic]).query(ego_only)
    assert np.median(nn) < 0.15 and np.median(nn_ego) > 2 * np.median(nn)


def test_optical_flow_and_occlusion_are_consistent(sim_roots, renderer):
    """Warping frame i's pixels by flow_2 lands them on frame i+1 pixels of the expected depth (non-occluded)."""
    ex = sim_roots[0] / "extras/00"
    calib = read_calib(sim_roots[0] / "sequences/00/calib.txt")
    poses = KittiOdometrySequence(sim_roots[0], "00").poses
    moving_any = False
    for i in range(FRAMES - 1):
        d0, d1 = np.load(ex / f"depth_2/{i:06d}.npy"), np.load(ex / f"depth_2/{i + 1:06d}.npy")
        flow = np.load(ex / f"flow_2/{i:06d}.npy")
        occ = np.asarray(read_image(ex / f"flow_occ_2/{i:06d}.png"))[..., 0]
        assert flow.shape == (*d0.shape, 2) and flow.dtype == np.float32 and d0.dtype == np.float32
        assert set(np.unique(occ)) <= {0, 255}
        assert (occ[d0 == 0] == 255).all()  # sky is marked
        valid = occ == 0
        assert valid.mean() > 0.5
        static = ~renderer.camera_hits(i)[0].dynamic.reshape(d0.shape)  # moving cars move on their own
        valid &= static
        H, W = d0.shape
        v, u = np.nonzero(valid)
        u1 = np.rint(u + flow[v, u, 0]).astype(int)
        v1 = np.rint(v + flow[v, u, 1]).astype(int)
        assert ((u1 >= 0) & (u1 < W) & (v1 >= 0) & (v1 < H)).all()
        # Static pixels: back-project with depth_2, move by the relative camera pose, compare with depth_2 at i+1.
        K = calib.P2[:, :3]
        t2 = np.linalg.solve(K, calib.P2[:, 3])
        X = np.linalg.solve(K, np.stack([u, v, np.ones_like(u)]).astype(np.float64)).T * d0[v, u, None] - t2
        rel = np.linalg.inv(poses[i + 1]) @ poses[i]
        X1 = X @ rel[:3, :3].T + rel[:3, 3] + t2
        z_pred = X1[:, 2]
        z_there = d1[v1, u1]
        agree = np.abs(z_there - z_pred) < 0.05 + 0.02 * z_pred
        assert agree.mean() > 0.97, agree.mean()
        moving_any |= bool(np.load(ex / f"moving/{i:06d}.npy").any())
        sf = np.load(ex / f"scene_flow/{i:06d}.npy")
        assert sf.shape == (len(read_scan(sim_roots[0] / f"sequences/00/velodyne/{i:06d}.bin")), 3)


def _normal_matrix(points: np.ndarray) -> np.ndarray:
    """Sum of n n^T over points with well-defined normals: the translation block of point-to-plane ICP."""
    tree = cKDTree(points)
    sub = points[::4]
    _, idx = tree.query(sub, k=12)
    nb = points[idx]
    c = nb.mean(1)
    cov = np.einsum("nki,nkj->nij", nb - c[:, None], nb - c[:, None]) / 12
    w, v = np.linalg.eigh(cov)
    n = v[:, :, 0][w[:, 0] < 0.1 * w[:, 1]]
    return n.T @ n


def test_tunnel_degenerate_for_lidar_but_textured_for_camera():
    out = {}
    for preset in ("tunnel", "urban"):
        cfg = SimConfig.for_preset(preset, seed=1, frames=20)
        r = FrameRenderer(build_sequence(cfg, "00"), cfg, 0)
        # The geometry decides degeneracy: noise-free ranges keep range noise from tilting the normals.
        ret = FrameRenderer(r.world, cfg.with_noise_free_lidar(), 0).lidar(10)
        w, v = np.linalg.eigh(_normal_matrix(ret.scan[:, :3].astype(np.float64)))
        hits, surf, _, dirs = r.camera_hits(10)
        img, _ = r.image(10, hits, surf, dirs)
        g = img.mean(2)
        energy = np.mean(np.abs(np.diff(g, axis=0))[:, :-1] + np.abs(np.diff(g, axis=1))[:-1])
        forward = r.lidar_pose(10)[:3, 0]  # driving direction is the LiDAR's x axis (no side slip in tunnels)
        out[preset] = (w[0] / w[2], abs(v[:, 0] @ np.array([1.0, 0, 0])), energy, forward)
    tunnel, urban = out["tunnel"], out["urban"]
    print("normal-matrix eigenvalue ratio min/max: tunnel %.4f, urban %.4f" % (tunnel[0], urban[0]))
    assert tunnel[0] < 0.01, tunnel
    assert tunnel[0] < 0.1 * urban[0], (tunnel, urban)
    assert tunnel[1] > 0.95  # the weak direction is along the drive
    assert tunnel[2] > 0.6 * urban[2], (tunnel[2], urban[2])  # the camera still sees texture


def test_replay_kitti_trajectory(tmp_path, run_cli, real_data):
    from dvlo.trajectory import read_kitti_poses

    src = ODOM_POSES / "00.txt"
    r = run_cli("simulate", "--out", tmp_path, "--sequences", "00", "--frames", "2", "--trajectory", src)
    assert r.code == 0, r.err
    np.testing.assert_allclose(read_kitti_poses(tmp_path / "poses/00.txt"), read_kitti_poses(src)[:2], atol=1e-9)
    assert len(KittiOdometrySequence(tmp_path, "00")) == 2


def test_straight_trajectory_replays_as_a_tunnel_with_varying_speed(tmp_path):
    """scripts/straight_trajectory.py (run 17's tunnel drives): a straight path, so the replay keeps its tunnel,
    with a speed that changes within its bounds and acceleration limit."""
    import subprocess
    import sys

    from conftest import REPO

    from dvlo.sim.config import TUNNEL
    from dvlo.sim.trajectory import replay_trajectory
    from dvlo.trajectory import read_kitti_poses

    out = tmp_path / "straight.txt"
    subprocess.run([sys.executable, str(REPO / "scripts/straight_trajectory.py"), str(out), "--seed", "2"],
                   check=True)
    poses = read_kitti_poses(out)
    step = np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1)
    assert len(poses) == 150 and step.min() >= 0.3 - 1e-9 and step.max() <= 2.0 + 1e-9
    assert np.abs(np.diff(step)).max() <= 0.03 + 2e-4  # 3 m/s² at 10 Hz; the file holds 7 digits (0.1 mm here)
    assert step.max() - step.min() > 0.5  # the speed really varies
    cfg = SimConfig.for_preset("tunnel", seed=1, frames=150)
    traj = replay_trajectory(cfg, out, np.random.SeedSequence(1))
    kinds = traj.road.kind[np.searchsorted(traj.road.s, traj.ego_s)]
    assert (kinds == TUNNEL).all()


def test_bad_trajectory_line_is_a_clean_error(tmp_path, run_cli, real_data):
    lines = (ODOM_POSES / "00.txt").read_text().splitlines()[:5]
    lines[2] = "1 2 3 not-a-number"
    bad = tmp_path / "bad_poses.txt"
    bad.write_text("\n".join(lines) + "\n")
    out = tmp_path / "out"
    r = run_cli("simulate", "--out", out, "--frames", "3", "--trajectory", bad)
    assert_clean_error(r, str(bad), "line 3")
    assert not out.exists()
    short = tmp_path / "short.txt"
    short.write_text("\n".join(lines[:2]) + "\n")
    assert_clean_error(run_cli("simulate", "--out", out, "--frames", "3", "--trajectory", short), str(short), "2 poses")
    missing = tmp_path / "missing.txt"
    assert_clean_error(run_cli("simulate", "--out", out, "--trajectory", missing), str(missing))


def test_another_scanner(tmp_path, run_cli):
    """`--lidar-beams/--lidar-fov/--lidar-firings`: a 16-beam scanner over +15°..−15° with 900 firings a ring has its
    beams evenly spread over that field (ends kept at the limits), at most 16 × 900 returns."""
    r = run_cli("simulate", "--out", tmp_path / "vlp", "--frames", "1", "--lidar-beams", "16", "--lidar-fov", "15,-15",
                "--lidar-firings", "900")
    assert r.code == 0, r.err
    scan = np.fromfile(tmp_path / "vlp/sequences/00/velodyne/000000.bin", np.float32).reshape(-1, 4)
    elevation = np.degrees(np.arcsin(scan[:, 2] / np.linalg.norm(scan[:, :3], axis=1)))
    assert elevation.min() >= -15.001 and elevation.max() <= 15.001
    rings = np.unique(np.round((elevation + 15) / 2.0))  # beams 2° apart, each within ±0.1° (calibration pattern)
    assert len(rings) == 16 and 0.5 * 16 * 900 < len(scan) <= 16 * 900
    for fov in ("5", "-15,15", "15,-95"):
        assert_clean_error(run_cli("simulate", "--out", tmp_path / "x", "--frames", "1", "--lidar-fov", fov),
                           "dvlo simulate: error:", "--lidar-fov")
    assert not (tmp_path / "x").exists()


def test_unknown_preset_is_refused(tmp_path, run_cli):
    assert_clean_error(run_cli("simulate", "--out", tmp_path / "x", "--preset", "moon"), "moon")
    assert not (tmp_path / "x").exists()


def test_failure_leaves_nothing_half_written(tmp_path, run_cli, monkeypatch):
    from dvlo.sim import render

    real = render.FrameRenderer.render

    def failing(self, i, with_flow):
        if i == 1:
            raise RuntimeError("disk on fire")
        return real(self, i, with_flow)

    monkeypatch.setattr(render.FrameRenderer, "render", failing)
    with pytest.raises(RuntimeError):
        from dvlo.sim import simulate

        simulate(tmp_path / "root", ["00"], SimConfig(frames=2), progress=False)
    assert not (tmp_path / "root").exists()
    assert list(tmp_path.iterdir()) == []
