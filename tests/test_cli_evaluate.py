"""`dvlo evaluate` end to end: metrics.json, plots, TUM output read back by evo, and the bad-input contract."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from conftest import ODOM_POSES, assert_clean_error, assert_real_plot
from PIL import Image

from dvlo.geometry.numpy_se3 import rot_y, se3
from dvlo.metrics.report import SEQUENCE_KEYS
from dvlo.trajectory import read_kitti_poses, write_kitti_poses
from dvlo.viz import plot_trajectories


def perturbed(gt: np.ndarray, yaw: float = 1e-4, scale: float = 1.005) -> np.ndarray:
    """Re-chain GT's relative motions with a small yaw and scale error per frame, like an odometry drift."""
    rel = np.linalg.inv(gt[:-1]) @ gt[1:]  # [n-1, 4, 4]
    rel = se3(rot_y(yaw)) @ rel
    rel[:, :3, 3] *= scale
    out = [gt[0]]
    for T in rel:
        out.append(out[-1] @ T)
    return np.array(out)


@pytest.fixture(scope="module")
def real_pair(real_data, tmp_path_factory) -> tuple[Path, Path, np.ndarray]:
    d = tmp_path_factory.mktemp("real")
    gt = read_kitti_poses(ODOM_POSES / "00.txt")[:1500]
    est = perturbed(gt)
    write_kitti_poses(d / "gt00.txt", gt)
    write_kitti_poses(d / "00.txt", est)
    return d / "gt00.txt", d / "00.txt", est


def write_straight(path: Path, n: int, step: float = 1.0) -> np.ndarray:
    T = np.tile(np.eye(4), (n, 1, 1))
    T[:, 2, 3] = step * np.arange(n)
    write_kitti_poses(path, T)
    return T


def assert_nothing_written(out: Path) -> None:
    assert not out.exists() or not any(out.iterdir()), list(out.iterdir())
    assert not any(p.name.startswith(f".{out.name}.") for p in out.parent.iterdir())  # no temp folder left


def test_happy_path_metrics_png_and_evo(run_cli, real_pair, tmp_path):
    from evo.tools import file_interface

    gt_path, est_path, est = real_pair
    out = tmp_path / "eval"
    r = run_cli("evaluate", "--gt", gt_path, "--est", est_path, "--out", out, "--tum")
    assert r.code == 0, r.err
    metrics = json.loads((out / "metrics.json").read_text())
    assert set(metrics) == {"sequences", "mean", "pooled"}
    s = metrics["sequences"]["00"]  # named after the estimate's stem
    assert set(SEQUENCE_KEYS) <= set(s)
    assert s["frames"] == 1500 and s["segments"] > 500
    assert 0.1 < s["t_rel"] < 10 and 0.1 < s["r_rel"] < 10
    assert s["ate_rmse"] <= s["ate_rmse_unaligned"]
    assert metrics["mean"]["t_rel"] == s["t_rel"] == metrics["pooled"]["t_rel"]
    # The table: 2 decimals for t_rel / r_rel, 3 for ATE.
    row = next(l for l in r.out.splitlines() if l.startswith("00 "))
    assert f"{s['t_rel']:.2f}" in row and f"{s['r_rel']:.2f}" in row and f"{s['ate_rmse']:.3f}" in row
    assert_real_plot(out / "00.png", min_hw=(500, 1000))
    # evo reads our KITTI file and our TUM file and finds the same positions (and rotations, for TUM).
    kitti = file_interface.read_kitti_poses_file(str(est_path))
    np.testing.assert_allclose(kitti.positions_xyz, est[:, :3, 3], atol=1e-9)
    tum = file_interface.read_tum_trajectory_file(str(out / "00.tum.txt"))
    np.testing.assert_allclose(tum.positions_xyz, est[:, :3, 3], atol=1e-9)
    # KITTI's 6-digit rotations are orthonormal only to ~1e-7; a quaternion stores the nearest rotation.
    np.testing.assert_allclose(np.array(tum.poses_se3)[:, :3, :3], est[:, :3, :3], atol=1e-6)


