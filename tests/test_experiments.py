"""Issue 6 infrastructure: sensor degradations, `dvlo benchmark` end to end on a tiny real sequence with freshly
initialised checkpoints and KISS-ICP, `dvlo viz clusters` (paper fig. 7) and the ablation variants."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import RAW_DATE, RAW_DRIVE, REPO, assert_clean_error, assert_real_plot

from dvlo.checkpoint import load_checkpoint, save_checkpoint
from dvlo.data.kitti import KittiOdometrySequence
from dvlo.errors import DvloInputError
from dvlo.experiments import ablations
from dvlo.experiments.degrade import (DegradedOdometry, DegradedSequence, beam_rings, parse_degradation,
                                      thin_beams)
from dvlo.model import DVLO, DVLOConfig

pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.fixture(scope="module")
def odom_root(tmp_path_factory, one_thread) -> Path:
    """The 5 real raw frames of drive 0013 as KITTI odometry sequence 13 (convert-raw)."""
    from dvlo.cli import main

    root = tmp_path_factory.mktemp("odom")
    with pytest.raises(SystemExit) as e:  # typer exits 0 on success
        main(["convert-raw", str(RAW_DATE), RAW_DRIVE, str(root), "--sequence", "13"])
    assert e.value.code in (0, None)
    return root


@pytest.fixture(scope="module")
def checkpoints(tmp_path_factory, one_thread) -> dict[str, Path]:
    """Freshly initialised small-config checkpoints: fused (cluster + adaptive), lidar-only, GoF only."""
    d = tmp_path_factory.mktemp("ckpt")
    torch.manual_seed(0)
    out = {}
    for name in ("fused", "lidar-only", "gof-only"):
        out[name] = save_checkpoint(d / f"{name}.pt", DVLO(ablations.ablation_config(name)))
    return out


# ------------------------------------------------------------------------------------------------ degradations
def test_camera_black_and_overexposed_on_their_stretch_only(odom_root):
    seq = KittiOdometrySequence(odom_root, "13")
    black = DegradedSequence(seq, parse_degradation("camera-black@1-2"))
    assert np.array_equal(black.image(0), seq.image(0)) and np.array_equal(black.image(3), seq.image(3))
    for i in (1, 2):
        assert black.image(i).shape == seq.image(i).shape and not black.image(i).any()
        assert np.array_equal(black.scan(i), seq.scan(i))  # the LiDAR is untouched
    over = DegradedSequence(seq, parse_degradation("camera-overexposed"))  # middle third of 5 frames: frame 1
    assert parse_degradation("camera-overexposed").camera_frames(5) == (1, 2)
    img, bright = seq.image(1), over.image(1)
    assert (bright == 255).mean() > 0.75 and (img == 255).mean() < 0.2  # saturated
    assert bright.min() >= 150  # washed out everywhere, even in shadow
    assert bright.dtype == np.uint8 and np.all(bright >= img)  # brighter everywhere, never wrapped around
    assert np.array_equal(over.image(0), seq.image(0))


@pytest.mark.parametrize("name,keep,lo,hi", [("lidar-32", 2, 0.38, 0.62), ("lidar-16", 4, 0.15, 0.35)])
def test_lidar_thinning_keeps_every_kth_ring(odom_root, name, keep, lo, hi):
    scan = KittiOdometrySequence(odom_root, "13").scan(0)
    rings = beam_rings(scan)
    thinned = DegradedSequence(KittiOdometrySequence(odom_root, "13"), parse_degradation(name)).scan(0)
    assert lo < len(thinned) / len(scan) < hi
    kept_rings = beam_rings(thinned)
    assert np.all(kept_rings % keep == 0)
    assert len(np.unique(kept_rings)) >= 64 // keep - 2  # nearly every kept ring has points
    assert np.array_equal(thinned, scan[rings % keep == 0])  # exactly the points of those rings, in order
    assert np.array_equal(thin_beams(scan, keep), thinned)  # deterministic


def test_degraded_odometry_wrapper_degrades_frames_it_passes_on(odom_root):
    seq = KittiOdometrySequence(odom_root, "13")

    class Recorder:
        def __init__(self):
            self.seen = []

        def step(self, scan, image=None):
            self.seen.append((scan, image))
            return np.eye(4)

    rec = Recorder()
    odo = DegradedOdometry(rec, parse_degradation("camera-black@2-3"), n=len(seq))
    for i in range(len(seq)):
        odo.step(seq.scan(i), seq.image(i))
    assert [not im.any() for _, im in rec.seen] == [False, False, True, True, False]
    rec2 = Recorder()
    odo = DegradedOdometry(rec2, parse_degradation("lidar-16"), n=len(seq))
    odo.step(seq.scan(0), seq.image(0))
    assert np.all(beam_rings(rec2.seen[0][0]) % 4 == 0) and np.array_equal(rec2.seen[0][1], seq.image(0))


@pytest.mark.parametrize("bad", ["fog", "lidar-8", "lidar-16@1-2", "camera-black@5-2", "camera-black@x"])
def test_parse_degradation_refuses_unknown(bad):
    with pytest.raises(DvloInputError):
        parse_degradation(bad)


# --------------------------------------------------------------------------------------------------- benchmark
def _rows(md: str) -> list[list[str]]:
    lines = [l for l in md.splitlines() if l.startswith("|")]
    return [[c.strip() for c in l.strip("|").split("|")] for l in lines[2:]]


def _header(md: str) -> list[str]:
    return [c.strip() for c in next(l for l in md.splitlines() if l.startswith("|")).strip("|").split("|")]


def test_benchmark_end_to_end(run_cli, odom_root, checkpoints, tmp_path):
    out = tmp_path / "bench"
    r = run_cli("benchmark", "--data", odom_root, "--sequences", "13",
                "--variant", f"fused={checkpoints['fused']}", "--variant", f"lidar-only={checkpoints['lidar-only']}",
                "--variant", f"nolof={checkpoints['gof-only']}", "--variant", "kiss-icp",
                "--degrade", "none,lidar-16", "--out", out, "--no-progress", "--threads", "1")
    assert r.code == 0, r.err
    names = ["fused", "lidar-only", "nolof", "kiss-icp"]
    t1 = (out / "table1.md").read_text()
    assert [row[0] for row in _rows(t1)] == names
    assert _header(t1)[2:5] == ["13 t_rel [%]", "13 r_rel [°/100m]", "13 ATE [m]"]
    # Rows are labelled by the checkpoint's config, not by the name the user gave.
    assert [row[1] for row in _rows(t1)] == ["DVLO fused, LoF cluster, GoF adaptive", "DVLO LiDAR-only",
                                             "DVLO fused, LoF none, GoF adaptive", "KISS-ICP (LiDAR, classical)"]
    # 5 frames (~5 m): no KITTI segment, so t_rel / r_rel say "-" and ATE is a number.
    for row in _rows(t1):
        assert row[2] == "-" and float(row[4]) >= 0.0
    t5 = _rows((out / "table5.md").read_text())
    assert [(row[0], row[1], row[2]) for row in t5] == [("fused", "✓ (cluster)", "✓ (adaptive)"),
                                                       ("nolof", "✗", "✓ (adaptive)")]
    t6 = (out / "table6.md").read_text()
    assert [row[0] for row in _rows(t6)] == ["fused"] and "ms/frame (median)" in _header(t6)
    assert float(_rows(t6)[0][-1]) > 0
    deg = (out / "degradation.md").read_text()
    assert _header(deg)[2:] == ["none t_rel [%]", "none ATE [m]", "lidar-16 t_rel [%]", "lidar-16 ATE [m]"]
    assert [row[0] for row in _rows(deg)] == names
    rt = (out / "runtime.md").read_text()
    assert [row[0] for row in _rows(rt)] == names and "thread(s)" in rt and all(float(row[3]) > 0 for row in _rows(rt))
    tables = (out / "tables.md").read_text()
    assert not re.search(r"\bnan\b", tables, re.IGNORECASE) and "Table 1" in r.out
    res = json.loads((out / "results.json").read_text())
    assert set(res["results"]) == {"none", "lidar-16"} and res["machine"]["torch_threads"] == 1
    assert res["variants"][1]["config"]["modality"] == "lidar-only"
    # The table's number is the KITTI evaluation of the poses file written beside it.
    from dvlo.metrics.report import evaluate_sequence
    from dvlo.trajectory import read_kitti_poses

    gt = KittiOdometrySequence(odom_root, "13").poses
    for deg_name, row in (("none", _rows(t1)[3]),):
        est = read_kitti_poses(out / "poses" / deg_name / "kiss-icp" / "13.txt")
        assert float(row[4]) == pytest.approx(evaluate_sequence(gt, est).ate_rmse, abs=1e-3)
    # KISS-ICP with 16 beams is a different run from the full scan.
    a = read_kitti_poses(out / "poses" / "none" / "kiss-icp" / "13.txt")
    b = read_kitti_poses(out / "poses" / "lidar-16" / "kiss-icp" / "13.txt")
    assert not np.allclose(a, b)
    for png in ("trajectories/none_13.png", "trajectories_3d/lidar-16_13.png", "errors_by_length_none.png"):
        assert_real_plot(out / png)


def test_benchmark_bad_input(run_cli, odom_root, checkpoints, tmp_path):
    missing = tmp_path / "missing.pt"
    r = run_cli("benchmark", "--data", odom_root, "--sequences", "13", "--variant", f"x={missing}",
                "--out", tmp_path / "o")
    assert_clean_error(r, "missing.pt", "checkpoint not found")
    r = run_cli("benchmark", "--data", odom_root, "--sequences", "13", "--variant", "kiss-icp",
                "--degrade", "none,fog", "--out", tmp_path / "o")
    assert_clean_error(r, "unknown degradation 'fog'")
    not_ckpt = tmp_path / "poses.pt"
    not_ckpt.write_text("1 0 0 0\n")
    r = run_cli("benchmark", "--data", odom_root, "--sequences", "13", "--variant", f"x={not_ckpt}",
                "--out", tmp_path / "o")
    assert_clean_error(r, "poses.pt", "not a readable DVLO checkpoint")
    r = run_cli("benchmark", "--data", odom_root, "--sequences", "99", "--variant", "kiss-icp", "--out", tmp_path / "o")
    assert_clean_error(r, "99", "sequence folder not found")
    import shutil

    no_gt = tmp_path / "no_gt"
    shutil.copytree(odom_root / "sequences", no_gt / "sequences")
    r = run_cli("benchmark", "--data", no_gt, "--sequences", "13", "--variant", "kiss-icp", "--out", tmp_path / "o")
    assert_clean_error(r, "13.txt", "no ground-truth poses")
    assert not (tmp_path / "o").exists()  # nothing half-written


# ------------------------------------------------------------------------------------------- viz clusters
def test_viz_clusters_draws_the_fusers_own_assignment(run_cli, odom_root, checkpoints, tmp_path):
    from PIL import Image

    from dvlo.model.inputs import batch_frames
    from dvlo.viz.clusters import cluster_assignment

    png = tmp_path / "fig7.png"
    r = run_cli("viz", "clusters", "--data", odom_root, "--sequence", "13", "--frame", "2",
                "--checkpoint", checkpoints["fused"], "--level", "0", "--out", png)
    assert r.code == 0, r.err
    im = np.asarray(Image.open(png).convert("RGB"))
    assert im.shape[1] > 1000 and im.std() > 10

    seq = KittiOdometrySequence(odom_root, "13")
    model, _ = load_checkpoint(checkpoints["fused"])
    for level in (0, 1):
        view = cluster_assignment(model, seq.scan(2), seq.image(2), seq.calib, level)
        # What the Local Fuser really receives in the forward pass, captured with a hook, then its own assign().
        captured = {}
        hook = model.local_fusers[level].register_forward_hook(lambda m, args, out: captured.update(args=args))
        with torch.inference_mode():
            model.encode(batch_frames([seq.scan(2)], [seq.image(2)], seq.calib, model.config))
        hook.remove()
        expected = model.local_fusers[level].assign(*captured["args"])[0].numpy()
        assert np.array_equal(view.assignment, expected)
        # The small config halves the 375×1242 frame and sees all of it (the resize fits inside its 192×648).
        assert view.image.shape[:2] == view.resized_hw == (188, 621)
        assert (view.assignment >= 0).any() or level > 0
        assert set(np.unique(view.assignment[view.assignment >= 0])) <= set(
            view.centres_flat.tolist())
        # The drawn map is the level's map upsampled by nearest neighbour over the padded image.
        hp, wp = model.config.image_hw
        hi, wi = expected.shape
        ys, xs = np.meshgrid(np.arange(0, view.pixel_assignment.shape[0], 7),
                             np.arange(0, view.pixel_assignment.shape[1], 11), indexing="ij")
        assert np.array_equal(view.pixel_assignment[ys, xs], expected[ys * hi // hp, xs * wi // wp])
        assert len(view.highlighted) <= 8 and set(view.highlighted) <= set(view.centres_flat.tolist())
        assert len(view.highlighted) >= 1 or level > 0


def test_viz_clusters_bad_input(run_cli, odom_root, checkpoints, tmp_path):
    r = run_cli("viz", "clusters", "--data", odom_root, "--sequence", "13", "--checkpoint",
                checkpoints["lidar-only"], "--out", tmp_path / "a.png")
    assert_clean_error(r, "no clustering Local Fuser")
    r = run_cli("viz", "clusters", "--data", odom_root, "--sequence", "13", "--frame", "9", "--checkpoint",
                checkpoints["fused"], "--out", tmp_path / "a.png")
    assert_clean_error(r, "--frame 9 is out of range")
    assert not (tmp_path / "a.png").exists()


def test_viz_training_draws_runs_end_to_end(run_cli, tmp_path):
    from dvlo.train.trainer import LOG_FIELDS

    for name, steps in (("a", range(10, 110, 10)), ("b", range(10, 60, 10))):
        run = tmp_path / name
        run.mkdir()
        lines = [",".join(["step", *LOG_FIELDS])]
        for s in steps:
            row = {f: "" for f in LOG_FIELDS} | {f"l{l}_{k}": str(1.0 / s) for l in range(4) for k in "tq"}
            if s % 50 == 0:
                row |= {"val_t_rel": str(100.0 - s / 2), "val_r_rel": "40"}
            lines.append(",".join([str(s), *(row[f] for f in LOG_FIELDS)]))
        (run / "log.csv").write_text("\n".join(lines) + "\n")
    r = run_cli("viz", "training", tmp_path / "a", tmp_path / "b", "--out", tmp_path / "curve.png")
    assert r.code == 0, r.err
    assert_real_plot(tmp_path / "curve.png")
    assert_clean_error(run_cli("viz", "training", tmp_path / "c", "--out", tmp_path / "x.png"), "log.csv",
                       "no training log")
    assert not (tmp_path / "x.png").exists()
    # --curves needs each run's config.json, and one --processes per run when given
    assert_clean_error(run_cli("viz", "training", tmp_path / "a", "--curves", "--out", tmp_path / "x.png"), "a",
                       "config.json")
    for name in ("a", "b"):
        (tmp_path / name / "config.json").write_text('{"train": {"batch_size": 8}}')
    assert_clean_error(run_cli("viz", "training", tmp_path / "a", tmp_path / "b", "--curves", "--processes", "2",
                               "--out", tmp_path / "x.png"), "b", "1 --processes for 2 run folders")
    assert not (tmp_path / "x.png").exists()
    r = run_cli("viz", "training", tmp_path / "a", tmp_path / "b", "--curves", "--processes", "1", "--processes", "2",
                "--out", tmp_path / "curves.png")
    assert r.code == 0, r.err
    assert_real_plot(tmp_path / "curves.png")


# --------------------------------------------------------------------------------------------------- ablations
def test_ablation_configs_on_disk_match_and_commands_share_the_schedule():
    want = {"fused": ("fused", "cluster", "adaptive"), "lidar-only": ("lidar-only", "cluster", "adaptive"),
            "lof-only": ("fused", "cluster", "none"), "gof-only": ("fused", "none", "adaptive"),
            "attention": ("fused", "attention", "adaptive"), "conv": ("fused", "conv", "adaptive")}
    assert set(ablations.ABLATIONS) == set(want)
    for name, (modality, local, glob) in want.items():
        cfg = ablations.ablation_config(name)
        assert (cfg.modality, cfg.local_fusion, cfg.global_fusion) == (modality, local, glob)
        on_disk = DVLOConfig.from_json((REPO / "configs" / "ablations" / f"{name}.json").read_text())
        assert on_disk == cfg  # configs/ablations is in sync with the code
    assert ablations.ablation_config("fused") == DVLOConfig.small()
    cmds = ablations.train_commands()
    for name, cmd in cmds.items():
        assert cmd.startswith("dvlo train --data data/sim --train 00-06,08-10 --val 07 --batch-size 8 --seed 0")
        assert f"--config configs/ablations/{name}.json --out runs/ablations/{name}" in cmd
        assert cmd.endswith("--epochs 3 --threads 1 --workers 1")  # the schedule of training/ablations/
