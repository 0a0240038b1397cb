"""Training pairs: ground truth in the LiDAR frame and augmentation that keeps it consistent (spec §7)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from dvlo.data.pairs import AugmentConfig, OdometryPairs, PairingConfig, sample_augmentation, transform
from test_kitti_io import CALIB


class FakeSequence:
    """A sequence whose scan i is a fixed world cloud seen from LiDAR pose i: exact ground truth by design."""

    def __init__(self, n=4, seed=0):
        rng = np.random.default_rng(seed)
        self.name, self.calib = "99", CALIB
        self.world = rng.uniform(-20, 20, size=(500, 3)).astype(np.float64)
        self.lidar_poses = [np.eye(4)]
        for _ in range(n - 1):
            step = np.eye(4)
            step[:3, :3] = Rotation.from_euler("z", rng.normal(0, 0.05)).as_matrix()
            step[:3, 3] = [1.0 + rng.normal(0, 0.1), rng.normal(0, 0.05), 0.0]
            self.lidar_poses.append(self.lidar_poses[-1] @ step)
        # cam0 poses from LiDAR poses: P_i = Tr W_i Tr⁻¹ (both relative to frame 0).
        self.poses = np.stack([CALIB.Tr @ W @ CALIB.Tr_inv for W in self.lidar_poses])
        self.poses_path = "poses/99.txt"

    def __len__(self):
        return len(self.poses)

    def scan(self, i):
        local = transform(np.linalg.inv(self.lidar_poses[i]), self.world)
        return np.concatenate((local, np.zeros((len(local), 1), np.float32)), 1)

    def image(self, i):
        return np.zeros((4, 4, 3), np.uint8)


def _residual(s):
    return np.abs(transform(s.T_gt, s.xyz1) - s.xyz2).max()


def test_ground_truth_maps_frame_i_into_frame_i_minus_1():
    pairs = OdometryPairs([FakeSequence()])
    s0 = pairs[0]
    np.testing.assert_allclose(s0.T_gt, np.eye(4), atol=1e-12)  # frame 0 pairs with itself
    for k in range(1, len(pairs)):
        assert _residual(pairs[k]) < 1e-4


def test_augmentation_keeps_ground_truth_consistent_and_is_reproducible():
    pairs = OdometryPairs([FakeSequence()], augment=AugmentConfig(), seed=3)
    moved = 0
    for k in range(len(pairs)):
        s = pairs[k]
        assert _residual(s) < 1e-3
        # Exactly one frame moved, and undoing its augmentation gives the recorded points back.
        assert np.allclose(s.aug1, np.eye(4)) != np.allclose(s.aug2, np.eye(4))
        raw1 = transform(np.linalg.inv(s.aug1), s.xyz1)
        assert np.abs(raw1 - pairs.sequences[0].scan(s.index)[:, :3]).max() < 1e-4
        moved += 1
    assert moved == len(pairs)
    np.testing.assert_array_equal(pairs[2].xyz1, pairs[2].xyz1)
    pairs.epoch = 1
    a = pairs[2]
    pairs.epoch = 0
    assert not np.allclose(a.T_gt, pairs[2].T_gt)


def test_augment_probability_leaves_the_rest_of_the_pairs_untouched():
    seq = FakeSequence(n=120)
    plain = OdometryPairs([seq])
    always = OdometryPairs([seq], augment=AugmentConfig(probability=1.0), seed=3)
    half = OdometryPairs([seq], augment=AugmentConfig(probability=0.5), seed=3)
    never = OdometryPairs([seq], augment=AugmentConfig(probability=0.0), seed=3)
    flags = []
    for k in range(1, len(seq)):
        # At 1.0 no coin is drawn: the augmentation is the first draw of the sample's generator, as before the
        # option existed, so runs saved earlier resume with the same augmentations.
        a = always[k]
        first = sample_augmentation(np.random.default_rng((3, 0, k)), AugmentConfig())
        np.testing.assert_array_equal(a.aug2 if np.allclose(a.aug1, np.eye(4)) else a.aug1, first)
        np.testing.assert_array_equal(never[k].T_gt, plain[k].T_gt)
        s = half[k]
        assert _residual(s) < 1e-3
        augmented = not (np.allclose(s.aug1, np.eye(4)) and np.allclose(s.aug2, np.eye(4)))
        assert augmented or np.array_equal(s.T_gt, plain[k].T_gt)
        flags.append(augmented)
    assert 0.3 < np.mean(flags) < 0.7


def test_augmentation_ranges():
    rng = np.random.default_rng(0)
    cfg = AugmentConfig()
    Ts = np.stack([sample_augmentation(rng, cfg) for _ in range(2000)])
    eul = Rotation.from_matrix(Ts[:, :3, :3]).as_euler("XYZ")  # intrinsic XYZ = Rx·Ry·Rz
    assert np.abs(eul[:, :2]).max() <= 0.02 * np.pi / 4 + 1e-9
    assert np.abs(eul[:, 2]).max() <= 0.1 * np.pi / 4 + 1e-9
    assert np.abs(Ts[:, :3, 3]).max(0) == pytest.approx([1.0, 0.2, 0.15], abs=1e-9)  # clipping bites
    assert Ts[:, 0, 3].std() == pytest.approx(0.5, rel=0.15)


def test_wider_gaps_and_reversal_keep_ground_truth_consistent():
    seq = FakeSequence(n=40)
    plain = OdometryPairs([seq])
    wide = OdometryPairs([seq], pairing=PairingConfig(max_gap=3, reverse_probability=0.5), seed=3)
    gaps, reversed_ = set(), 0
    for k in range(1, len(seq)):
        s = wide[k]
        assert _residual(s) < 1e-4  # T_gt maps the source's points onto the target's, whichever order
        np.testing.assert_array_equal(s.xyz1, seq.scan(s.index)[:, :3])
        np.testing.assert_array_equal(s.xyz2, seq.scan(s.target_index)[:, :3])
        gaps.add(abs(s.index - s.target_index))
        reversed_ += s.index < s.target_index
        np.testing.assert_array_equal(wide[k].T_gt, s.T_gt)  # reproducible within an epoch
        p = plain[k]
        assert (p.index, p.target_index) == (k, k - 1)  # the paper's pairs by default
    assert gaps == {1, 2, 3}
    assert 0.3 < reversed_ / (len(seq) - 1) < 0.7
    with pytest.raises(ValueError):
        PairingConfig(max_gap=0)
