"""Direct alignment (`dvlo.direct_alignment`): simulated frames with known motion, perturbed, must come back."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch
from conftest import RAW_DATE, RAW_DRIVE, REAL_DATA

from dvlo.direct_alignment import AlignmentConfig, DirectAligner, _subset, grey_pyramid, grid_normals
from dvlo.sim import SimConfig, build_sequence
from dvlo.sim.camera import kitti_calib
from dvlo.sim.config import LidarConfig
from dvlo.sim.render import FrameRenderer
from dvlo.trajectory import read_kitti_poses, write_kitti_poses

pytestmark = pytest.mark.usefixtures("one_thread")


def _frames(preset: str, seed: int, i: int, lidar: LidarConfig | None = None, trajectory=None):
    """Frames i−1 and i of a simulated sequence (`trajectory`: a KITTI poses file to replay): ((scan, image) × 2,
    the true T(i) in the LiDAR frame)."""
    cfg = SimConfig.for_preset(preset, seed=seed, frames=i + 1)
    if lidar is not None:
        cfg = dataclasses.replace(cfg, lidar=lidar)
    r = FrameRenderer(build_sequence(cfg, "00", trajectory), cfg, 0)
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


@pytest.fixture(scope="module")
def sharp_turn(tmp_path_factory):
    """KITTI 00's sharpest turn replayed (its frames 3678-3686, 4.4-4.8° of yaw a frame at about 0.5 m a frame)."""
    path = tmp_path_factory.mktemp("turn") / "00.txt"
    write_kitti_poses(path, read_kitti_poses(REAL_DATA / "odometry-poses" / "00.txt")[3678:3687])
    return _frames("urban", 1, 8, trajectory=path)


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


def test_a_sharp_turn_under_or_over_turned_by_the_network_comes_back(sharp_turn):
    """Issue #29 saw `--align` keep a sharp turn's under-turn. The network's yaw a fifth short (or a quarter long)
    and 10 cm off sideways, or the whole turn missed: the alignment must land on the true turn."""
    frames, T_true = sharp_turn
    yaw = math.degrees(math.atan2(T_true[1, 0], T_true[0, 0]))
    assert abs(yaw) > 4.0  # a sharp turn indeed
    for gain in (0.8, 1.25):
        start = _perturbed(T_true, np.array([0.0, 0.1, 0.0]), (gain - 1.0) * yaw)
        assert _errors(start, T_true)[1] > 0.9
        t_err, r_err = _errors(_refine(frames, start), T_true)
        assert t_err < 0.03 and r_err < 0.05, (gain, t_err, r_err)
    # A network that missed the whole turn (4.8°) is within the move limit (6°) and comes back too
    t_err, r_err = _errors(_refine(frames, _perturbed(T_true, np.zeros(3), -yaw)), T_true)
    assert t_err < 0.03 and r_err < 0.05, ("missed", t_err, r_err)
    # beyond the limit the network's pose is kept, not a guess
    far = _perturbed(T_true, np.zeros(3), 7.0)
    assert np.array_equal(_refine(frames, far), far)


def test_alignment_moving_too_far_is_refused(tunnel):
    frames, T_true = tunnel
    start = _perturbed(T_true, np.array([0.8, 0.0, 0.0]), 0.0)
    assert np.array_equal(_refine(frames, start, AlignmentConfig(max_translation=0.2)), start)


def test_a_second_start_at_the_previous_motion_rescues_a_network_far_off(tunnel):
    """The network says the car nearly stopped (1.5 m short, 0.18 m of motion): from there the alignment fails and
    is refused; started also from the previous frame's motion (5 cm and 0.1° off here), it comes back."""
    frames, T_true = tunnel
    start = _perturbed(T_true, np.array([-1.5, 0.0, 0.0]), 0.0)
    previous = _perturbed(T_true, np.array([0.05, 0.0, 0.0]), 0.1)
    (scan0, img0), (scan1, img1) = frames
    al = DirectAligner(kitti_calib())
    cur, prev = al.frame(scan1, img1), al.frame(scan0, img0)
    assert np.array_equal(al.refine(start, cur, prev), start)
    t_err, r_err = _errors(al.refine(start, cur, prev, prior=previous), T_true)
    assert t_err < 0.03 and r_err < 0.05, (t_err, r_err)
    # the move limits bound the correction of the network's T, whichever the start
    limited = DirectAligner(kitti_calib(), AlignmentConfig(max_translation=0.2))
    assert np.array_equal(limited.refine(start, cur, prev, prior=previous), start)
    # a prior within `prior_gap` (0.1 m) of where the alignment from the network's T ends is no second start
    assert np.array_equal(al.refine(T_true, cur, prev, prior=previous), al.refine(T_true, cur, prev))


