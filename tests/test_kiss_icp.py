"""The KISS-ICP baseline against a known motion: a sensor driven through a ray-cast room with pillars, its scans in
the sensor frame fed as `dvlo odometry --method kiss-icp` feeds them, must give back the true frame-to-frame motion."""

from __future__ import annotations

import numpy as np
import pytest

from dvlo.baselines.kiss_icp import KissIcpOdometry
from dvlo.data.calib import Calib
from dvlo.data.kitti import KittiOdometryWriter
from dvlo.geometry.numpy_se3 import rot_z, se3
from dvlo.trajectory import read_kitti_poses

FRAMES = 6
STEP = se3(rot_z(np.radians(2.0)), np.array([0.8, 0.05, 0.0]))  # per frame: 0.8 m forward, 5 cm left, 2° yaw
# KISS-ICP's own accuracy here, at its defaults (1 m voxels, so ~1.5 m voxels of source points): over 12 scan
# seeds the worst frame of a drive was 4-8 cm and 0.14-0.29° off. A wrong frame convention is off by metres, a
# stuck or halved motion by 0.4 m and more.
TOL_M, TOL_DEG = 0.10, 0.5

GROUND, WALL_TOP = -1.73, 4.0  # m, world z; the sensor rides at z = 0
ROOM = (np.array([-20.0, -8.0, GROUND]), np.array([30.0, 8.0, WALL_TOP]))  # walls and ground, open at the top


def scatter_pillars(n: int = 20, seed: int = 3) -> list[tuple[np.ndarray, np.ndarray]]:
    """(lo, hi) corners of `n` solid boxes, 0.4-1.5 m wide and 0.5-3 m tall, off the sensor's path: structure along
    the corridor, so that the forward motion is observable (walls and ground alone would leave it to the end walls)."""
    rng = np.random.default_rng(seed)
    boxes = []
    while len(boxes) < n:
        c = np.array([rng.uniform(-18, 28), rng.uniform(-7, 7)])
        if abs(c[1]) < 2.0 and -2 < c[0] < 10:
            continue  # the drive goes there
        half = rng.uniform(0.4, 1.5, 2) / 2
        boxes.append((np.array([*(c - half), GROUND]), np.array([*(c + half), rng.uniform(0.5, 3.0)])))
    return boxes


PILLARS = scatter_pillars()

# KITTI-like LiDAR -> camera (x forward -> z forward, with an offset), so the camera-frame output is checked too.
TR = se3(np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]]), np.array([0.05, -0.08, -0.27]))
K = np.array([[100.0, 0.0, 8.0], [0.0, 100.0, 8.0], [0.0, 0.0, 1.0]])


def slab_bounds(o: np.ndarray, d: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per ray (o [3], d [R, 3]) the distances [R, 3] to the box's lower and upper face of each axis (±inf when
    parallel)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        return (lo - o) / d, (hi - o) / d


def ray_cast(sensor: np.ndarray, rng: np.random.Generator, n_az: int = 720, n_el: int = 32) -> np.ndarray:
    """A scan from world pose `sensor` [4, 4]: [N, 4] float32 (x, y, z in the sensor frame, reflectance 0), 1 cm
    range noise. The n_az × n_el rays point in random directions of a 64-beam scanner's vertical field of view, not
    on fixed rings: rings drawn on the ground move with the sensor, and point-to-point ICP matches ring to ring (with
    fixed rings KISS-ICP found as little as a third of the first frames' motion here)."""
    A = rng.uniform(-np.pi, np.pi, n_az * n_el)
    E = np.radians(rng.uniform(-24.0, 4.0, n_az * n_el))
    d_s = np.stack((np.cos(E) * np.cos(A), np.cos(E) * np.sin(A), np.sin(E)), -1).reshape(-1, 3)  # [R, 3] sensor
    d_w = d_s @ sensor[:3, :3].T  # [R, 3] world
    o = sensor[:3, 3]
    # Inside the room a ray leaves through the nearest face ahead of it; through the open top it returns nothing.
    a, b = slab_bounds(o, d_w, *ROOM)
    exit_t = np.maximum(a, b)  # [R, 3] the face ahead on each axis
    axis = np.argmin(exit_t, axis=1)
    t = exit_t[np.arange(len(d_w)), axis]
    t[(axis == 2) & (d_w[:, 2] > 0)] = np.inf
    for lo, hi in PILLARS:  # a solid box: entered where the last slab is entered, if before any slab is left
        a, b = slab_bounds(o, d_w, lo, hi)
        t_in, t_out = np.minimum(a, b).max(axis=1), np.maximum(a, b).min(axis=1)
        hit = (t_in > 0) & (t_in <= t_out)
        t = np.where(hit, np.minimum(t, t_in), t)
    keep = np.isfinite(t)
    r = t[keep] + rng.normal(0.0, 0.01, keep.sum())
    xyz = d_s[keep] * r[:, None]  # [N, 3] sensor frame
    return np.hstack((xyz, np.zeros((len(xyz), 1)))).astype(np.float32)


