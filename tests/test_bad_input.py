"""The bad-input corpus of what a real drive and a hurried user bring: each case is one line naming the file and
the problem, exit 2, nothing written, and no wrong pose with exit 0 (README, "Bad input")."""

from __future__ import annotations

import json
import os
import pickle
import subprocess
import sys
import time
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch

import dvlo.pipeline
from conftest import CALIB, assert_one_line_exit
from dvlo.checkpoint import load_checkpoint
from dvlo.data.calib import format_calib
from dvlo.data.dropouts import MIN_POINTS, dropped_frames
from dvlo.data.kitti import read_scan
from dvlo.errors import DvloInputError
from dvlo.fileio import remove_stale_temporaries

SEQ = Path("sequences") / "00"


def _bin(root: Path, i: int) -> Path:
    return root / SEQ / "velodyne" / f"{i:06d}.bin"


def _inspect(run_cli, root):
    return run_cli("inspect", "--data", root, "--sequence", "00")


def _odometry(run_cli, root, out, *extra):
    return run_cli("odometry", "--data", root, "--sequence", "00", "--out", out, "--method", "kiss-icp", *extra)


def _dead_pid() -> int:
    """The PID of a process that has exited (and been reaped)."""
    p = subprocess.Popen([sys.executable, "-c", "pass"])
    p.wait()
    return p.pid


# --- 2. bad data must not give a wrong pose with exit 0 --------------------------------------------------------


@pytest.mark.parametrize("kept", [0, 10], ids=["all-zero", "ten-points"])
def test_a_dropped_scan_is_flagged_and_given_the_previous_motion(sequence_root, run_cli, tmp_path, kept):
    scan = read_scan(_bin(sequence_root, 3))
    scan[kept:] = 0  # a driver writes missing returns as zeros
    _bin(sequence_root, 3).write_bytes(scan.tobytes())

    r = _inspect(run_cli, sequence_root)
    assert r.code == 0 and "1 dropped scan" in r.out and "dropped scans    1: frame 3" in r.out, r.out

    r = _odometry(run_cli, sequence_root, tmp_path / "odo")
    assert r.code == 0, r.err
    warning = [line for line in r.err.splitlines() if line.startswith("warning:")]
    assert len(warning) == 1 and "000003.bin: frame 3: a dropped scan" in warning[0], r.err
    W = np.tile(np.eye(4), (5, 1, 1))
    W[:, :3] = np.loadtxt(tmp_path / "odo" / "00.txt").reshape(-1, 3, 4)  # [5, 4, 4] cam0 poses
    motion = np.linalg.inv(W[:-1]) @ W[1:]  # [4, 4, 4]: frame i+1 in frame i
    np.testing.assert_allclose(motion[2], motion[1], atol=1e-9)  # frame 3: frame 2's motion again, not a jump
    assert json.loads((tmp_path / "odo" / "timing.json").read_text())["dropped_frames"] == [3]

    r = _odometry(run_cli, sequence_root, tmp_path / "strict", "--strict")
    assert_one_line_exit(r, 2, "000003.bin", "frame 3", "dropped scan")
    assert not (tmp_path / "strict").exists()


def test_dropout_rule_is_relative_to_the_recent_scans():
    assert dropped_frames([120_000, 118_000, 9_000, 121_000, MIN_POINTS - 1]) == [2, 4]
    assert dropped_frames([28_000, 2_000, 27_500]) == [1]  # a 16-beam scanner's drop
    assert dropped_frames([28_000, 14_000, 7_000, 3_500]) == []  # a scene thinning out frame by frame is no drop


def _as_float64(root):
    path = _bin(root, 2)
    path.write_bytes(read_scan(path).astype(np.float64).tobytes())


def _float64_values(root):
    path = _bin(root, 2)
    rng = np.random.default_rng(0)
    scan = np.hstack([rng.uniform(-50, 50, (4000, 3)), rng.uniform(0, 1, (4000, 1))])  # full float64 mantissas
    path.write_bytes(scan.tobytes())


