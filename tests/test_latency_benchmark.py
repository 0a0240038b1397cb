"""benchmarks/latency.py's interleaved timing: every timed frame runs every runner once, each streaming its frames
in order, and the order of the runners rotates from frame to frame."""

from __future__ import annotations

import numpy as np
import torch

from conftest import load_script

latency = load_script("latency", "benchmarks")


class Recorder:
    """A runner that records which frame it was given and when, and reports its own number as the fusers' time."""

    def __init__(self, name: str, calls: list, fuse: float) -> None:
        self.name, self.calls, self.fuse, self.device = name, calls, fuse, torch.device("cpu")

    def step(self, scan, image) -> float:
        self.calls.append((self.name, int(scan[0, 0])))
        return self.fuse


def test_interleaved_timing_rotates_the_runners_and_keeps_each_stream_in_order():
    scans = [np.full((4, 3), i, dtype=np.float32) for i in range(5)]  # frame i is recognisable by its value
    images = [np.zeros((2, 2, 3), np.uint8)] * 5
    order = latency.replay(2 + 6, len(scans))  # 2 warm-up, 6 timed
    calls: list = []
    runners = [Recorder(name, calls, fuse) for name, fuse in (("a", 1.0), ("b", 2.0), ("c", float("nan")))]

    samples = latency.time_interleaved(runners, scans, images, order, warmup=2)

    warm, timed = calls[:6], calls[6:]
    assert warm == [(n, i) for n in "abc" for i in order[:2]]  # warm-up runner by runner
    for k in range(6):  # each timed frame: all three, the first one rotating
        frame = timed[3 * k: 3 * k + 3]
        assert [n for n, _ in frame] == ["abc"[(k + j) % 3] for j in range(3)]
        assert {i for _, i in frame} == {order[2 + k]}
    for name in "abc":
        assert [i for n, i in calls if n == name] == order  # each runner streams every frame once, in order
        s = samples[name]
        assert s.wall.shape == s.cpu.shape == s.fuse.shape == (6,)
        assert (s.wall >= 0).all() and np.isnan(s.gpu) and s.rss > 0
    np.testing.assert_array_equal(samples["b"].fuse, np.full(6, 2.0))
    assert np.isnan(samples["c"].fuse).all()


def test_dense_gflop_counts_the_products_of_one_step():
    """The floor's numerator: the matrix products and convolutions of one streaming step, which the early exit at l1
    and the LiDAR-only network reduce (their l0 refinement and image branch are not run)."""
    from dvlo.data.kitti import read_image, read_scan
    from dvlo.data.kitti_raw import KittiRawDrive
    from dvlo.model.config import PRESETS

    drive = KittiRawDrive(latency.RAW_DATE, latency.DRIVE)
    scans = [read_scan(p) for p in drive.scan_paths[:3]]
    images = [read_image(p) for p in drive.image_paths[:3]]
    cpu = torch.device("cpu")
    runners = [latency.DvloRunner("full", PRESETS["small"](), drive.calib, cpu),
               latency.DvloRunner("l1", PRESETS["small"](), drive.calib, cpu, finest_level=1),
               latency.DvloRunner("lidar", PRESETS["small"](modality="lidar-only"), drive.calib, cpu)]
    gflop = {}
    for r in runners:
        r.step(scans[0], images[0])  # the first frame has no pair: the count is of a frame that estimates a pose
        gflop[r.name] = latency.dense_gflop(r, scans[1], images[1])
    assert 0.05 < gflop["full"] < 5.0, gflop  # the small preset: a few hundred MFLOP a frame
    assert gflop["l1"] < gflop["full"] and gflop["lidar"] < gflop["full"], gflop
    assert len(runners[0].odo.poses) == 2  # the counted step is a real step of the stream
