"""KITTI odometry I/O: round trips, lazy loading, `dvlo inspect`, and every bad input it must refuse cleanly."""

from __future__ import annotations

import os
import platform
import re
import subprocess
import sys

import numpy as np
import pytest

from conftest import CALIB, P2, TR, assert_clean_error
from dvlo.data.calib import Calib, format_calib, read_calib
from dvlo.data.kitti import KittiOdometrySequence
from dvlo.errors import DvloInputError, FrameError
from dvlo.trajectory import read_kitti_poses, read_tum_poses, write_kitti_poses, write_tum_poses

def test_round_trip_and_lazy_frames(sequence_root):
    seq = KittiOdometrySequence(sequence_root, "00")
    assert len(seq) == 5
    assert seq.image_size == (375, 1242)  # KITTI raw image size; any size is accepted
    f = seq[3]
    assert f.scan.dtype == np.float32 and f.scan.shape[1] == 4 and len(f.scan) > 100_000
    assert f.image.shape == (375, 1242, 3) and f.image.dtype == np.uint8
    assert f.time == pytest.approx(0.3)
    np.testing.assert_allclose(f.pose[2, 3], 3.0)
    np.testing.assert_allclose(seq.calib.Tr, TR, atol=1e-15)
    np.testing.assert_allclose(seq.calib.P2, P2, atol=1e-12)


def test_frames_load_lazily(sequence_root):
    """Opening a sequence reads no scan or image: each frame is read from disk when asked, and read again (not
    kept) when asked again. A long sequence must open at once and not fill the memory."""
    from dvlo.data.kitti import write_scan

    velodyne = sequence_root / "sequences" / "00" / "velodyne"
    (velodyne / "000004.bin").write_bytes(b"\0" * 15)  # broken before opening: opening must not notice
    seq = KittiOdometrySequence(sequence_root, "00")
    with pytest.raises(FrameError, match="not a multiple of 16"):
        seq.scan(4)
    # Replaced after opening, and after frame 3 was read once: the next reads see the files as they are now.
    first = seq.scan(3)
    new = np.arange(40, dtype=np.float32).reshape(10, 4)
    write_scan(velodyne / "000003.bin", new)
    write_scan(velodyne / "000004.bin", new[:5])
    assert len(first) > 100_000
    np.testing.assert_array_equal(seq.scan(3), new)
    np.testing.assert_array_equal(seq[4].scan, new[:5])


def test_calib_frame_conversions_round_trip():
    rng = np.random.default_rng(0)
    from scipy.spatial.transform import Rotation

    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(rng.normal(size=3) * 0.1).as_matrix()
    T[:3, 3] = rng.normal(size=3)
    np.testing.assert_allclose(CALIB.lidar_to_cam(CALIB.cam_to_lidar(T)), T, atol=1e-12)
    np.testing.assert_allclose(CALIB.Tr_inv @ CALIB.Tr, np.eye(4), atol=1e-12)


def test_single_camera_calib_projects_like_its_camera_and_round_trips(tmp_path):
    """`Calib.single_camera(K, T)`: the calib.txt of a one-camera rig, read back as written, and a LiDAR point lands
    where K·(T·p) puts it, through the same projection the network and `dvlo inspect` use."""
    import torch

    from dvlo.data.calib import write_calib
    from dvlo.geometry import project_to_image

    K = np.array([[600.0, 0, 640.5], [0, 600.0, 360.5], [0, 0, 1]])
    T = np.array([[0.0, -1, 0, 0.05], [0, 0, -1, -0.1], [1, 0, 0, -0.3]])  # LiDAR x forward -> camera z forward
    calib = Calib.single_camera(K, T)
    write_calib(tmp_path / "calib.txt", calib)
    back = read_calib(tmp_path / "calib.txt")
    for k in ("P0", "P1", "P2", "P3", "Tr"):
        np.testing.assert_allclose(getattr(back, k), getattr(calib, k), atol=1e-9)
    p = np.array([10.0, 2.0, 0.5])
    expect = K @ (T[:, :3] @ p + T[:, 3])
    uv, depth, _ = project_to_image(torch.tensor(p[None]), torch.tensor(back.P2), torch.tensor(back.Tr))
    np.testing.assert_allclose(uv[0].numpy(), expect[:2] / expect[2], atol=1e-6)
    np.testing.assert_allclose(float(depth[0]), 9.7, atol=1e-9)  # 10 m ahead, the camera 0.3 m ahead of the LiDAR
    with pytest.raises(ValueError):
        Calib.single_camera(K[:2], T)