def _zero_p2(root):
    text = format_calib(CALIB).splitlines()
    (root / SEQ / "calib.txt").write_text("".join(
        ("P2: " + " ".join(["0"] * 12) if line.startswith("P2:") else line) + "\n" for line in text))


def _singular_tr(root):
    Tr = CALIB.Tr.copy()
    Tr[2, :3] = 0  # a row of zeros: det 0
    (root / SEQ / "calib.txt").write_text(format_calib(type(CALIB)(CALIB.P0, CALIB.P1, CALIB.P2, CALIB.P3, Tr)))


def _scaled_pose(root):
    poses = np.loadtxt(root / "poses" / "00.txt").reshape(-1, 3, 4)
    poses[2, :, :3] *= 2.0  # det 8
    np.savetxt(root / "poses" / "00.txt", poses.reshape(-1, 12))


@pytest.mark.parametrize(
    "damage, fragments",
    [
        (_as_float64, ["000002.bin", "holds float64 values"]),
        (_float64_values, ["000002.bin", "holds float64 values"]),
        (_zero_p2, ["calib.txt", "P2 cannot project"]),
        (_singular_tr, ["calib.txt", "Tr's 3x3 part is not a rotation", "determinant 0"]),
        (_scaled_pose, ["poses/00.txt", "pose 3: the 3x3 part is not a rotation"]),
    ],
    ids=["float32-cast-to-float64", "float64", "P2-zero", "Tr-singular", "pose-not-rotation"],
)
def test_impossible_data_is_refused_by_every_command(sequence_root, run_cli, tmp_path, damage, fragments):
    damage(sequence_root)
    assert_one_line_exit(_inspect(run_cli, sequence_root), 2, *fragments)
    assert_one_line_exit(_odometry(run_cli, sequence_root, tmp_path / "odo"), 2, *fragments)
    assert not (tmp_path / "odo").exists()
    if damage is not _float64_values and damage is not _as_float64:  # train reads scans only when it trains
        r = run_cli("train", "--data", sequence_root, "--train", "00", "--val", "00", "--config", "small",
                    "--out", tmp_path / "run", "--workers", "0", "--max-steps", "1")
        assert_one_line_exit(r, 2, *fragments)


# --- 3. the output folder is checked before the work ---------------------------------------------------------


def _never(*args, **kwargs):
    raise AssertionError("the work started before --out was checked")


@pytest.mark.parametrize("where", ["file", "under-file", "read-only"])
@pytest.mark.parametrize("command", ["odometry", "simulate", "flow-evaluate"])
def test_out_is_checked_before_the_work(sequence_root, run_cli, tmp_path, monkeypatch, command, where):
    (tmp_path / "f").write_text("x")
    out = {"file": tmp_path / "f", "under-file": tmp_path / "f" / "out",
           "read-only": Path("/sys/dvlo-out")}[where]  # /sys refuses new files even to root
    monkeypatch.setattr(dvlo.pipeline, "run_sequence", _never)
    monkeypatch.setattr("dvlo.sim.simulate", _never)
    monkeypatch.setattr("dvlo.flow.evaluate.evaluate_flow", _never)
    args = {
        "odometry": ("odometry", "--data", sequence_root, "--sequence", "00", "--method", "kiss-icp"),
        "simulate": ("simulate", "--frames", "2"),
        "flow-evaluate": ("flow", "evaluate", "--data", sequence_root, "--format", "sim", "--baseline", "zero"),
    }[command]
    fragment = {"file": "is a file, not a folder", "under-file": "a file, not a folder",
                "read-only": "cannot write in /sys"}[where]
    assert_one_line_exit(run_cli(*args, "--out", out), 2, str(out), fragment)
    assert (tmp_path / "f").read_text() == "x"


# --- 4. bad option values ------------------------------------------------------------------------------------


@pytest.mark.parametrize("frames", ["0", "-2", "1"])
def test_odometry_frames_below_two(sequence_root, run_cli, tmp_path, frames):
    assert_one_line_exit(_odometry(run_cli, sequence_root, tmp_path / "odo", "--frames", frames), 2, "--frames")
    assert not (tmp_path / "odo").exists()


