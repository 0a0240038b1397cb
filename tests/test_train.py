"""Training: exact resume, DDP on two CPU processes, and the run folder (spec architecture.md §7)."""

from __future__ import annotations

import csv
import json
import os
import subprocess
import sys

import pytest
import torch

from conftest import RAW_DATE, RAW_DRIVE, REPO, assert_clean_error


@pytest.fixture(scope="module")
def raw_root(tmp_path_factory, real_data):
    """Real KITTI frames in the odometry layout: 00 = frames 0-4, 01 = frames 1-4 (validation)."""
    from dvlo.cli import main

    root = tmp_path_factory.mktemp("rawk")
    for seq, frames in (("00", "0:5"), ("01", "1:5")):
        with pytest.raises(SystemExit) as e:
            main(["convert-raw", str(RAW_DATE), RAW_DRIVE, str(root), "--sequence", seq, "--frames", frames])
        assert e.value.code == 0
    return root


def _losses(run_dir):
    with open(run_dir / "log.csv") as f:
        return {int(r["step"]): float(r["loss"]) for r in csv.DictReader(f) if r["loss"]}


def _train(run_cli, root, out, *extra):
    r = run_cli("train", "--data", root, "--train", "00", "--val", "01", "--config", "small", "--out", out,
                "--batch-size", "2", "--workers", "0", "--log-every", "1", "--epochs", "2", *extra)
    assert r.code == 0, r.err
    return r


def test_resume_continues_exactly(raw_root, tmp_path, run_cli, one_thread):
    # One thread: reductions in one fixed order, so the comparison below is exact.
    _train(run_cli, raw_root, tmp_path / "a")
    # 5 pairs, batch 2 -> 2 steps per epoch; stop inside epoch 1 after step 3, then resume.
    _train(run_cli, raw_root, tmp_path / "b", "--max-steps", "3")
    # A run killed after logging step 4 but before saving its state: the resumed run repeats step 4, and the log
    # must keep only the repeat.
    log = tmp_path / "b" / "log.csv"
    columns = log.read_text().splitlines()[0].count(",")
    with log.open("a") as f:
        f.write("4," + ",".join(["123.0"] * columns) + "\n")
    _train(run_cli, raw_root, tmp_path / "b", "--resume", "--max-steps", "4")  # a new budget past the old one
    with log.open() as f:
        steps = [int(r["step"]) for r in csv.DictReader(f) if r["loss"]]
    assert steps == sorted(set(steps)), steps  # every training step once
    a, b = _losses(tmp_path / "a"), _losses(tmp_path / "b")
    assert sorted(a) == sorted(b) == [1, 2, 3, 4]
    assert b[4] == a[4] and b[3] == a[3], (a, b)
    assert len(set(a.values())) == 4  # the losses do change from step to step
    for name in ("config.json", "state.pt", "last.pt", "best.pt", "log.csv"):
        assert (tmp_path / "b" / name).is_file()
    assert list((tmp_path / "b" / "tb").iterdir())


def _val_steps(run_dir):
    with open(run_dir / "log.csv") as f:
        return [int(r["step"]) for r in csv.DictReader(f) if r["val_ate"]]


def test_step_limit_on_an_epochs_last_step_still_validates_it(raw_root, tmp_path, run_cli, one_thread):
    # 2 steps per epoch: --max-steps 2 ends exactly at the end of epoch 0, which must be validated (and can give
    # best.pt) before the run stops, and the resumed run must not validate it twice. It also trains on the wider
    # pairs (tests/test_pairs.py checks them), which the run folder records for the resumed run to read back.
    _train(run_cli, raw_root, tmp_path / "c", "--max-steps", "2", "--max-gap", "2", "--reverse-prob", "0.5")
    assert '"max_gap": 2' in (tmp_path / "c" / "config.json").read_text()
    assert json.loads((tmp_path / "c" / "config.json").read_text())["processes"] == 1
    assert _val_steps(tmp_path / "c") == [2]
    assert (tmp_path / "c" / "best.pt").is_file()
    # A resumed run keeps the step limit it was started with (a killed cosine run must still end where planned)
    _train(run_cli, raw_root, tmp_path / "c", "--resume")
    assert _val_steps(tmp_path / "c") == [2] and sorted(_losses(tmp_path / "c")) == [1, 2]
    _train(run_cli, raw_root, tmp_path / "c", "--resume", "--max-steps", "4")
    assert _val_steps(tmp_path / "c") == [2, 4]
    assert sorted(_losses(tmp_path / "c")) == [1, 2, 3, 4]