def test_trajectory_files_round_trip(tmp_path):
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(1)
    poses = np.tile(np.eye(4), (7, 1, 1))
    poses[:, :3, :3] = Rotation.from_rotvec(rng.normal(size=(7, 3))).as_matrix()
    poses[:, :3, 3] = rng.normal(size=(7, 3)) * 100
    write_kitti_poses(tmp_path / "a.txt", poses)
    np.testing.assert_allclose(read_kitti_poses(tmp_path / "a.txt"), poses, atol=1e-9)
    write_tum_poses(tmp_path / "a.tum", poses, np.arange(7) * 0.1)
    times, back = read_tum_poses(tmp_path / "a.tum")
    np.testing.assert_allclose(times, np.arange(7) * 0.1)
    np.testing.assert_allclose(back, poses, atol=1e-9)
    assert len((tmp_path / "a.txt").read_text().splitlines()[0].split()) == 12


def test_inspect_prints_a_summary(sequence_root, run_cli):
    r = run_cli("inspect", "--data", sequence_root, "--sequence", "00")
    assert r.code == 0, r.err
    assert "frames           5" in r.out
    assert "375x1242" in r.out
    assert "path length      4.0 m" in r.out
    # The real scan fills about 73 % of the 64x1800 grid.
    fill = float(r.out.split("range-image fill")[1].split("%")[0])
    assert 65 < fill < 80 and "% of 64x1800 pixels" in r.out
    # On a model config's grid (the small preset's 32x900: every second beam and bin), and what its image_hw keeps.
    r = run_cli("inspect", "--data", sequence_root, "--sequence", "00", "--config", "small")
    assert r.code == 0, r.err
    assert "% of 32x900 pixels" in r.out and "model input      the whole image" in r.out
    assert float(r.out.split("range-image fill")[1].split("%")[0]) > fill  # fewer, larger pixels: fuller


def test_odometry_cli_writes_one_pose_per_frame_and_evaluates(sequence_root, run_cli, tmp_path, one_thread):
    """`dvlo odometry` with the shipped checkpoint, with the early exit at l1 (a speed option), and with the direct
    alignment (`--align`, and `--align-config` with other settings)."""
    import json

    images_only = tmp_path / "images-only.json"
    images_only.write_text('{"geometry_weight": 0.0}')
    trajectories = []
    for name, options in (("l0", ["--finest-level", "0"]), ("l1", ["--finest-level", "1"]), ("align", ["--align"]),
                          ("align-config", ["--align-config", images_only])):
        out = tmp_path / name
        r = run_cli("odometry", "--data", sequence_root, "--sequence", "00", "--out", out, *options)
        assert r.code == 0, r.err
        assert "note:" not in r.err  # the real 375×1242 images fit the small preset whole: no crop to report
        poses = read_kitti_poses(out / "00.txt")
        assert poses.shape == (5, 4, 4) and np.allclose(poses[0], np.eye(4))
        timing = json.loads((out / "timing.json").read_text())
        assert {"ms_per_frame_median", "ms_per_frame_p90", "device", "threads", "host_steal"} <= timing.keys()
        assert (out / "metrics.json").is_file() and (out / "00.png").is_file()  # GT exists: evaluated
        trajectories.append(poses)
    assert not np.allclose(trajectories[0], trajectories[1])  # the l1 exit really skips the l0 refinement
    assert not np.allclose(trajectories[0], trajectories[2])  # the alignment really refines the poses
    assert not np.allclose(trajectories[2], trajectories[3])  # --align-config's settings are the ones used
    for text, problem in (("{\"levelz\": 4}", "unknown field 'levelz'"), ("[4]", "a JSON object"),
                          ("{\"levels\": \"five\"}", "field levels: Input should be a valid integer"),
                          ("{\"lidar_fov_deg\": [-15, 15]}", "top > bottom"), ("{", "not JSON")):
        images_only.write_text(text)
        r = run_cli("odometry", "--data", sequence_root, "--sequence", "00", "--out", tmp_path / "bad",
                    "--align-config", images_only)
        assert r.code == 2 and str(images_only) in r.err and problem in r.err, (text, r.err)
        assert len(r.err.strip().splitlines()) == 1 and not (tmp_path / "bad").exists()
    assert_clean_error(run_cli("odometry", "--data", sequence_root, "--sequence", "00", "--out", tmp_path / "x",
                               "--finest-level", 4), "--finest-level")


