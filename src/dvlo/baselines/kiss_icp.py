"""KISS-ICP (Vizzo et al., RA-L 2023) as a streaming odometry with the same `.step` contract as `dvlo.Odometry`."""

from __future__ import annotations

import numpy as np

from dvlo.data.dropouts import DroppedScanGuard


class KissIcpOdometry:
    """Wraps kiss_icp.KissICP. `.step(scan, image=None)` returns the 4x4 LiDAR pose of this frame in frame 0.

    Defaults are KISS-ICP's own, except `deskew=False`: KITTI odometry scans (and the simulator's) are already
    motion-compensated, so de-skewing them again would only add error.
    """

    def __init__(self, max_range: float = 100.0, min_range: float = 0.0, deskew: bool = False, voxel_size=None):
        from kiss_icp.config import load_config
        from kiss_icp.kiss_icp import KissICP

        config = load_config(None)
        config.data.max_range = max_range
        config.data.min_range = min_range
        config.data.deskew = deskew
        if voxel_size is not None:
            config.mapping.voxel_size = voxel_size
        self._icp = KissICP(config)
        self._poses: list[np.ndarray] = []
        self._dropped = DroppedScanGuard()  # as dvlo.Odometry: a dropped scan is not registered

    @property
    def dropped_frames(self) -> list[int]:
        return self._dropped.frames

    def step(self, scan: np.ndarray, image: np.ndarray | None = None) -> np.ndarray:
        pose = self._dropped.pose_if_dropped(scan, self._poses)
        if pose is None:
            xyz = np.ascontiguousarray(np.asarray(scan)[:, :3], dtype=np.float64)
            self._icp.register_frame(xyz, np.zeros(len(xyz)))
            pose = self._icp.last_pose.copy()
        self._poses.append(pose)
        return pose.copy()