def test_real_kitti_frames_converge_to_one_pose_near_the_oxts_motion(real_data):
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


def test_another_scanner_gets_its_own_range_image():
    """A 32-beam scanner (+15° to −25°, 1024 firings a ring) on the HDL-64E's 64×1800 grid fills every other
    column at most, so no range pixel has the neighbours a normal needs and the LiDAR term is off. On its own grid
    (`lidar_grid`, `lidar_fov_deg`) the normals are there and the pose comes back in all six degrees."""
    lidar = LidarConfig(beams=32, fov_up_deg=15.0, fov_down_deg=-25.0, layout="uniform", azimuth_steps=1024)
    frames, T_true = _frames("urban", 1, 10, lidar)
    own = AlignmentConfig(lidar_grid=(32, 1024), lidar_fov_deg=(15.0, -25.0))
    scan = frames[1][0]

    def normals(config: AlignmentConfig) -> int:
        return int((DirectAligner(kitti_calib(), config).frame(scan, None).normals.abs().sum(0) > 0).sum())

    assert normals(AlignmentConfig()) == 0
    assert normals(own) > 0.1 * len(scan)
    start = _perturbed(T_true, np.array([0.25, -0.15, 0.1]), -0.5)
    t_err, r_err = _errors(_refine(frames, start, own), T_true)
    assert t_err < 0.03 and r_err < 0.05, (t_err, r_err)


def test_alignment_config_from_json():
    cfg = AlignmentConfig.from_json('{"lidar_grid": [16, 1800], "lidar_fov_deg": [15, -15], "occlusion_ratio": null}')
    assert cfg == AlignmentConfig(lidar_grid=(16, 1800), lidar_fov_deg=(15.0, -15.0), occlusion_ratio=None)
    assert AlignmentConfig.from_json("{}") == AlignmentConfig()
    for text in ('{"levelz": 4}', '{"normal_step": [1]}', '{"geometry_normals": "both"}', '{"lidar_grid": [1, 9]}'):
        with pytest.raises(ValueError):
            AlignmentConfig.from_json(text)


def test_grid_normals_of_a_wall_and_a_depth_jump():
    # a wall x = 5 m seen on a 5×9 grid, the middle columns 10 m deep (a jump)
    y, z = np.meshgrid(np.linspace(-1, 1, 9), np.linspace(-0.5, 0.5, 5))
    xyz = np.stack((np.full_like(y, 5.0), y, z), -1)
    xyz[:, 4, 0] = 10.0
    n = grid_normals(torch.as_tensor(xyz, dtype=torch.float32).permute(2, 0, 1)).permute(1, 2, 0).numpy()  # planar
    inner = n[1:-1, [1, 7]]  # rows 0 and 4 have no row above / below; columns next to the jump are cut
    assert np.allclose(np.abs(inner[..., 0]), 1.0, atol=1e-5) and np.allclose(inner[..., 1:], 0.0, atol=1e-5)
    assert np.isnan(n[:, 3:6]).all() and np.isnan(n[0]).all() and np.isnan(n[-1]).all()


def test_grey_pyramid_levels_are_the_2x2_means_avg_pool2d_makes():
    image = np.random.default_rng(0).integers(0, 255, (371, 1227, 3), dtype=np.uint8)  # odd sizes: edges cropped
    levels = grey_pyramid(image, 5, first=1)
    rgb = torch.as_tensor(image, dtype=torch.float32)
    grey = (rgb[..., 0] * 0.299 + rgb[..., 1] * 0.587 + rgb[..., 2] * 0.114) / 255.0
    assert torch.equal(levels[0][0], grey)
    for below, level in zip(levels, levels[1:]):
        g = below[0]
        h, w = g.shape[0] // 2 * 2, g.shape[1] // 2 * 2
        assert torch.equal(level[0], torch.nn.functional.avg_pool2d(g[None, None, :h, :w], 2)[0, 0])


def _planar(points: np.ndarray) -> torch.Tensor:
    """[N, 3] -> the aligner's planar float32 `[3, N]`."""
    return torch.as_tensor(points.T, dtype=torch.float32).contiguous()