def _val_rows(run_dir):
    with open(run_dir / "log.csv") as f:
        return [r for r in csv.DictReader(f) if r["val_rpe_t"]]


def test_best_is_chosen_by_the_pooled_rpe_and_epochs_are_kept(raw_root, tmp_path, run_cli, one_thread):
    from dvlo.checkpoint import read_checkpoint
    from dvlo.train.state import load_state, save_state

    run = tmp_path / "s"
    _train(run_cli, raw_root, run, "--max-steps", "2", "--keep-epochs", "--epochs", "3")
    # An older run's state: best.pt chosen by ATE, with a score nothing beats. Resumed, the run must start the
    # selection again by RPE (an ATE in m and an RPE score are not comparable), and say so.
    state = load_state(run / "state.pt")
    save_state(run / "state.pt", {**state, "best_metric": "val_ate", "best_score": -1.0})
    first = read_checkpoint(run / "best.pt")["extra"]
    r = _train(run_cli, raw_root, run, "--resume", "--epochs", "3", "--max-steps", "6")
    assert "best.pt was chosen by val_ate" in r.err and "selects by rpe" in r.err
    rows = _val_rows(run)
    assert [int(x["step"]) for x in rows] == [2, 4, 6]
    scores = {int(x["step"]): float(x["val_rpe_t"]) + float(x["val_rpe_r"]) for x in rows}
    for epoch, row in enumerate(rows, 1):  # every validated epoch kept, with its validation
        extra = read_checkpoint(run / "epochs" / f"epoch-{epoch:03d}.pt")["extra"]
        assert extra["global_step"] == int(row["step"])
        assert extra["val_rpe"] == pytest.approx(scores[extra["global_step"]])
    best = read_checkpoint(run / "best.pt")["extra"]
    assert first["global_step"] == 2 and "val_rpe" in first
    assert best["global_step"] == min((4, 6), key=scores.get)
    assert best["val_rpe"] == pytest.approx(scores[best["global_step"]])


def test_selection_score():
    from dvlo.train.config import TrainConfig
    from dvlo.train.trainer import selection_score

    val = {"val_t_rel": None, "val_ate": 2.0, "val_rpe_t": 0.1, "val_rpe_r": 0.3}
    assert selection_score(val, TrainConfig(data="x"), None) == ("val_rpe", pytest.approx(0.4))
    assert selection_score(val, TrainConfig(data="x", select_m_per_deg=2.0), None)[1] == pytest.approx(0.7)
    t_rel = TrainConfig(data="x", select_by="t_rel")
    assert selection_score(val, t_rel, None) == ("val_ate", 2.0)  # every drive too short for t_rel
    assert selection_score({**val, "val_t_rel": 5.0}, t_rel, None) == ("val_t_rel", 5.0)
    assert selection_score({**val, "val_t_rel": 5.0}, t_rel, "val_ate") == ("val_ate", 2.0)  # never t_rel vs ATE


def test_a_compiled_run_validates_with_the_default_path(raw_root, tmp_path, monkeypatch, one_thread):
    import dvlo.train.trainer as trainer_module
    from dvlo.train.config import TrainConfig

    monkeypatch.setattr(trainer_module, "compile_static", lambda fn: fn)  # the flags matter here, not inductor
    seen = []

    def stream(model, seqs, device):
        seen.append({m.static_shapes for m in model.modules() if hasattr(m, "static_shapes")})
        return {"01": (seqs[0].poses, seqs[0].poses)}

    monkeypatch.setattr(trainer_module, "stream_sequences", stream)
    cfg = TrainConfig(data=str(raw_root), train=["00"], val=["01"], model="small", batch_size=2, workers=0,
                      compile=True)
    trainer = trainer_module.Trainer(cfg, tmp_path / "c", progress=False)
    statics = [m for m in trainer.model.modules() if hasattr(m, "static_shapes")]
    assert len(statics) > 5 and all(m.static_shapes for m in statics)
    trainer.validate()
    assert seen == [{False}]
    assert all(m.static_shapes for m in statics)  # training goes on with static shapes