def test_host_steal_from_proc_stat(tmp_path):
    """The steal share between two /proc/stat readings: stolen ticks over all ticks of the aggregate cpu line."""
    from dvlo.machine import cpu_counters, format_steal, steal_share

    def stat(user, idle, steal):  # user nice system idle iowait irq softirq steal guest guest_nice
        path = tmp_path / f"stat{user}"
        path.write_text(f"cpu  {user} 0 10 {idle} 0 0 0 {steal} 0 0\ncpu0 1 2 3 4 5 6 7 8 9 10\n")
        return cpu_counters(path)

    before, after = stat(100, 1000, 50), stat(400, 1300, 450)  # +300 user, +300 idle, +400 steal: 1000 ticks
    assert before == (50, 1160)
    assert steal_share(before, after) == pytest.approx(0.4)
    assert format_steal(steal_share(before, after)) == "40 %"
    assert cpu_counters(tmp_path / "missing") is None
    assert steal_share(None, after) is None and format_steal(None) == "-"
    assert steal_share(after, after) is None  # no time passed: no share


def test_thread_scaling_probe_restores_the_thread_count():
    """The host probe measures a real matmul rate on 1 and on N threads and leaves torch's thread count as it was."""
    import torch

    from dvlo.machine import matmul_gflops, thread_scaling

    before = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        assert 0.1 < matmul_gflops(1, n=256, repeats=2) < 1e5  # GFLOP/s of one core: finite and plausible
        assert torch.get_num_threads() == 2
        probe = thread_scaling(2)
        assert torch.get_num_threads() == 2 and probe.threads == 2 and probe.one > 0 and probe.many > 0
        line = str(probe)
        assert re.fullmatch(r"host probe: .* \d+ GFLOP/s on 1 thread and \d+ on 2 \(×\d+\.\d\d\)", line), line
        one = thread_scaling(1)
        assert str(one).endswith("GFLOP/s on 1 thread") and one.many == one.one
    finally:
        torch.set_num_threads(before)


@pytest.mark.skipif(platform.libc_ver()[0] != "glibc", reason="mallopt thresholds are glibc's")
def test_keep_freed_memory_reuses_large_blocks():
    """With freed memory kept, a 64 MB block malloc'ed again reuses its pages, where glibc's default (mmap above its
    32 MB maximum threshold, munmap on free) faults all 16384 of its 4 KiB pages in every time."""
    code = (
        "import ctypes, resource\n"
        "from dvlo.machine import keep_freed_memory\n"
        "kept = keep_freed_memory()\n"
        "libc = ctypes.CDLL('libc.so.6')\n"
        "libc.malloc.restype = ctypes.c_void_p\n"
        "libc.free.argtypes = [ctypes.c_void_p]\n"
        "def block():\n"
        "    p = libc.malloc(64 << 20); ctypes.memset(p, 1, 64 << 20); libc.free(p)\n"
        "block()\n"
        "f0 = resource.getrusage(resource.RUSAGE_SELF).ru_minflt\n"
        "for _ in range(4): block()\n"
        "print(kept, (resource.getrusage(resource.RUSAGE_SELF).ru_minflt - f0) / 4)\n"
    )
    results = {}
    for setting in ("1", "0"):  # DVLO_KEEP_FREED_MEMORY=0 turns it off
        env = {**os.environ, "DVLO_KEEP_FREED_MEMORY": setting}
        out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
        kept, faults = out.stdout.split()
        results[setting] = (kept == "True", float(faults))
    assert results["1"][0] and not results["0"][0]
    assert results["1"][1] < 100 and results["0"][1] > 16000


