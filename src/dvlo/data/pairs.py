"""Training pairs (i, i−1) over odometry sequences, with ground truth in the LiDAR frame and the paper's
augmentation (spec architecture.md §7).

Convention: frame i is f1 (the source), frame i−1 is f2 (the target); `T_gt` maps LiDAR points of frame i into
LiDAR frame i−1: T_gt = Tr⁻¹ (P_{i−1}⁻¹ P_i) Tr. Frame 0 pairs with itself at the identity. `PairingConfig` can
widen the pairs to (i, i−g) and swap their order; both keep the points and the images consistent.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from dvlo.data.calib import Calib
from dvlo.data.kitti import KittiOdometrySequence
from dvlo.errors import DvloInputError
from dvlo.geometry import numpy_se3 as se3


@dataclass(frozen=True)
class AugmentConfig:
    """Rigid augmentation of one randomly chosen frame of a pair (spec §7). Angles are in units of π/4."""

    enabled: bool = True
    roll_pitch_sigma: float = 0.01  # clip(N(0, σ), ±clip)·π/4
    roll_pitch_clip: float = 0.02
    yaw_sigma: float = 0.05
    yaw_clip: float = 0.1
    t_sigma: tuple[float, float, float] = (0.5, 0.1, 0.05)  # x, y, z in m
    t_clip: tuple[float, float, float] = (1.0, 0.2, 0.15)
    # Fraction of pairs augmented. The paper augments every pair (1.0). Images are not augmented, so in an augmented
    # pair the image motion contradicts the target: below 1, the rest keep a consistent image motion cue.
    probability: float = 1.0


@dataclass(frozen=True)
class PairingConfig:
    """Which frames form a pair. The paper pairs consecutive frames (gap 1, never reversed).

    Not in the paper: a gap g drawn uniformly from 1..max_gap pairs frame i with i−g, and with probability
    reverse_probability the pair is swapped (frame i−g becomes the source). Both move the points and the images
    together, so unlike the rigid augmentation the camera's motion cue still agrees with the target; they widen
    the range of motions (speeds up to max_gap times the recorded ones, driving backwards) that the network sees.
    With the paper's pairs a small training set let the network recall each kind of scene's speed instead of
    measuring the motion (benchmarks/motion_probe.py shows which a checkpoint does; MODEL_CARD.md).
    """

    max_gap: int = 1
    reverse_probability: float = 0.0

    def __post_init__(self):
        if self.max_gap < 1 or not 0.0 <= self.reverse_probability <= 1.0:
            raise ValueError(f"pairing needs max_gap >= 1 and 0 <= reverse_probability <= 1, got {self}")

    @property
    def enabled(self) -> bool:
        return self.max_gap > 1 or self.reverse_probability > 0.0


def sample_augmentation(rng: np.random.Generator, cfg: AugmentConfig) -> np.ndarray:
    """A random 4x4 rigid transform, rotation composed as R = Rx·Ry·Rz (spec §7)."""
    rp = np.clip(rng.normal(0.0, cfg.roll_pitch_sigma, 2), -cfg.roll_pitch_clip, cfg.roll_pitch_clip) * np.pi / 4
    yaw = float(np.clip(rng.normal(0.0, cfg.yaw_sigma), -cfg.yaw_clip, cfg.yaw_clip)) * np.pi / 4
    t = np.clip(rng.normal(0.0, cfg.t_sigma), -np.asarray(cfg.t_clip), cfg.t_clip)
    return se3.se3(se3.rot_x(rp[0]) @ se3.rot_y(rp[1]) @ se3.rot_z(yaw), t)


def transform(T: np.ndarray, xyz: np.ndarray) -> np.ndarray:
    return (xyz @ T[:3, :3].T + T[:3, 3]).astype(np.float32)


@dataclass
class PairSample:
    """One training / evaluation pair. Points are float32 LiDAR-frame xyz; images HxWx3 uint8."""

    xyz1: np.ndarray  # [N1, 3] frame i (f1, source), possibly augmented
    xyz2: np.ndarray  # [N2, 3] frame i−1 (f2, target), possibly augmented
    # The augmentation applied to each frame's points (identity if none). The model projects T_aug⁻¹·p into the
    # image: images are not augmented geometrically, so pixel coordinates come from the points as recorded (§7).
    aug1: np.ndarray  # [4, 4]
    aug2: np.ndarray  # [4, 4]
    image1: np.ndarray  # [H1, W1, 3]
    image2: np.ndarray  # [H2, W2, 3]
    calib: Calib  # the sequence's calibration (P2, Tr)
    T_gt: np.ndarray  # [4, 4] float64, maps f1 points into f2's frame
    sequence: str = ""
    index: int = 0  # the frame of f1: i for the paper's pairs
    target_index: int = 0  # the frame of f2: i−1 for the paper's pairs
    meta: dict = field(default_factory=dict)


class OdometryPairs:
    """Pairs (i, i−1) of one or more sequences, in a flat index. Map-style: works with torch's DataLoader."""

    def __init__(
        self,
        sequences: list[KittiOdometrySequence],
        augment: AugmentConfig | None = None,
        seed: int = 0,
        pairing: PairingConfig | None = None,
    ):
        for seq in sequences:
            if seq.poses is None:
                raise DvloInputError(seq.poses_path, getattr(seq, "missing_poses", "training needs ground-truth "
                                                                     "poses, and this file is missing"))
        self.sequences = sequences
        self.augment = augment if augment is not None and augment.enabled else None
        self.seed = seed
        self.pairing = pairing if pairing is not None and pairing.enabled else None
        self.epoch = 0  # set by the trainer so augmentation differs per epoch yet stays reproducible
        self.index = [(s, i) for s, seq in enumerate(sequences) for i in range(len(seq))]

    def __len__(self) -> int:
        return len(self.index)

    def ground_truth(self, s: int, i: int, j: int) -> np.ndarray:
        """Maps LiDAR points of frame i into LiDAR frame j of sequence s."""
        seq = self.sequences[s]
        T_cam = np.linalg.inv(seq.poses[j]) @ seq.poses[i]
        return seq.calib.cam_to_lidar(T_cam)

    def frames(self, k: int) -> tuple[int, int, int]:
        """(sequence, source frame, target frame) of sample k."""
        s, i = self.index[k]
        if self.pairing is None:
            return s, i, max(i - 1, 0)
        # Its own generator, not the augmentation's, so that the rigid augmentations stay what they were.
        rng = np.random.default_rng((self.seed, self.epoch, k, 1))
        j = max(i - int(rng.integers(1, self.pairing.max_gap + 1)), 0)
        return (s, j, i) if rng.random() < self.pairing.reverse_probability else (s, i, j)

    def __getitem__(self, k: int) -> PairSample:
        s, i, j = self.frames(k)
        seq = self.sequences[s]
        xyz1 = seq.scan(i)[:, :3]
        xyz2 = xyz1 if j == i else seq.scan(j)[:, :3]
        image1 = seq.image(i)
        image2 = image1 if j == i else seq.image(j)
        T_gt = self.ground_truth(s, i, j)
        a1, a2 = xyz1, xyz2
        aug1, aug2 = np.eye(4), np.eye(4)
        if self.augment is not None:
            # One generator per (seed, epoch, sample): the same sample gets the same augmentation on resume and
            # in every DataLoader worker layout.
            rng = np.random.default_rng((self.seed, self.epoch, k))
            # The coin is drawn only below 1, so runs at the paper's setting keep their exact augmentations.
            p = self.augment.probability
            if p >= 1.0 or rng.random() < p:
                T_aug = sample_augmentation(rng, self.augment)
                if rng.random() < 0.5:  # augment f2: its points move by T_aug, so T_gt <- T_aug · T_gt
                    a2, aug2 = transform(T_aug, xyz2), T_aug
                    T_gt = T_aug @ T_gt
                else:  # augment f1: T_gt <- T_gt · T_aug⁻¹
                    a1, aug1 = transform(T_aug, xyz1), T_aug
                    T_gt = T_gt @ np.linalg.inv(T_aug)
        return PairSample(
            xyz1=np.ascontiguousarray(a1),
            xyz2=np.ascontiguousarray(a2),
            aug1=aug1,
            aug2=aug2,
            image1=image1,
            image2=image2,
            calib=seq.calib,
            T_gt=T_gt,
            sequence=seq.name,
            index=i,
            target_index=j,
        )