def test_range_images_made_by_the_loader_train_the_same(raw_root, one_thread):
    """The training loader makes the range images in its workers (`PairCollate`); the loss and every gradient must
    be those of the network making them itself, bit for bit, with the paper's augmentation on."""
    from dataclasses import replace

    from dvlo.data.kitti import KittiOdometrySequence
    from dvlo.data.pairs import AugmentConfig, OdometryPairs
    from dvlo.model import DVLO
    from dvlo.model.config import DVLOConfig
    from dvlo.train.trainer import PairCollate

    cfg = DVLOConfig.small()
    pairs = OdometryPairs([KittiOdometrySequence(raw_root, "00")], AugmentConfig(), seed=3)
    batch = PairCollate(cfg)([pairs[i] for i in (1, 2, 4)])
    assert batch.source.grid is not None and batch.source.aug is not None
    bare = replace(batch, source=replace(batch.source, grid=None), target=replace(batch.target, grid=None))
    torch.manual_seed(0)
    model = DVLO(cfg).train()
    grads = []
    for b in (batch, bare):
        model.zero_grad()
        torch.manual_seed(1)  # training draws its K random neighbours from the global generator
        loss, _ = model.compute_loss(model(b.source, b.target), b.T_gt)
        loss.backward()
        grads.append([p.grad.clone() for p in model.parameters()])
        if b is batch:
            first = loss.item()
    assert loss.item() == first
    assert all(torch.equal(a, b) for a, b in zip(*grads))


def test_a_frame_cache_gives_the_same_batches_and_gradients(raw_root, tmp_path, one_thread):
    """`--frame-cache`: the batches collated from cached frames hold the same tensors, in the same layout, as those
    made from the files (first when the cache is written, then read back), and train with the same loss and
    gradients; a frame whose file changes is made again."""
    import os

    from dvlo.data.frame_cache import CachedPairs, FrameCache
    from dvlo.data.kitti import KittiOdometrySequence
    from dvlo.data.pairs import OdometryPairs, PairingConfig
    from dvlo.model import DVLO
    from dvlo.model.config import DVLOConfig
    from dvlo.train.trainer import PairCollate

    cfg = DVLOConfig.small()
    pairs = OdometryPairs([KittiOdometrySequence(raw_root, "00")], None, seed=3,
                          pairing=PairingConfig(max_gap=2, reverse_probability=0.5))
    cached = CachedPairs(pairs, FrameCache(tmp_path / "cache", cfg))
    cached.epoch = 1  # forwarded to the pairing's draws
    assert pairs.epoch == 1
    ks = (0, 2, 3, 4)
    plain = PairCollate(cfg)([pairs[k] for k in ks])
    written = PairCollate(cfg)([cached[k] for k in ks])
    files = sorted((tmp_path / "cache").rglob("*.pt"))
    assert len(files) == 5
    read = PairCollate(cfg)([cached[k] for k in ks])

    def same(a, b):
        assert torch.equal(a.T_gt, b.T_gt)
        for x, y in ((a.source, b.source), (a.target, b.target)):
            for name in ("image", "image_hw", "P2", "Tr"):
                assert torch.equal(getattr(x, name), getattr(y, name)), name
            assert x.image.stride() == y.image.stride()  # channels-last, as the image branch runs
            for name in ("xyz", "valid", "uv", "fusable"):
                assert torch.equal(getattr(x.grid, name), getattr(y.grid, name)), name

    same(plain, written)
    same(plain, read)
    torch.manual_seed(0)
    model = DVLO(cfg).train()
    grads = []
    for b in (plain, read):
        model.zero_grad()
        torch.manual_seed(1)
        loss, _ = model.compute_loss(model(b.source, b.target), b.T_gt)
        loss.backward()
        grads.append((loss.item(), [p.grad.clone() for p in model.parameters()]))
    assert grads[0][0] == grads[1][0]
    assert all(torch.equal(a, b) for a, b in zip(grads[0][1], grads[1][1]))
    # a changed scan (here only its modification time) makes its entry again; the others are read back
    seq = pairs.sequences[0]
    before = {f: f.stat().st_mtime_ns for f in files}
    os.utime(seq.scan_paths[2], ns=(1, 1))
    cached[3], cached[4]
    changed = [f for f in files if f.stat().st_mtime_ns != before[f]]
    assert [f.name for f in changed] == ["000002.pt"], changed
    # so does every frame of a sequence whose calibration changes
    os.utime(seq.dir / "calib.txt", ns=(2, 2))
    cached[0]
    _, i, j = pairs.frames(0)
    assert all(f.stat().st_mtime_ns != before[f] for f in files if f.name in (f"{i:06d}.pt", f"{j:06d}.pt"))


