"""Direct alignment (`dvlo.direct_alignment`): simulated frames with known motion, perturbed, must come back."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from conftest import RAW_DATE, RAW_DRIVE

from dvlo.direct_alignment import AlignmentConfig, DirectAligner, grid_normals
from dvlo.sim import SimConfig, build_sequence
from dvlo.sim.camera import kitti_calib
from dvlo.sim.render import FrameRenderer

pytestmark = pytest.mark.usefixtures("one_thread")


def _frames(preset: str, seed: int, i: int):
    """Frames i−1 and i of a simulated sequence: ((scan, image) × 2, the true T(i) in the LiDAR frame)."""
    cfg = SimConfig.for_preset(preset, seed=seed, frames=i + 1)
    r = FrameRenderer(build_sequence(cfg, "00"), cfg, 0)
    out = []
    for k in (i - 1, i):
        hits, surf, _, dirs = r.camera_hits(k)
        out.append((r.lidar(k).scan[:, :3], r.image(k, hits, surf, dirs)[0]))
    return out, np.linalg.inv(r.lidar_pose(i - 1)) @ r.lidar_pose(i)


@pytest.fixture(scope="module")
def tunnel():
    return _frames("tunnel", 1, 10)


@pytest.fixture(scope="module")
def urban():
    return _frames("urban", 1, 10)


def _perturbed(T: np.ndarray, dt: np.ndarray, yaw_deg: float) -> np.ndarray:
    c, s = np.cos(np.radians(yaw_deg)), np.sin(np.radians(yaw_deg))
    D = np.eye(4)
    D[:2, :2] = [[c, -s], [s, c]]
    D[:3, 3] = dt
    return D @ T


def _errors(T: np.ndarray, T_true: np.ndarray) -> tuple[float, float]:
    E = np.linalg.inv(T_true) @ T
    return float(np.linalg.norm(E[:3, 3])), float(np.degrees(np.arccos(np.clip((np.trace(E[:3, :3]) - 1) / 2, -1, 1))))


def _refine(frames, T: np.ndarray, config: AlignmentConfig | None = None, black: bool = False) -> np.ndarray:
    (scan0, img0), (scan1, img1) = frames
    al = DirectAligner(kitti_calib(), config)
    if black:
        img0, img1 = np.zeros_like(img0), np.zeros_like(img1)
    return al.refine(T, al.frame(scan1, img1), al.frame(scan0, img0))


def test_tunnel_motion_the_lidar_cannot_see_comes_from_the_images(tunnel):
    frames, T_true = tunnel
    assert T_true[0, 3] > 1.0  # driving forward along the tunnel
    start = _perturbed(T_true, np.array([0.8, 0.0, 0.0]), 0.3)  # 0.8 m short or long: what the network misses
    t_err, r_err = _errors(_refine(frames, start), T_true)
    assert t_err < 0.03 and r_err < 0.05, (t_err, r_err)
    # the LiDAR term alone cannot: with black images the pose is handed back unchanged
    assert np.array_equal(_refine(frames, start, black=True), start)


def test_urban_pose_is_refined_in_all_six_degrees(urban):
    frames, T_true = urban
    start = _perturbed(T_true, np.array([0.25, -0.15, 0.1]), -0.5)
    t_err, r_err = _errors(_refine(frames, start), T_true)
    assert t_err < 0.03 and r_err < 0.05, (t_err, r_err)
    images_only = _refine(frames, start, AlignmentConfig(geometry_weight=0.0))
    assert _errors(images_only, T_true)[0] < 0.05


def test_alignment_moving_too_far_is_refused(tunnel):
    frames, T_true = tunnel
    start = _perturbed(T_true, np.array([0.8, 0.0, 0.0]), 0.0)
    assert np.array_equal(_refine(frames, start, AlignmentConfig(max_translation=0.2)), start)


def test_real_kitti_frames_converge_to_one_pose_near_the_oxts_motion(shared_data):
    """Real KITTI raw: the scans are not motion-compensated and OXTS is not exact, so the check is that the
    alignment started 0.3 m off lands where the one started at the OXTS motion lands, within 0.12 m of OXTS."""
    from dvlo.data.kitti_raw import KittiRawDrive

    drive = KittiRawDrive(RAW_DATE, RAW_DRIVE)
    al = DirectAligner(drive.calib)
    prev, cur = al.frame(drive.scan(0), drive.image(0)), al.frame(drive.scan(1), drive.image(1))
    T_oxts = drive.calib.cam_to_lidar(np.linalg.inv(drive.poses[0]) @ drive.poses[1])
    from_oxts = al.refine(T_oxts, cur, prev)
    from_off = al.refine(_perturbed(T_oxts, np.array([0.3, 0.0, 0.0]), 0.0), cur, prev)
    assert _errors(from_off, from_oxts)[0] < 0.03
    assert _errors(from_off, T_oxts)[0] < 0.12


def test_grid_normals_of_a_wall_and_a_depth_jump():
    # a wall x = 5 m seen on a 5×9 grid, the middle columns 10 m deep (a jump)
    y, z = np.meshgrid(np.linspace(-1, 1, 9), np.linspace(-0.5, 0.5, 5))
    xyz = np.stack((np.full_like(y, 5.0), y, z), -1)
    xyz[:, 4, 0] = 10.0
    n = grid_normals(torch.as_tensor(xyz, dtype=torch.float32)).numpy()
    inner = n[1:-1, [1, 7]]  # rows 0 and 4 have no row above / below; columns next to the jump are cut
    assert np.allclose(np.abs(inner[..., 0]), 1.0, atol=1e-5) and np.allclose(inner[..., 1:], 0.0, atol=1e-5)
    assert np.isnan(n[:, 3:6]).all() and np.isnan(n[0]).all() and np.isnan(n[-1]).all()