def test_short_path_says_no_segments_and_never_nan(run_cli, tmp_path):
    write_straight(tmp_path / "gt.txt", 60)  # 59 m
    write_straight(tmp_path / "short.txt", 60, step=1.05)
    write_straight(tmp_path / "gt_long.txt", 300)  # 299 m
    write_straight(tmp_path / "long.txt", 300, step=1.05)
    out = tmp_path / "eval"
    r = run_cli(
        "evaluate", "--gt", tmp_path / "gt.txt", "--est", tmp_path / "short.txt",
        "--gt", tmp_path / "gt_long.txt", "--est", tmp_path / "long.txt", "--out", out,
    )  # fmt: skip
    assert r.code == 0, r.err
    text = (out / "metrics.json").read_text()
    assert "nan" not in text.lower() and "nan" not in r.out.lower() and "infinity" not in text.lower()
    metrics = json.loads(text)
    short = metrics["sequences"]["short"]
    assert short["t_rel"] is None and short["r_rel"] is None and short["segments"] == 0
    assert "no segments (path 59.0 m < 100 m)" in r.out
    assert metrics["mean"]["sequences_used"] == 1 and metrics["mean"]["sequences_total"] == 2
    assert metrics["mean"]["t_rel"] == pytest.approx(metrics["sequences"]["long"]["t_rel"])
    assert metrics["sequences"]["long"]["t_rel"] == pytest.approx(5.0, rel=0.02)
    assert_real_plot(out / "short.png")
    assert_real_plot(out / "long.png")


def test_estimates_sharing_a_stem_are_named_after_gt(run_cli, tmp_path):
    for d in ("a", "b"):
        (tmp_path / d).mkdir()
        write_straight(tmp_path / d / "est.txt", 20)
    write_straight(tmp_path / "09.txt", 20)
    write_straight(tmp_path / "10.txt", 20)
    out = tmp_path / "eval"
    r = run_cli(
        "evaluate", "--gt", tmp_path / "09.txt", "--est", tmp_path / "a" / "est.txt",
        "--gt", tmp_path / "10.txt", "--est", tmp_path / "b" / "est.txt", "--out", out,
    )  # fmt: skip
    assert r.code == 0, r.err
    assert set(json.loads((out / "metrics.json").read_text())["sequences"]) == {"09", "10"}


# ---- bad input: one clean line, exit 2, nothing written --------------------------------------------------------


def test_bad_poses_line(run_cli, tmp_path):
    gt = write_straight(tmp_path / "gt.txt", 20)
    lines = (tmp_path / "gt.txt").read_text().splitlines()
    lines[2] = " ".join(lines[2].split()[:11])
    (tmp_path / "est.txt").write_text("\n".join(lines) + "\n")
    out = tmp_path / "eval"
    r = run_cli("evaluate", "--gt", tmp_path / "gt.txt", "--est", tmp_path / "est.txt", "--out", out)
    assert_clean_error(r, str(tmp_path / "est.txt"), "line 3", "12 numbers")
    assert_nothing_written(out)
    assert len(gt) == 20


def test_length_mismatch_names_the_estimate(run_cli, tmp_path):
    write_straight(tmp_path / "gt.txt", 20)
    write_straight(tmp_path / "est.txt", 19)
    write_straight(tmp_path / "ok.txt", 20)
    out = tmp_path / "eval"
    # The good first pair must not be written either: every input is checked first.
    r = run_cli(
        "evaluate", "--gt", tmp_path / "gt.txt", "--est", tmp_path / "ok.txt",
        "--gt", tmp_path / "gt.txt", "--est", tmp_path / "est.txt", "--out", out,
    )  # fmt: skip
    assert_clean_error(r, str(tmp_path / "est.txt"), "19", "20", "same length")
    assert_nothing_written(out)


def test_missing_file(run_cli, tmp_path):
    write_straight(tmp_path / "gt.txt", 20)
    out = tmp_path / "eval"
    r = run_cli("evaluate", "--gt", tmp_path / "gt.txt", "--est", tmp_path / "nope.txt", "--out", out, "--tum")
    assert_clean_error(r, str(tmp_path / "nope.txt"), "no such file")
    assert_nothing_written(out)


def test_unequal_gt_and_est_counts(run_cli, tmp_path):
    write_straight(tmp_path / "gt.txt", 20)
    write_straight(tmp_path / "est.txt", 20)
    out = tmp_path / "eval"
    r = run_cli(
        "evaluate", "--gt", tmp_path / "gt.txt", "--gt", tmp_path / "gt.txt", "--est", tmp_path / "est.txt",
        "--out", out,
    )  # fmt: skip
    assert_clean_error(r, "2 --gt", "1 --est", "pairs")
    assert_nothing_written(out)