# --- bad input: one line naming the file and the problem, exit 2 ------------------------------------------


def _bin(root, i=2):
    return root / "sequences" / "00" / "velodyne" / f"{i:06d}.bin"


@pytest.mark.parametrize(
    "damage, fragments",
    [
        (lambda r: _bin(r).write_bytes(_bin(r).read_bytes()[:-5]), ["000002.bin", "not a multiple of 16"]),
        (lambda r: _bin(r).write_bytes(b""), ["000002.bin", "empty scan"]),
        (
            lambda r: _bin(r).write_bytes(np.array([[1, 2, np.nan, 0], [1, 1, 1, 1]], np.float32).tobytes()),
            ["000002.bin", "NaN or inf"],
        ),
        (
            lambda r: _bin(r).write_bytes(np.array([[1, 2, 3, 0], [np.inf, 1, 1, 1]], np.float32).tobytes()),
            ["000002.bin", "point 1 holds NaN or inf"],
        ),
        (
            lambda r: (r / "sequences/00/calib.txt").write_text(
                "".join(l + "\n" for l in format_calib(CALIB).splitlines() if not l.startswith("P2"))
            ),
            ["calib.txt", "missing P2"],
        ),
        (
            lambda r: (r / "sequences/00/calib.txt").write_text(format_calib(CALIB).replace("Tr:", "Tx:")),
            ["calib.txt", "missing Tr"],
        ),
        (lambda r: (r / "sequences/00/image_2/000004.png").unlink(), ["image_2/000004.png", "frame 000004's image is missing"]),
        (lambda r: (r / "sequences/00/times.txt").write_text("0\n0.1\n"), ["times.txt", "2 frames"]),
        (
            lambda r: (r / "poses/00.txt").write_text("\n".join((r / "poses/00.txt").read_text().splitlines()[:4]) + "\n"),
            ["poses/00.txt", "4 frames"],
        ),
        (
            lambda r: (r / "poses/00.txt").write_text((r / "poses/00.txt").read_text().replace("0.000000000000e+00\n", "\n", 1)),
            ["poses/00.txt", "line 1: expected 12 numbers, found 11"],
        ),
        (lambda r: (r / "sequences/00/image_2/000001.png").write_bytes(b"\x89PNG broken"), ["000001.png", "unreadable image"]),
    ],
    ids=["bin-size", "empty-scan", "nan", "inf", "no-P2", "no-Tr", "image-count", "times-count", "poses-count",
         "poses-11-numbers", "bad-png"],
)
def test_inspect_refuses_bad_input(sequence_root, run_cli, damage, fragments):
    damage(sequence_root)
    r = run_cli("inspect", "--data", sequence_root, "--sequence", "00")
    assert_clean_error(r, *fragments)


def test_bad_frame_names_the_frame(sequence_root):
    _bin(sequence_root, 3).write_bytes(b"\0" * 17)
    seq = KittiOdometrySequence(sequence_root, "00")
    with pytest.raises(FrameError, match="frame 3: size 17 bytes"):
        seq.scan(3)
    with pytest.raises(DvloInputError):
        seq[3]


def test_missing_sequence(tmp_path, run_cli):
    assert_clean_error(run_cli("inspect", "--data", tmp_path, "--sequence", "07"), "sequences/07", "not found")


def test_calib_extra_keys_and_bad_numbers(tmp_path):
    p = tmp_path / "calib.txt"
    p.write_text(format_calib(CALIB) + "Tr_imu_velo: 1 2 3\n")
    assert read_calib(p).Tr.shape == (4, 4)  # unknown keys are ignored
    p.write_text(format_calib(CALIB).replace("P3: ", "P3: 1 2 "))
    with pytest.raises(DvloInputError, match="P3 needs 12 numbers, found 14"):
        read_calib(p)