def test_points_hidden_behind_a_pole_are_not_visible():
    """A wall 20 m ahead and a 0.6 m wide pole 8 m ahead: the wall behind the pole (as the camera, 0.27 m ahead of
    the LiDAR, sees it) is hidden; the wall beside it and the pole itself are visible."""
    y, z = np.meshgrid(np.arange(-5.0, 5.0, 0.05), np.arange(-1.5, 1.5, 0.05))
    wall = np.stack((np.full(y.size, 20.0), y.ravel(), z.ravel()), 1)
    py, pz = np.meshgrid(np.arange(-0.3, 0.3, 0.02), np.arange(-1.5, 1.5, 0.02))
    pole = np.stack((np.full(py.size, 8.0), py.ravel(), pz.ravel()), 1)
    al = DirectAligner(kitti_calib())
    image = np.random.default_rng(0).integers(0, 255, (376, 1241, 3), dtype=np.uint8)
    frame = al.frame(np.concatenate((wall, pole)), image)
    seen = al.visible(_planar(wall), frame).numpy()
    inner = (np.abs(wall[:, 1]) < 0.5) & (np.abs(wall[:, 2]) < 1.0)  # behind the pole from the camera
    outer = np.abs(wall[:, 1]) > 1.2
    assert not seen[inner].any() and seen[outer].all()
    assert al.visible(_planar(pole), frame).all()
    no_test = DirectAligner(kitti_calib(), AlignmentConfig(occlusion_ratio=None))
    assert no_test.visible(_planar(wall), no_test.frame(wall, image)).all()


def _scan_of(centre: np.ndarray, sphere: tuple[np.ndarray, float]) -> np.ndarray:
    """Noise-free LiDAR points from `centre` on a 64×1800 beam pattern: a ball (centre, radius), the ground 1.73 m
    below and a wall 30 m ahead, whichever each beam meets first (LiDAR-frame coordinates of that centre)."""
    el = np.radians(np.linspace(2.0, -24.8, 64))
    az = np.radians(np.arange(1800) * 0.2)
    d = np.stack(np.broadcast_arrays(np.cos(el)[:, None] * np.cos(az), np.cos(el)[:, None] * np.sin(az),
                                     np.sin(el)[:, None]), -1).reshape(-1, 3)
    t = np.full(len(d), np.inf)
    ground = -1.73 / np.where(d[:, 2] < -1e-6, d[:, 2], -1e-6)
    wall = (30.0 - centre[0]) / np.where(d[:, 0] > 1e-6, d[:, 0], 1e-6)
    t = np.minimum(np.where(d[:, 2] < -1e-6, ground, np.inf), np.where(d[:, 0] > 1e-6, wall, np.inf))
    c, rad = sphere[0] - centre, sphere[1]
    b = d @ c
    disc = b**2 - (c @ c - rad**2)
    ball = np.where(disc > 0, b - np.sqrt(np.maximum(disc, 0)), np.inf)
    t = np.minimum(t, np.where(ball > 0, ball, np.inf))
    keep = np.isfinite(t) & (t < 80)
    return (d[keep] * t[keep, None]).astype(np.float32)


def test_no_normals_across_creases_leaves_little_pitch_bias_at_the_true_pose():
    """Frames 1 m apart before a wall, a ball and the ground, noise-free: at the true pose the Gauss-Newton step of
    the point-to-plane term alone is the bias of its objective. Normals across the wall's foot (a crease) tilt
    and pull the pitch by 5 mdeg; without them it is under 2 (frame i−1's normals alone, to see the check alone)."""
    ball = (np.array([8.0, 2.0, 0.0]), 2.0)
    prev_scan, cur_scan = _scan_of(np.zeros(3), ball), _scan_of(np.array([1.0, 0.0, 0.0]), ball)
    T = torch.eye(4, dtype=torch.float64)
    T[0, 3] = 1.0  # frame i -> i−1: 1 m forward
    pitch = {}
    for ratio in (None, 3.0):
        al = DirectAligner(kitti_calib(), AlignmentConfig(normal_crease_ratio=ratio, geometry_normals="target",
                                                          geometry_points=100_000))
        cur, prev = al.frame(cur_scan, None), al.frame(prev_scan, None)
        q = _subset(cur.scan, al.config.geometry_points, al.config.seed + 1)  # the range check's points, as refine
        H, g = al._geometric_system(T, *al._plane_points(cur, q), prev)
        pitch[ratio] = abs(math.degrees(float(torch.linalg.solve(H, -g)[1]))) * 1000  # mdeg
    assert pitch[3.0] < 2.0 and pitch[None] > 2 * pitch[3.0], pitch