def test_duplicate_pair_refused(run_cli, tmp_path):
    write_straight(tmp_path / "gt.txt", 20)
    write_straight(tmp_path / "est.txt", 20)
    out = tmp_path / "eval"
    args = ["--gt", tmp_path / "gt.txt", "--est", tmp_path / "est.txt"]
    r = run_cli("evaluate", *args, *args, "--out", out)
    assert_clean_error(r, str(tmp_path / "est.txt"), "sequence name 'gt'")
    assert_nothing_written(out)


def test_plot_several_estimates(real_pair, tmp_path):
    gt = read_kitti_poses(real_pair[0])
    png = tmp_path / "cmp.png"
    plot_trajectories(png, gt, {"DVLO": real_pair[2], "KISS-ICP": perturbed(gt, yaw=-5e-5)}, title="00: two methods")
    with Image.open(png) as im:
        px = np.asarray(im.convert("RGB"))
    # Red GT, blue first estimate and green second estimate all appear.
    for rgb in ((255, 0, 0), (0, 0, 255), (0, 160, 0)):
        assert (np.abs(px.astype(int) - rgb).sum(axis=2) < 30).sum() > 200, rgb
    assert math.isfinite(px.mean())


def test_out_is_a_file(run_cli, tmp_path):
    write_straight(tmp_path / "gt.txt", 20)
    write_straight(tmp_path / "est.txt", 20)
    (tmp_path / "eval").write_text("x")
    r = run_cli("evaluate", "--gt", tmp_path / "gt.txt", "--est", tmp_path / "est.txt", "--out", tmp_path / "eval")
    assert_clean_error(r, str(tmp_path / "eval"), "not a folder")
    assert (tmp_path / "eval").read_text() == "x"


def test_existing_out_folder_keeps_other_files(run_cli, tmp_path):
    write_straight(tmp_path / "gt.txt", 20)
    write_straight(tmp_path / "est.txt", 20)
    out = tmp_path / "run"
    out.mkdir()
    (out / "config.yaml").write_text("keep me\n")
    r = run_cli("evaluate", "--gt", tmp_path / "gt.txt", "--est", tmp_path / "est.txt", "--out", out)
    assert r.code == 0, r.err
    assert (out / "config.yaml").read_text() == "keep me\n"
    assert {p.name for p in out.iterdir()} == {"config.yaml", "metrics.json", "est.png"}


def test_pose_that_is_not_a_rotation(run_cli, tmp_path):
    gt = write_straight(tmp_path / "gt.txt", 20)
    bad = gt.copy()
    bad[4, :3, :3] = 0.0  # a zeroed line: cannot be inverted
    write_kitti_poses(tmp_path / "est.txt", bad)
    out = tmp_path / "eval"
    r = run_cli("evaluate", "--gt", tmp_path / "gt.txt", "--est", tmp_path / "est.txt", "--out", out)
    assert_clean_error(r, str(tmp_path / "est.txt"), "pose 5", "not a rotation")
    assert_nothing_written(out)


def test_usage_errors_are_one_line(run_cli):
    """Click's usage errors (an unknown option, a missing or badly typed value) follow the bad-input contract too:
    one line naming the command, exit 2. Help, the version and a bare `dvlo` still print as usual."""
    assert_clean_error(run_cli("train", "--bogus"), "dvlo train: error:", "--bogus", "'dvlo train --help'")
    assert_clean_error(run_cli("odometry", "--sequence", "00"), "dvlo odometry: error:", "--data")
    assert_clean_error(run_cli("simulate", "--frames", "ten"), "dvlo simulate: error:", "--frames")
    assert_clean_error(run_cli("fly"), "dvlo: error:", "fly")
    r = run_cli("--version")
    assert r.code == 0 and r.out.startswith("dvlo ")
    r = run_cli("evaluate", "--help")
    assert r.code == 0 and "Usage: dvlo evaluate" in r.out
    r = run_cli()
    assert "Usage: dvlo" in r.out + r.err and "Traceback" not in r.err