def test_a_one_frame_sequence_is_refused_before_the_run(sequence_root, run_cli, tmp_path):
    for i in range(1, 5):
        _bin(sequence_root, i).unlink()
        (sequence_root / SEQ / "image_2" / f"{i:06d}.png").unlink()
    (sequence_root / SEQ / "times.txt").write_text("0\n")
    poses = (sequence_root / "poses" / "00.txt").read_text().splitlines()
    (sequence_root / "poses" / "00.txt").write_text(poses[0] + "\n")
    assert_one_line_exit(_odometry(run_cli, sequence_root, tmp_path / "odo"), 2, "sequences/00", "at least 2")
    assert not (tmp_path / "odo").exists()


@pytest.mark.parametrize("device", ["gpu0", "mps", "cuda:99"] + ([] if torch.cuda.is_available() else ["cuda"]))
def test_bad_device(sequence_root, run_cli, tmp_path, device):
    r = run_cli("odometry", "--data", sequence_root, "--sequence", "00", "--out", tmp_path / "o", "--device", device)
    assert_one_line_exit(r, 2, "--device", device)
    r = run_cli("train", "--data", sequence_root, "--out", tmp_path / "t", "--device", device)
    assert_one_line_exit(r, 2, "--device", device)


@pytest.mark.parametrize(
    "extra, fragment",
    [
        (("--batch-size", "0"), "--batch-size"),
        (("--lr", "nan"), "--lr"),
        (("--lr", "-1e-3"), "--lr"),
        (("--max-steps", "0"), "--max-steps"),
        (("--max-steps", "-1"), "--max-steps"),
        (("--epochs", "0"), "--epochs"),
        (("--max-minutes", "nan"), "--max-minutes"),
        (("--reverse-prob", "nan"), "--reverse-prob"),
        (("--train", "00,,01"), "empty name"),
        (("--val", "00,"), "empty name"),
    ],
)
def test_train_refuses_bad_values_before_any_step(sequence_root, run_cli, tmp_path, monkeypatch, extra, fragment):
    monkeypatch.setattr("dvlo.train.trainer.Trainer.__init__", _never)
    r = run_cli("train", "--data", sequence_root, "--train", "00", "--val", "00", "--out", tmp_path / "run", *extra)
    assert_one_line_exit(r, 2, fragment)
    assert not (tmp_path / "run").exists()


@pytest.mark.parametrize("text", ["{not json", "[]", '{"model": {}}', '{"train": {"data": 3, "epochs": "x"}}'])
def test_resume_with_a_corrupt_config(run_cli, tmp_path, text):
    (tmp_path / "run").mkdir()
    (tmp_path / "run" / "config.json").write_text(text)
    assert_one_line_exit(run_cli("train", "--out", tmp_path / "run", "--resume"), 2, "config.json", "run folder")


# --- 5. a killed run's temporaries are removed by the next run ----------------------------------------------


def test_stale_temporaries_are_removed_and_live_ones_kept(tmp_path):
    dead, live = _dead_pid(), os.getpid()
    stale_file = tmp_path / f".00.{dead}.abcd_123.tmp.png"
    stale_tree = tmp_path / f".sim.{dead}.k2j4h5g6.tmp"
    live_file = tmp_path / f".00.{live}.abcd_123.tmp.png"
    user_file = tmp_path / f".notes.{dead}.tmp"  # not our pattern (no random part): never touched
    stale_file.write_bytes(b"x")
    (stale_tree / "sequences").mkdir(parents=True)
    live_file.write_bytes(b"x")
    user_file.write_bytes(b"x")
    assert sorted(remove_stale_temporaries(tmp_path)) == sorted([stale_file, stale_tree])
    assert live_file.exists() and user_file.exists() and not stale_tree.exists()


def test_a_rerun_removes_what_a_sigkilled_simulate_left(tmp_path, run_cli, monkeypatch):
    out = tmp_path / "sim"
    cmd = [sys.executable, "-m", "dvlo", "simulate", "--out", str(out), "--frames", "400", "--sequences", "00"]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        for _ in range(1200):  # until the tree under construction shows up beside --out
            left = [p for p in tmp_path.iterdir() if p.name.startswith(".sim.")]
            if left or proc.poll() is not None:
                break
            time.sleep(0.1)
        assert left, "simulate never started its temporary tree"
    finally:
        proc.kill()
        proc.wait()
    assert all(p.exists() for p in left)  # SIGKILL runs no cleanup
    monkeypatch.setattr("dvlo.sim.simulate", lambda *a, **k: [])
    assert run_cli("simulate", "--out", out, "--frames", "2").code == 0
    assert not any(p.exists() for p in left)


