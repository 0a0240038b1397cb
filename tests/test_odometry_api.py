"""The streaming API (`from dvlo import Odometry`) on real KITTI raw frames, with the small preset."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
import torch
from conftest import RAW_DATE, RAW_DRIVE

from dvlo.checkpoint import save_checkpoint
from dvlo.data.calib import write_calib
from dvlo.errors import DvloInputError
from dvlo.model import DVLO, DVLOConfig


pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.fixture(scope="module")
def frames(real_data):
    from dvlo.data.kitti_raw import KittiRawDrive

    drive = KittiRawDrive(RAW_DATE, RAW_DRIVE)
    return drive.calib, [(drive.scan(i), drive.image(i)) for i in range(3)]


@pytest.fixture(scope="module")
def small_ckpt(tmp_path_factory):
    torch.manual_seed(0)
    return save_checkpoint(tmp_path_factory.mktemp("ckpt") / "small.pt", DVLO(DVLOConfig.small()))


def is_rigid(T: np.ndarray) -> bool:
    R = T[:3, :3]
    return T.shape == (4, 4) and np.allclose(R @ R.T, np.eye(3), atol=1e-5) and np.isclose(np.linalg.det(R), 1.0) \
        and np.allclose(T[3], [0, 0, 0, 1])


def test_import_is_lazy():
    code = "import sys, dvlo; assert 'torch' not in sys.modules; from dvlo import Odometry; assert 'torch' in sys.modules"
    subprocess.run([sys.executable, "-c", code], check=True)


def test_identity_first_then_poses_and_cam0(frames, small_ckpt, tmp_path):
    from dvlo import Odometry

    calib, seq = frames
    calib_path = tmp_path / "calib.txt"
    write_calib(calib_path, calib)
    odo = Odometry.from_checkpoint(small_ckpt, calib=calib_path)
    poses = [odo.step(scan, image) for scan, image in seq]
    assert np.array_equal(poses[0], np.eye(4))
    assert all(is_rigid(T) for T in poses) and poses[0].dtype == np.float64
    assert odo.poses.shape == (3, 4, 4)
    # cam0: T_cam = Tr T_lidar Tr⁻¹ per pose, the same as chaining the converted relative motions
    cam = odo.poses_cam0
    rel = [np.linalg.inv(poses[i - 1]) @ poses[i] for i in (1, 2)]
    chained = np.eye(4)
    for T in rel:
        chained = chained @ (calib.Tr @ T @ np.linalg.inv(calib.Tr))
    assert np.allclose(cam[2], chained, atol=1e-6)
    assert np.allclose(cam[0], np.eye(4))
    odo.reset()
    assert np.array_equal(odo.step(*seq[0]), np.eye(4))


def test_round_trip_gives_identical_outputs(frames, small_ckpt):
    from dvlo import Odometry

    calib, seq = frames
    torch.manual_seed(0)
    fresh = Odometry(DVLO(DVLOConfig.small()), calib)  # same seed: the weights in small_ckpt
    loaded = Odometry.from_checkpoint(small_ckpt, calib=calib)
    a = [fresh.step(s, i) for s, i in seq]
    b = [loaded.step(s, i) for s, i in seq]
    assert all(np.array_equal(x, y) for x, y in zip(a, b))
    again = Odometry.from_checkpoint(small_ckpt, calib=calib)
    assert all(np.array_equal(x, again.step(s, i)) for x, (s, i) in zip(b, seq))  # deterministic in eval


def test_nx3_nx4_black_image_and_points_behind_camera(frames, small_ckpt):
    from dvlo import Odometry

    calib, seq = frames
    odo4 = Odometry.from_checkpoint(small_ckpt, calib=calib)
    odo3 = Odometry.from_checkpoint(small_ckpt, calib=calib)
    for scan, image in seq[:2]:
        assert np.array_equal(odo4.step(scan, image), odo3.step(scan[:, :3].astype(np.float64), image))
    black = np.zeros_like(seq[0][1])
    behind = [s[s[:, 0] < -1.0] for s, _ in seq[:2]]  # every point behind the camera: nothing is fusable
    odo = Odometry.from_checkpoint(small_ckpt, calib=calib)
    T0 = odo.step(behind[0], black)
    T1 = odo.step(behind[1], black[:100, :300])  # and an image of another size
    T2 = odo.step(seq[2][0][:5], None)  # five points, no camera
    T3 = odo.step(np.zeros((0, 4), np.float32), black)  # an empty scan
    assert np.array_equal(T0, np.eye(4)) and all(is_rigid(T) for T in (T1, T2, T3))


def test_paper_config_fresh_model(frames):
    from dvlo import Odometry

    calib, _ = frames
    odo = Odometry.from_checkpoint(None, calib=calib)
    assert odo.config == DVLOConfig.paper()


@pytest.mark.parametrize(
    "scan,image,fragment",
    [
        (np.zeros((10, 5), np.float32), None, "N×3 or N×4"),
        (np.zeros(10, np.float32), None, "N×3 or N×4"),
        (np.full((4, 3), np.nan, np.float32), None, "NaN"),
        (np.zeros((4, 3), np.float32), np.zeros((10, 10), np.uint8), "H×W×3 uint8"),
        (np.zeros((4, 3), np.float32), np.zeros((10, 10, 3), np.float32), "H×W×3 uint8"),
    ],
)
def test_bad_frames_are_refused(frames, small_ckpt, scan, image, fragment):
    from dvlo import Odometry

    odo = Odometry.from_checkpoint(small_ckpt, calib=frames[0])
    with pytest.raises(DvloInputError, match=fragment):
        odo.step(scan, image)


def test_mismatched_checkpoint_and_missing_calib_are_refused(frames, small_ckpt, tmp_path):
    from dvlo import Odometry

    with pytest.raises(DvloInputError) as e:
        Odometry.from_checkpoint(small_ckpt, calib=frames[0], config=DVLOConfig.paper())
    assert e.value.path == small_ckpt and "does not match" in e.value.problem
    with pytest.raises(DvloInputError) as e:
        Odometry.from_checkpoint(small_ckpt, calib=tmp_path / "calib.txt")
    assert e.value.path == tmp_path / "calib.txt"


def test_training_after_streaming_on_the_same_shapes(frames):
    """Validation runs the streaming API (inference mode) in the middle of training: cached neighbour tables made
    there must still work under autograd afterwards."""
    from dvlo import Odometry
    from dvlo.model import batch_frames

    calib, seq = frames
    cfg = DVLOConfig.small(grid_hw=(32, 450), image_hw=(96, 324))  # shapes no other test has cached yet
    torch.manual_seed(0)
    model = DVLO(cfg)
    odo = Odometry(model, calib)
    odo.step(*seq[0])
    odo.step(*seq[1])
    model.train()
    src = batch_frames([seq[1][0]], [seq[1][1]], calib, cfg)
    tgt = batch_frames([seq[0][0]], [seq[0][1]], calib, cfg)
    loss, _ = model.compute_loss(model(src, tgt), torch.eye(4)[None])
    loss.backward()
    assert all(p.grad is not None for p in model.parameters())


def test_a_dropped_scan_gets_the_previous_motion_and_the_next_frame_the_last_good_one(frames, small_ckpt):
    from dvlo import Odometry

    calib, ((s0, im0), (s1, im1), (s2, im2)) = frames
    ref = Odometry.from_checkpoint(small_ckpt, calib=calib)
    ref.step(s1, im1)
    T21 = ref.step(s2, im2)  # frame 2 in frame 1, registered directly

    odo = Odometry.from_checkpoint(small_ckpt, calib=calib)
    odo.step(s0, im0)
    W1 = odo.step(s1, im1)
    dropped = odo.step(np.zeros((500, 4), np.float32), im1)  # a driver's empty scan
    np.testing.assert_allclose(dropped, W1 @ W1, atol=1e-12)  # frame 1's motion once more, not a jump
    W3 = odo.step(s2, im2)
    np.testing.assert_allclose(W3, W1 @ T21, atol=1e-9)  # against frame 1, the last good one
    # Two drops in a row: each continues the trajectory's last frame-to-frame motion, here frame 3's
    M3 = np.linalg.inv(dropped) @ W3
    np.testing.assert_allclose(odo.step(np.zeros((0, 4), np.float32), im2), W3 @ M3, atol=1e-9)
    np.testing.assert_allclose(odo.step(np.zeros((0, 4), np.float32), im2), W3 @ M3 @ M3, atol=1e-9)
    assert odo.dropped_frames == [2, 4, 5]
