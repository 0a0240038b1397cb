"""KITTI raw reader and `dvlo convert-raw`, on the 5 real frames of drive 0013 (spec data-formats.md, KITTI raw).

The checks are physical: the written calibration must put painted lane markings (high LiDAR reflectance) on
thin bright image structures, and the OXTS pose chain must bring consecutive real scans onto each other.
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import numpy as np
import pytest
from conftest import RAW_DATE, RAW_DRIVE, assert_clean_error

from dvlo.data.kitti import KittiOdometrySequence
from dvlo.data.kitti_raw import (
    OXTS,
    KittiRawDrive,
    oxts_imu_poses,
    parse_timestamp_ns,
    read_timestamps,
)
from dvlo.geometry.numpy_se3 import rot_x, rot_y, rot_z, se3

SEQ = "13"
N_FRAMES = 5


def _convert(out: Path, *extra: str) -> None:
    from dvlo.cli import main

    try:
        main(["convert-raw", str(RAW_DATE), RAW_DRIVE, str(out), "--sequence", SEQ, *extra])
    except SystemExit as e:  # typer exits even on success
        assert e.code in (0, None), e.code


@pytest.fixture(scope="module")
def converted(tmp_path_factory, real_data) -> Path:
    """The 5 real frames converted once for the read-only checks."""
    out = tmp_path_factory.mktemp("odom")
    _convert(out)
    return out


@pytest.fixture(scope="module")
def seq(converted) -> KittiOdometrySequence:
    return KittiOdometrySequence(converted, SEQ)


@pytest.fixture
def raw_copy(tmp_path, real_data) -> Path:
    """A writable copy of the real date folder (the committed data stays untouched) to damage in one test."""
    dst = tmp_path / "raw" / RAW_DATE.name
    shutil.copytree(RAW_DATE, dst, copy_function=shutil.copyfile)
    for root, dirs, _ in os.walk(dst):
        for d in [root, *(os.path.join(root, x) for x in dirs)]:
            os.chmod(d, 0o755)
    return dst


def _hand_rigid(path: Path) -> np.ndarray:
    """Parse R and T from a raw calib file independently of the library."""
    rows = dict(line.split(":", 1) for line in path.read_text().splitlines() if ":" in line)
    T = np.eye(4)
    T[:3, :3] = np.array(rows["R"].split(), float).reshape(3, 3)
    T[:3, 3] = np.array(rows["T"].split(), float)
    return T


# --------------------------------------------------------------------------------------------- conversion


def test_convert_writes_an_odometry_sequence(run_cli, tmp_path, real_data):
    out = tmp_path / "odom"
    res = run_cli("convert-raw", RAW_DATE, RAW_DRIVE, out, "--sequence", SEQ)
    assert res.code == 0, res.err
    assert f"wrote {N_FRAMES} frames" in res.out and str(out / "sequences" / SEQ) in res.out
    seq = KittiOdometrySequence(out, SEQ)
    assert len(seq) == N_FRAMES and seq.poses is not None and len(seq.poses) == N_FRAMES
    names = sorted(p.name for p in (out / "sequences" / SEQ / "velodyne").iterdir())
    assert names == [f"{i:06d}.bin" for i in range(N_FRAMES)]
    assert seq.image_size == (375, 1242)
    # Scans are the raw ones, bit for bit; images are the raw PNGs.
    raw_scan = np.fromfile(RAW_DATE / RAW_DRIVE / "velodyne_points/data/0000000002.bin", np.float32).reshape(-1, 4)
    np.testing.assert_array_equal(seq.scan(2), raw_scan)
    drive = KittiRawDrive(RAW_DATE, RAW_DRIVE)
    np.testing.assert_array_equal(seq.image(3), drive.image(3))
    # times.txt: velodyne timestamps relative to frame 0 (~0.1035 s apart in this drive).
    assert seq.times[0] == 0.0
    np.testing.assert_allclose(np.diff(seq.times), 0.1035, atol=0.001)
    # No temporary folder is left beside the output.
    assert sorted(p.name for p in tmp_path.iterdir()) == ["odom"]


def test_calib_tr_is_rect_times_velo_to_cam_by_hand(seq):
    # Numbers typed from calib_cam_to_cam.txt (R_rect_00) and parsed from calib_velo_to_cam.txt.
    R_rect = np.eye(4)
    R_rect[:3, :3] = np.array(
        [9.999239e-01, 9.837760e-03, -7.445048e-03, -9.869795e-03, 9.999421e-01, -4.278459e-03,
         7.402527e-03, 4.351614e-03, 9.999631e-01]
    ).reshape(3, 3)  # fmt: skip
    velo_to_cam = _hand_rigid(RAW_DATE / "calib_velo_to_cam.txt")
    np.testing.assert_allclose(seq.calib.Tr, R_rect @ velo_to_cam, rtol=0, atol=1e-11)
    # P2 = P_rect_02 of the file; P0 = P_rect_00.
    np.testing.assert_allclose(seq.calib.P2[0, 3], 4.485728e01, rtol=1e-12)
    np.testing.assert_allclose(seq.calib.P0[:, :3], [[721.5377, 0, 609.5593], [0, 721.5377, 172.854], [0, 0, 1]])


def test_poses_start_at_identity_and_move_forward_at_the_oxts_speed(seq):
    P = seq.poses
    np.testing.assert_array_equal(P[0], np.eye(4))
    t = P[:, :3, 3]  # cam0: x right, y down, z forward
    steps = np.diff(t, axis=0)
    assert (steps[:, 2] > 0.8).all() and (steps[:, 2] < 1.6).all(), steps  # ~12 m/s at 10 Hz
    assert (np.abs(t[1:, :2]) < 0.1 * t[1:, 2:3]).all(), t  # straight ahead, no sideways drift
    # Displacement per frame against the OXTS forward speed integrated over the OXTS time step.
    drive = KittiRawDrive(RAW_DATE, RAW_DRIVE)
    vf = drive.oxts[:, OXTS["vf"]]
    v_horiz = np.hypot(drive.oxts[:, OXTS["vn"]], drive.oxts[:, OXTS["ve"]])
    np.testing.assert_allclose(v_horiz, vf, rtol=0.01)  # the two speed fields agree on a level road
    dt = np.diff(read_timestamps(drive.dir / "oxts" / "timestamps.txt"))
    expected = 0.5 * (vf[1:] + vf[:-1]) * dt
    np.testing.assert_allclose(np.linalg.norm(steps, axis=1), expected, rtol=0.02)  # measured: within 0.4 %
    # The drive's own Frame carries the same poses.
    np.testing.assert_allclose(drive.frame(4).pose, P[4], atol=1e-9)


def test_frame_range_rebases_poses_and_times(tmp_path, converted, real_data):
    out = tmp_path / "part"
    _convert(out, "--frames", "1:4")
    part = KittiOdometrySequence(out, SEQ)
    full = KittiOdometrySequence(converted, SEQ)
    assert len(part) == 3
    np.testing.assert_array_equal(part.poses[0], np.eye(4))
    rebased = np.linalg.inv(full.poses[1]) @ full.poses[1:4]
    # Mercator scale from frame 1 instead of frame 0: differs by ~1e-8 relative, far below 1e-6 m.
    np.testing.assert_allclose(part.poses, rebased, atol=1e-6)
    np.testing.assert_allclose(part.times, full.times[1:4] - full.times[1], atol=2e-6)  # times.txt holds 7 digits
    np.testing.assert_array_equal(part.scan(0), full.scan(1))


# --------------------------------------------------------------------------------------------- projection


def _project(scan: np.ndarray, P: np.ndarray, Tr: np.ndarray, hw: tuple[int, int], box="default"):
    import torch

    from dvlo.geometry import FusionBox, fusion_mask, project_to_image

    uv, depth, cam = project_to_image(torch.from_numpy(scan[:, :3].astype(np.float64)), torch.from_numpy(P),
                                      torch.from_numpy(Tr))  # fmt: skip
    mask = fusion_mask(uv, depth, cam, hw, box=FusionBox() if box == "default" else None)
    return uv.numpy(), depth.numpy(), mask.numpy()


def test_projection_lands_in_the_image_with_plausible_depths(seq):
    scan = seq.scan(0)
    _, depth, mask = _project(scan, seq.calib.P2, seq.calib.Tr, seq.image_size)
    d = depth[mask]
    p5, p50, p95 = np.percentile(d, [5, 50, 95])
    print(f"frame 0: {mask.sum()} of {len(scan)} fusable; depth p5 {p5:.2f} m, median {p50:.2f} m, p95 {p95:.2f} m")
    assert mask.sum() > 5000  # measured 17021 of 115267
    assert 2.0 < p5 and p95 < 80.0 and 5.0 < p50 < 40.0  # measured 5.95 / 12.84 / 41.77 m


def _lane_alignment(scan: np.ndarray, image: np.ndarray, P: np.ndarray, Tr: np.ndarray) -> float:
    """How well high-reflectance road returns land on thin bright image structures.

    Painted lane markings are the brightest-returning thing on asphalt (LiDAR reflectance) and thin white
    strokes in the image. A white top-hat (grey minus its 15x15 opening) keeps thin bright strokes and removes
    broad brightness (sunlit areas, sky, the white fence region), so the score does not reward a calibration
    for merely sliding points onto a brighter area. Score = mean top-hat under the top 5 % reflectance road
    points / mean top-hat under all road points: about 1 for a calibration that lands at random.
    """
    from scipy import ndimage

    grey = image.astype(np.float64).mean(axis=2)  # [H, W]
    tophat = grey - ndimage.grey_opening(grey, size=(15, 15))  # [H, W]
    xyz, refl = scan[:, :3], scan[:, 3]
    # Road in front: below the sensor by > 1.4 m (it sits 1.73 m above ground), within the lanes, 4-30 m ahead.
    road = (xyz[:, 2] < -1.4) & (np.abs(xyz[:, 1]) < 6.0) & (xyz[:, 0] > 4.0) & (xyz[:, 0] < 30.0)
    uv, _, mask = _project(scan, P, Tr, image.shape[:2], box=None)
    sel = mask & road
    px = uv[sel].astype(int)  # [M, 2] u, v
    t, r = tophat[px[:, 1], px[:, 0]], refl[sel]
    return float(t[r > np.percentile(r, 95)].mean() / t.mean())


def test_true_calibration_aligns_lane_markings_and_a_wrong_one_does_not(seq):
    # Measured (frames 0-4): true Tr 1.6-2.6; 1-8 deg yaw errors, +-2 deg pitch, +-5 deg roll all <= 1.5.
    Tr = seq.calib.Tr
    wrong = {
        "yaw +5 deg": Tr @ se3(rot_z(np.radians(5.0))),
        "yaw -5 deg": Tr @ se3(rot_z(np.radians(-5.0))),
        "pitch +2 deg": Tr @ se3(rot_y(np.radians(2.0))),
        "roll +5 deg": Tr @ se3(rot_x(np.radians(5.0))),
    }
    for i in (0, 2):
        scan, image = seq.scan(i), seq.image(i)
        good = _lane_alignment(scan, image, seq.calib.P2, Tr)
        bad = {k: _lane_alignment(scan, image, seq.calib.P2, T) for k, T in wrong.items()}
        print(f"frame {i}: true {good:.2f}, " + ", ".join(f"{k} {v:.2f}" for k, v in bad.items()))
        assert good > 1.4, good
        for k, v in bad.items():
            assert good > 1.3 * v, (i, k, good, v)


# ----------------------------------------------------------------------------------------- relative pose


def _nn_median(seq: KittiOdometrySequence, i: int, j: int) -> tuple[float, float, float]:
    """Median NN distance from scan j to scan i: untouched, moved by the pose chain, moved by its inverse.

    Only points above the ground (z > -1.3 m in the velodyne frame, 3-30 m away) count. Ground rings are
    fixed to the sensor, so on a flat road an unmoved scan's ground matches the previous ground perfectly
    whatever the motion; they would hide the signal (measured: all points give 0.060 m untouched vs
    0.070 m moved, because ring spacing, not alignment, dominates).
    """
    from scipy.spatial import cKDTree

    def points(k: int) -> np.ndarray:
        xyz = seq.scan(k)[:, :3].astype(np.float64)
        r = np.linalg.norm(xyz, axis=1)
        return xyz[(r > 3.0) & (r < 30.0) & (xyz[:, 2] > -1.3)]  # [N, 3]

    a, b = points(i), points(j)
    tree = cKDTree(a)
    T = seq.calib.cam_to_lidar(np.linalg.inv(seq.poses[i]) @ seq.poses[j])  # lidar_j -> lidar_i
    out = []
    for M in (np.eye(4), T, np.linalg.inv(T)):
        out.append(float(np.median(tree.query(b @ M[:3, :3].T + M[:3, 3])[0])))
    return tuple(out)


@pytest.mark.parametrize("j", [1, 2])
def test_pose_chain_brings_consecutive_scans_together(seq, j):
    plain, moved, inverse = _nn_median(seq, 0, j)
    print(f"scan {j} -> 0: median NN untouched {plain:.4f} m, moved {moved:.4f} m, inverse {inverse:.4f} m")
    # Measured: 0->1 0.173 / 0.069 / 0.257 m; 0->2 0.226 / 0.084 / 0.390 m.
    assert moved < 0.7 * plain
    assert moved < 0.5 * inverse  # the direction of the chain matters
    assert moved < 0.12  # a few cm of raw-scan skew and sampling, not decimetres


# ------------------------------------------------------------------------------------- formulas by hand


def test_timestamps_keep_nanoseconds(tmp_path):
    a = parse_timestamp_ns("2011-09-26 13:02:25.964389445")
    b = parse_timestamp_ns("2011-09-26 13:02:25.964389446")
    assert b - a == 1
    path = tmp_path / "timestamps.txt"
    path.write_text("2011-09-26 13:02:59.999999999\n2011-09-26 13:03:00.000000001\n2011-09-27 13:02:59.999999999\n")
    t = read_timestamps(path)
    assert t[0] == 0.0 and t[1] == 2e-9 and t[2] == 86400.0


def test_oxts_rotation_and_mercator_by_hand():
    packets = np.zeros((2, 30))
    packets[:, OXTS["lat"]] = 49.0
    packets[1, OXTS["lon"]] = 1e-4  # 1e-4 degree east
    packets[1, OXTS["alt"]] = 2.0
    roll, pitch, yaw = 0.1, -0.2, 1.3
    packets[1, [OXTS["roll"], OXTS["pitch"], OXTS["yaw"]]] = roll, pitch, yaw
    T = oxts_imu_poses(packets)
    np.testing.assert_allclose(T[0], np.eye(4))
    x = np.cos(np.radians(49.0)) * 6378137.0 * np.radians(1e-4)  # 7.30 m
    np.testing.assert_allclose(T[1, :3, 3], [x, 0.0, 2.0], atol=1e-9)
    np.testing.assert_allclose(T[1, :3, :3], rot_z(yaw) @ rot_y(pitch) @ rot_x(roll), atol=1e-12)


# ---------------------------------------------------------------------------------------------- bad input


def _assert_nothing_written(parent: Path, out: Path) -> None:
    assert not out.exists()
    assert not [p for p in parent.iterdir() if p.name.startswith(f".{out.name}.")], list(parent.iterdir())


def test_missing_calib_key(run_cli, raw_copy, tmp_path):
    path = raw_copy / "calib_cam_to_cam.txt"
    path.write_text("".join(l for l in path.read_text().splitlines(True) if not l.startswith("P_rect_02")))
    out = tmp_path / "odom"
    res = run_cli("convert-raw", raw_copy, RAW_DRIVE, out, "--sequence", SEQ)
    assert_clean_error(res, "calib_cam_to_cam.txt", "P_rect_02")
    _assert_nothing_written(tmp_path, out)


def test_oxts_line_with_wrong_field_count(run_cli, raw_copy, tmp_path):
    path = raw_copy / RAW_DRIVE / "oxts" / "data" / "0000000002.txt"
    path.write_text(" ".join(path.read_text().split()[:-1]) + "\n")
    out = tmp_path / "odom"
    res = run_cli("convert-raw", raw_copy, RAW_DRIVE, out, "--sequence", SEQ)
    assert_clean_error(res, "0000000002.txt", "29 fields", "expected 30")
    _assert_nothing_written(tmp_path, out)


def test_truncated_velodyne_scan_names_file_and_frame(run_cli, raw_copy, tmp_path):
    path = raw_copy / RAW_DRIVE / "velodyne_points" / "data" / "0000000003.bin"
    data = path.read_bytes()
    path.write_bytes(data[: len(data) - 5])
    out = tmp_path / "odom"
    res = run_cli("convert-raw", raw_copy, RAW_DRIVE, out, "--sequence", SEQ)
    # Frames 0-2 were already written inside the temporary folder: it must be gone.
    assert_clean_error(res, "0000000003.bin", "frame 3", "multiple of 16")
    _assert_nothing_written(tmp_path, out)


def test_image_count_disagrees_with_velodyne(run_cli, raw_copy, tmp_path):
    (raw_copy / RAW_DRIVE / "image_02" / "data" / "0000000004.png").unlink()
    out = tmp_path / "odom"
    res = run_cli("convert-raw", raw_copy, RAW_DRIVE, out, "--sequence", SEQ)
    assert_clean_error(res, "image_02", "has 4 frames", "5 scans")
    _assert_nothing_written(tmp_path, out)


def test_image_size_disagrees_with_calibration(run_cli, raw_copy, tmp_path):
    from PIL import Image

    path = raw_copy / RAW_DRIVE / "image_02" / "data" / "0000000001.png"
    with Image.open(path) as im:
        im.crop((0, 0, 1226, 370)).save(path)  # an odometry 04-10 size: the P_rect matrices no longer hold
    out = tmp_path / "odom"
    res = run_cli("convert-raw", raw_copy, RAW_DRIVE, out, "--sequence", SEQ)
    assert_clean_error(res, "0000000001.png", "frame 1", "370x1226", "S_rect_02", "375x1242")
    _assert_nothing_written(tmp_path, out)


def test_missing_drive_folder(run_cli, tmp_path, real_data):
    out = tmp_path / "odom"
    res = run_cli("convert-raw", RAW_DATE, "2011_09_26_drive_0099_sync", out, "--sequence", SEQ)
    assert_clean_error(res, "2011_09_26_drive_0099_sync", "drive folder not found")
    _assert_nothing_written(tmp_path, out)


def test_malformed_timestamp(run_cli, raw_copy, tmp_path):
    path = raw_copy / RAW_DRIVE / "velodyne_points" / "timestamps.txt"
    lines = path.read_text().splitlines()
    lines[2] = "2011-09-26 13:10:51,365098423"
    path.write_text("\n".join(lines) + "\n")
    out = tmp_path / "odom"
    res = run_cli("convert-raw", raw_copy, RAW_DRIVE, out, "--sequence", SEQ)
    assert_clean_error(res, "velodyne_points/timestamps.txt", "line 3")
    _assert_nothing_written(tmp_path, out)


def test_frame_range_outside_the_drive(run_cli, tmp_path, real_data):
    out = tmp_path / "odom"
    res = run_cli("convert-raw", RAW_DATE, RAW_DRIVE, out, "--sequence", SEQ, "--frames", "3:9")
    assert_clean_error(res, RAW_DRIVE, "3:9", "5 frames")
    _assert_nothing_written(tmp_path, out)