def test_a_rerun_of_odometry_removes_a_killed_runs_plot_temporary(sequence_root, run_cli, tmp_path):
    out = tmp_path / "odo"
    out.mkdir()
    stale = out / f".00.{_dead_pid()}.q1w2e3r4.tmp.png"  # what a SIGKILL while the plot was written leaves
    stale.write_bytes(b"partial")
    assert _odometry(run_cli, sequence_root, out).code == 0
    assert not stale.exists() and (out / "00.txt").exists()


def test_sigint_in_simulate_says_which_sequences_are_complete(tmp_path, run_cli, monkeypatch):
    import dvlo.sim.pipeline as pipeline

    done = []

    def fake(root, sequence, *args, **kwargs):
        if sequence == "01":
            raise KeyboardInterrupt
        done.append(sequence)
        return pipeline.SequenceStats(sequence, 2, 100.0, 0.1), None

    monkeypatch.setattr(pipeline, "simulate_sequence", fake)
    r = run_cli("simulate", "--out", tmp_path / "sim", "--sequences", "00,01,02", "--frames", "2")
    assert r.code == 130 and done == ["00"], (r.code, r.err)
    assert_one_line_exit(r, 130, "interrupted", "sequences 00 are complete", "01, 02 not written",
                         "--sequences 01,02")


# --- 7. smaller points ---------------------------------------------------------------------------------------


def test_a_missing_last_scan_is_named(sequence_root, run_cli):
    _bin(sequence_root, 4).unlink()
    assert_one_line_exit(_inspect(run_cli, sequence_root), 2, "velodyne/000004.bin", "frame 000004's scan is missing")


def test_an_empty_sequence_name(sequence_root, run_cli):
    r = run_cli("inspect", "--data", sequence_root, "--sequence", "")
    assert_one_line_exit(r, 2, "'' is not a sequence name")


def test_a_folder_as_checkpoint(sequence_root, run_cli, tmp_path):
    r = run_cli("odometry", "--data", sequence_root, "--sequence", "00", "--out", tmp_path / "o",
                "--checkpoint", tmp_path)
    assert_one_line_exit(r, 2, str(tmp_path), "is a folder, not a checkpoint file")


@pytest.mark.parametrize("sequences", ["00,,01", "00,", ","])
def test_simulate_refuses_empty_names(run_cli, tmp_path, sequences):
    r = run_cli("simulate", "--out", tmp_path / "sim", "--sequences", sequences)
    assert_one_line_exit(r, 2, "--sequences", "empty name")


@pytest.mark.parametrize(
    "times, fragment",
    [
        ("0\n0.1\n0.05\n0.3\n0.4\n", "timestamp 2 (0.05 s) does not follow timestamp 1"),
        ("0\n0.1\nnan\n0.3\n0.4\n", "timestamp 2 is NaN"),
        ("0\n0\n0\n0\n0\n", "timestamp 1 (0 s) does not follow"),
    ],
    ids=["backwards", "nan", "constant"],
)
def test_inspect_refuses_bad_times(sequence_root, run_cli, times, fragment):
    (sequence_root / SEQ / "times.txt").write_text(times)
    assert_one_line_exit(_inspect(run_cli, sequence_root), 2, "times.txt", fragment)


def test_a_foreign_pickle_is_refused_without_torchs_warning(tmp_path):
    path = tmp_path / "foreign.pt"
    path.write_bytes(pickle.dumps({"weights": [0.0, 1.0]}, protocol=4))  # torch.load warns of the protocol
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        with pytest.raises(DvloInputError, match="not a readable DVLO checkpoint"):
            load_checkpoint(path)
    assert not caught, [str(w.message) for w in caught]