def test_a_frame_cache_run_trains_as_one_without(raw_root, tmp_path, run_cli, one_thread):
    _train(run_cli, raw_root, tmp_path / "a", "--no-augment", "--max-gap", "2")
    _train(run_cli, raw_root, tmp_path / "b", "--no-augment", "--max-gap", "2", "--frame-cache", tmp_path / "fc")
    assert _losses(tmp_path / "a") == _losses(tmp_path / "b")
    assert list((tmp_path / "fc").rglob("*.pt"))
    r = run_cli("train", "--data", raw_root, "--train", "00", "--val", "01", "--config", "small",
                "--out", tmp_path / "c", "--frame-cache", tmp_path / "fc")
    assert_clean_error(r, "fc", "use it with --no-augment")


def test_init_starts_from_a_checkpoints_weights(raw_root, tmp_path, run_cli, one_thread):
    from dvlo.checkpoint import read_checkpoint
    from dvlo.model import DVLO
    from dvlo.model.config import DVLOConfig

    _train(run_cli, raw_root, tmp_path / "a", "--max-steps", "2")
    # --lr 0 runs at the schedule's floor, 1e-5, and one Adam step moves each weight by at most about the learning
    # rate: the new run's parameters must be the checkpoint's to within that, while a fresh initialisation (the
    # seed-0 weights that run a started from) is two steps of 1e-3 away.
    _train(run_cli, raw_root, tmp_path / "d", "--init", tmp_path / "a" / "last.pt", "--lr", "0", "--max-steps", "1")
    a, d = (read_checkpoint(tmp_path / r / "last.pt")["state_dict"] for r in ("a", "d"))
    torch.manual_seed(0)
    fresh = dict(DVLO(DVLOConfig.small()).named_parameters())
    far = 0
    for k, w in fresh.items():
        assert (d[k] - a[k]).abs().max() <= 1.5e-5, k
        far += bool((d[k] - w.detach()).abs().max() > 1e-4)
    assert far > 0.9 * len(fresh)
    assert '"init": ' in (tmp_path / "d" / "config.json").read_text()
    # A checkpoint of another config is refused before anything is written.
    assert_clean_error(run_cli("train", "--data", raw_root, "--train", "00", "--val", "01", "--config", "paper",
                               "--init", tmp_path / "a" / "last.pt", "--batch-size", "2", "--out", tmp_path / "e"),
                       "last.pt", "does not match")
    assert not (tmp_path / "e").exists()


def test_ddp_two_cpu_processes_hold_identical_weights(raw_root, tmp_path):
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node=2", "--master_port=29533",
           str(REPO / "tests" / "ddp_worker.py"), str(raw_root), str(tmp_path)]
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    # the run folder records the processes, so that its pairs (batch × processes a step) can be counted later
    assert json.loads((tmp_path / "config.json").read_text())["processes"] == 2
    from dvlo.model import DVLO
    from dvlo.model.config import DVLOConfig

    w0 = torch.load(tmp_path / "rank0.pt", weights_only=True)
    w1 = torch.load(tmp_path / "rank1.pt", weights_only=True)
    torch.manual_seed(0)
    model = DVLO(DVLOConfig.small())
    # Parameters are all-reduced every step, so they must agree bit for bit. BatchNorm running statistics are
    # buffers: DDP broadcasts rank 0's at the start of each forward, so after the last step each rank holds the
    # statistics of its own last batch (rank 0's are the ones saved).
    names = [n for n, _ in model.named_parameters()]
    assert len(names) > 50
    changed = 0
    for k in names:
        torch.testing.assert_close(w0[k], w1[k], rtol=0, atol=0, msg=k)
        changed += not torch.equal(w0[k], model.state_dict()[k])
    assert changed > 0.9 * len(names)  # the steps really updated (nearly) every parameter