@pytest.fixture(scope="module")
def drive() -> tuple[np.ndarray, list[np.ndarray]]:
    """World poses [FRAMES, 4, 4] of the sensor and its scans."""
    rng = np.random.default_rng(7)
    poses = [np.eye(4)]
    for _ in range(FRAMES - 1):
        poses.append(poses[-1] @ STEP)
    poses = np.stack(poses)
    return poses, [ray_cast(p, rng) for p in poses]


def relative(poses: np.ndarray) -> np.ndarray:
    """Frame-to-frame motions [n-1, 4, 4]: frame i's pose in frame i-1."""
    return np.linalg.inv(poses[:-1]) @ poses[1:]


def assert_motions_match(est: np.ndarray, gt: np.ndarray) -> None:
    for i, (e, g) in enumerate(zip(relative(est), relative(gt)), start=1):
        err = np.linalg.inv(g) @ e
        dt = float(np.linalg.norm(err[:3, 3]))
        dr = float(np.degrees(np.arccos(np.clip((np.trace(err[:3, :3]) - 1) / 2, -1.0, 1.0))))
        assert dt < TOL_M and dr < TOL_DEG, f"frame {i}: translation off by {dt:.3f} m, rotation by {dr:.3f}°"


def test_scene_is_what_icp_needs(drive):
    """The fixture's own sanity: thousands of points per scan, ground and walls and pillars all seen."""
    _, scans = drive
    for scan in scans:
        assert 5_000 < len(scan) <= 23_040 and np.isfinite(scan).all()
        r = np.linalg.norm(scan[:, :2], axis=1)
        assert (scan[:, 2] < -1.6).sum() > 1000 and (r > 15).sum() > 500 and (r < 6).sum() > 200


def test_wrapper_recovers_the_known_motion(drive):
    """`.step` returns each frame's LiDAR pose in frame 0; frame 0 is the identity."""
    gt, scans = drive
    odo = KissIcpOdometry()
    est = np.stack([odo.step(scan) for scan in scans])
    np.testing.assert_allclose(est[0], np.eye(4), atol=1e-12)
    assert_motions_match(est, np.linalg.inv(gt[0]) @ gt)


def test_a_dropped_scan_is_not_registered(drive):
    """The streaming baseline skips a driver's empty scan as `dvlo.Odometry` does: the previous motion for it, and
    the next scan registered against the last good one (KISS-ICP itself would register nothing, or fail)."""
    gt, scans = drive
    odo = KissIcpOdometry()
    est = [odo.step(scans[0]), odo.step(scans[1]), odo.step(np.zeros((500, 4), np.float32))]
    est += [odo.step(scan) for scan in scans[2:]]
    assert odo.dropped_frames == [2]
    est = np.stack(est)
    np.testing.assert_allclose(est[2], est[1] @ est[1], atol=1e-12)  # frame 1's motion once more
    assert_motions_match(np.delete(est, 2, axis=0), np.linalg.inv(gt[0]) @ gt)  # the rest is the true drive


def test_dvlo_odometry_kiss_icp_recovers_the_known_motion(drive, run_cli, tmp_path):
    """Through the command, from files: the written cam0 trajectory has the true camera motion."""
    gt, scans = drive
    root = tmp_path / "kitti"
    writer = KittiOdometryWriter(root, "00")
    image = np.full((16, 16, 3), 128, np.uint8)  # KISS-ICP never looks at it; the layout needs one per frame
    for i, scan in enumerate(scans):
        writer.write_frame(i, scan, image)
    gt_cam = TR @ (np.linalg.inv(gt[0]) @ gt) @ np.linalg.inv(TR)  # KITTI poses: cam0 in cam0 of frame 0
    writer.write_meta(Calib.single_camera(K, TR), np.arange(FRAMES) * 0.1, gt_cam)
    r = run_cli("odometry", "--data", root, "--sequence", "00", "--out", tmp_path / "out", "--method", "kiss-icp")
    assert r.code == 0, r.err
    est = read_kitti_poses(tmp_path / "out" / "00.txt")
    assert est.shape == (FRAMES, 4, 4)
    np.testing.assert_allclose(est[0], np.eye(4), atol=1e-9)
    assert_motions_match(est, gt_cam)