def test_bad_train_inputs(raw_root, tmp_path, run_cli):
    assert_clean_error(run_cli("train", "--data", raw_root, "--train", "00", "--val", "00", "--config", "small",
                               "--out", tmp_path / "x"), "both --train and --val")
    assert_clean_error(run_cli("train", "--data", raw_root, "--train", "00", "--val", "01", "--config",
                               tmp_path / "nope.json", "--out", tmp_path / "x"), "nope.json", "no such config")
    assert_clean_error(run_cli("train", "--data", raw_root, "--train", "00", "--out", tmp_path / "y", "--resume"),
                       "config.json", "nothing to resume")
    bad = tmp_path / "bad.json"
    for text, problem in (('{"grid_hw": [64, "wide"]}', "field grid_hw.1: Input should be a valid integer"),
                          ('{"grid_hx": [64, 900]}', "field grid_hx: Extra inputs are not permitted")):
        bad.write_text(text)  # the message names the wrong field (pydantic's own first line only counts errors)
        assert_clean_error(run_cli("train", "--data", raw_root, "--train", "00", "--val", "01", "--config", bad,
                                   "--out", tmp_path / "x"), "bad.json", problem)
    assert not (tmp_path / "x").exists()


def test_learning_rate_schedule():
    from dvlo.train.config import OptimConfig, TrainConfig
    from dvlo.train.schedule import lr_at_epoch, lr_at_step

    cfg = TrainConfig(data=".")
    assert lr_at_epoch(cfg, 0) == 1e-3 and lr_at_epoch(cfg, 12) == 1e-3
    assert lr_at_epoch(cfg, 13) == pytest.approx(7e-4)
    assert lr_at_epoch(cfg, 300) == 1e-5  # 1e-3 · 0.7^23 < 1e-5: the floor
    # the default (no warm-up) is the paper's step decay at every step, so earlier runs resume unchanged
    assert all(lr_at_step(cfg, 100 * e + 7, e, 100) == lr_at_epoch(cfg, e) for e in range(40))
    warm = TrainConfig(data=".", optim=OptimConfig(warmup_steps=10))
    assert lr_at_step(warm, 0, 0, 100) == pytest.approx(1e-6) and lr_at_step(warm, 5, 0, 100) == pytest.approx(5e-4)
    assert lr_at_step(warm, 10, 0, 100) == 1e-3 and lr_at_step(warm, 1300, 13, 100) == pytest.approx(7e-4)
    cos = TrainConfig(data=".", optim=OptimConfig(lr=5e-5, lr_min=1e-6, schedule="cosine", warmup_steps=100,
                                                  cosine_steps=1100))
    assert lr_at_step(cos, 50, 0, 956) == pytest.approx(2.5e-5)
    assert lr_at_step(cos, 100, 0, 956) == pytest.approx(5e-5)
    assert lr_at_step(cos, 600, 0, 956) == pytest.approx(1e-6 + 0.5 * 4.9e-5)  # half way down the cosine
    assert lr_at_step(cos, 1100, 1, 956) == pytest.approx(1e-6) and lr_at_step(cos, 5000, 5, 956) == pytest.approx(1e-6)
    rates = [lr_at_step(cos, k, k // 956, 956) for k in range(100, 1101, 50)]
    assert rates == sorted(rates, reverse=True) and len(set(rates)) == len(rates)
    # without cosine_steps the cosine spans the run's epochs
    assert lr_at_step(cos.model_copy(update={"optim": cos.optim.model_copy(update={"cosine_steps": None}),
                                             "epochs": 2}), 1012, 1, 506) == pytest.approx(1e-6)


def test_a_cosine_run_trains_at_the_scheduled_rates(raw_root, tmp_path, run_cli, one_thread):
    """`--lr-schedule cosine --warmup-steps`: each logged step's rate is the schedule's, the cosine's length is
    the --max-steps it was started with, and a resume with another budget keeps it."""
    import json

    _train(run_cli, raw_root, tmp_path / "c", "--lr", "1e-3", "--lr-min", "1e-4", "--lr-schedule", "cosine",
           "--warmup-steps", "2", "--max-steps", "3")
    assert json.loads((tmp_path / "c" / "config.json").read_text())["train"]["optim"]["cosine_steps"] == 3
    _train(run_cli, raw_root, tmp_path / "c", "--resume", "--max-steps", "4")
    with open(tmp_path / "c" / "log.csv") as f:
        lr = {int(r["step"]): float(r["lr"]) for r in csv.DictReader(f) if r["loss"]}
    # steps 1-2 warm up (rates 1e-6, 5e-4), step 3 is the peak, step 4 is past the cosine's end: the floor
    assert lr == pytest.approx({1: 1e-6, 2: 5e-4, 3: 1e-3, 4: 1e-4}), lr
    r = run_cli("train", "--data", raw_root, "--train", "00", "--val", "01", "--config", "small",
                "--out", tmp_path / "d", "--lr-schedule", "linear")
    assert_clean_error(r, "--lr-schedule", "must be step or cosine")


@pytest.mark.slow
def test_short_training_on_simulated_data_lowers_validation_errors(tmp_path_factory, one_thread):
    """A few hundred pairs of reduced-resolution simulated highway driving: training must beat the untrained net.

    Slow (about 3-5 minutes on 2 cores: the simulator and 180 steps); run with `make test-slow`.
    Why 12 epochs: the validation drive is just over 100 m, so its t_rel rests on one or two segments and swings
    from epoch to epoch (on the AMD host, 2026-12-17: 94, 108, 90, 31, 81, 114, 48, 96, 37, 21, 32, 29 % after
    epochs 1-12, from 102 % untrained). After 6 epochs the 0.7 threshold was a coin toss that rounding decided (on
    that host it failed at the commit that wrote it and at two later ones); from epoch 9 on every value was under
    40 %.
    The ATE falls more steadily (40 → 6.8 m), and is checked too.
    """
    import dataclasses

    from dvlo.data.pairs import AugmentConfig
    from dvlo.sim import SimConfig
    from dvlo.sim.config import CameraConfig, LidarConfig
    from dvlo.sim.pipeline import simulate
    from dvlo.train.config import TrainConfig
    from dvlo.train.trainer import Trainer

    root = tmp_path_factory.mktemp("tinysim")
    for seq, seed, frames in (("00", 11, 60), ("01", 12, 70)):  # 70 frames at highway speed: > 100 m
        cfg = SimConfig.for_preset("highway", seed=seed, frames=frames)
        cfg = dataclasses.replace(cfg, lidar=LidarConfig(azimuth_steps=900), camera=CameraConfig(width=620, height=188))
        simulate(root, [seq], cfg, progress=False)
    # No augmentation: a few dozen steps cannot learn to see through the random ±1 m / ±4.5° rigid jitter, but
    # they can learn the sequence's own motion, which is what this test asks.
    cfg = TrainConfig(data=str(root), train=["00"], val=["01"], model="small", epochs=12, batch_size=4, workers=0,
                      log_every_steps=5, augment=AugmentConfig(enabled=False))
    trainer = Trainer(cfg, tmp_path_factory.mktemp("run"), progress=False)
    before = trainer.validate()
    result = trainer.fit()
    after = trainer.validate()
    assert before["val_t_rel"] is not None and after["val_t_rel"] is not None
    assert result["global_step"] == 12 * (60 // 4)
    # The steady measures carry the check: the pooled per-frame RPE (1.99 -> 0.13 m on the Intel Xeon host,
    # 2026-12-18) and the ATE (40 -> 10.6 m). The t_rel of a drive just over 100 m rests on one or two segments: it
    # must fall, but by how much is a coin toss between hosts (0.77x there, under 0.4x on the AMD host).
    assert after["val_rpe_t"] < 0.3 * before["val_rpe_t"], (before, after)
    assert after["val_ate"] < 0.5 * before["val_ate"], (before, after)
    assert after["val_t_rel"] < before["val_t_rel"], (before, after)
