"""Scene-flow training and evaluation: overfit, exact resume, augmentation consistency, the CLI and bad input."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from conftest import assert_clean_error, assert_real_plot
from test_flow_data import write_things_split
from test_flow_net import synthetic_sample

from dvlo.flow.config import FlowNetConfig
from dvlo.flow.metrics import COUNT_KEYS, METRIC_KEYS
from dvlo.flow.predictor import load_flow_checkpoint, save_flow_checkpoint
from dvlo.flow.network import SceneFlowNet
from dvlo.flow.train import (AugmentConfig, FlowOptimConfig, FlowTrainConfig, FlowTrainer, flip_sample, lr_at)


pytestmark = pytest.mark.usefixtures("one_thread")


def micro(**kw) -> FlowNetConfig:
    """Three levels instead of five: the same code, a third of the layers, so CPU tests stay short."""
    return FlowNetConfig.tiny(enc2d_channels=(8, 8, 16, 16), enc3d_channels=(8, 16, 16), level_fraction=(2, 4, 8),
                              loss_weights=(8.0, 4.0, 2.0), **kw)


def _trainer(run, steps=None, epochs=40, augment=False, resume=False, **net):
    cfg = FlowTrainConfig(data="memory", epochs=epochs, batch_size=1 if augment else 2, workers=0,
                          augment=AugmentConfig(enabled=augment), optim=FlowOptimConfig(warmup_epochs=1),
                          log_every_steps=1, val_split=None, max_steps=steps)
    data = [synthetic_sample(0), synthetic_sample(1)]
    tr = FlowTrainer(cfg, run, resume=resume, progress=False, net_cfg=micro(**net), train_set=data)
    losses = {}
    step = tr.train_step

    def record(batch):
        parts = step(batch)
        losses[tr.global_step + 1] = parts["loss"]
        return parts

    tr.train_step = record
    return tr, losses


def test_tiny_overfit_on_two_pairs(tmp_path):
    tr, losses = _trainer(tmp_path / "run", epochs=14)
    tr.fit()
    first, last = losses[1], losses[max(losses)]
    assert last < 0.5 * first, losses
    assert (tmp_path / "run/last.pt").is_file() and (tmp_path / "run/log.csv").is_file()
    assert "loss3d" in (tmp_path / "run/log.csv").read_text().splitlines()[0]


def test_resume_gives_the_same_loss_at_the_next_step(tmp_path):
    full, l_full = _trainer(tmp_path / "a", steps=3, augment=True)
    full.fit()
    part, _ = _trainer(tmp_path / "b", steps=2, augment=True)
    part.fit()
    assert json.loads((tmp_path / "b/config.json").read_text())["model"]["enc3d_channels"] == [8, 16, 16]
    again, l_again = _trainer(tmp_path / "b", steps=3, augment=True, resume=True)
    assert again.global_step == 2
    again.fit()
    assert list(l_again) == [3]
    assert l_again[3] == pytest.approx(l_full[3], rel=1e-6, abs=1e-7)
    # a different network config cannot resume this run
    with pytest.raises(Exception, match="differs"):
        _trainer(tmp_path / "b", steps=3, resume=True, fusion="camliflow")


def test_flips_keep_points_images_and_flows_consistent():
    s = synthetic_sample(3)
    f = flip_sample(s, True, True)
    K = s.K
    uv = lambda p: np.stack((K[0, 0] * p[:, 0] / p[:, 2] + K[0, 2], K[1, 1] * p[:, 1] / p[:, 2] + K[1, 2]), 1)  # noqa
    h, w = s.image_size
    np.testing.assert_allclose(uv(f.pc1), np.stack((w - 1 - uv(s.pc1)[:, 0], h - 1 - uv(s.pc1)[:, 1]), 1), atol=1e-3)
    # the moved point of the flipped sample is the flipped moved point
    np.testing.assert_allclose(uv(f.pc1 + f.flow3d)[:, 0], w - 1 - uv(s.pc1 + s.flow3d)[:, 0], atol=1e-3)
    assert np.array_equal(f.image1, s.image1[::-1, ::-1])
    np.testing.assert_allclose(f.flow2d[0, 0], -s.flow2d[-1, -1])


def test_schedule_warms_up_then_decays_to_the_floor():
    o = FlowOptimConfig()
    assert lr_at(o, 1e-3, 1.0, 600) == pytest.approx(5e-4)
    assert lr_at(o, 1e-3, 2.0, 600) == pytest.approx(1e-3)
    assert lr_at(o, 1e-3, 600.0, 600) == pytest.approx(1e-5)
    assert lr_at(o, 1e-3, 300.0, 600) < lr_at(o, 1e-3, 100.0, 600)


# ------------------------------------------------------------------------------------------------------ CLI
@pytest.fixture
def things(tmp_path):
    root = tmp_path / "ft3d"
    write_things_split(root, "val", n_frames=3, h=64, w=192, seed=1)
    write_things_split(root, "train", n_frames=3, h=64, w=192, seed=2)
    return root


def test_evaluate_checkpoint_writes_metrics(run_cli, things, tmp_path):
    torch.manual_seed(0)
    ck = save_flow_checkpoint(tmp_path / "ck.pt", SceneFlowNet(micro()))
    r = run_cli("flow", "evaluate", "--data", things, "--checkpoint", ck, "--out", tmp_path / "ev", "--no-progress")
    assert r.code == 0, r.err
    m = json.loads((tmp_path / "ev/metrics.json").read_text())
    assert set(m) == set(METRIC_KEYS + COUNT_KEYS)
    assert m["n_pairs"] == 2 and m["n_points"] == 2 * 512  # the network's own points per cloud
    assert all(m[k] is not None and np.isfinite(m[k]) for k in METRIC_KEYS)


def test_train_cli_then_resume_then_plot(run_cli, things, tmp_path):
    conf = tmp_path / "micro.json"
    conf.write_text(micro().to_json())
    run = tmp_path / "run"
    common = ("--no-progress",)
    r = run_cli("flow", "train", "--data", things, "--format", "things", "--config", conf, "--batch-size", "1",
                "--workers", "0", "--epochs", "2", "--max-steps", "1", "--out", run, *common)
    assert r.code == 0, r.err
    assert {p.name for p in run.iterdir()} >= {"config.json", "state.pt", "last.pt"}
    r = run_cli("flow", "train", "--out", run, "--resume", "--max-steps", "2", *common)
    assert r.code == 0, r.err
    assert "step 2" in r.out and (run / "best.pt").is_file()  # end of epoch 0: validated on the val split
    assert "val_epe3d" in (run / "log.csv").read_text()
    model, extra = load_flow_checkpoint(run / "best.pt")
    assert extra["val_epe3d"] is not None and model.config == micro()
    png = tmp_path / "fig.png"
    r = run_cli("flow", "plot", "--data", things, "--checkpoint", run / "best.pt", "--out", png)
    assert r.code == 0, r.err
    assert_real_plot(png)


def test_bad_checkpoints_are_clean_errors(run_cli, things, tmp_path):
    out = tmp_path / "ev"
    args = ("flow", "evaluate", "--data", things, "--out", out)
    assert_clean_error(run_cli(*args, "--checkpoint", tmp_path / "missing.pt"), "missing.pt", "checkpoint not found")
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"not a torch file")
    assert_clean_error(run_cli(*args, "--checkpoint", junk), "junk.pt", "not a readable flow checkpoint")
    foreign = tmp_path / "foreign.pt"
    torch.save({"format": "dvlo-checkpoint", "version": 1}, foreign)
    assert_clean_error(run_cli(*args, "--checkpoint", foreign), "foreign.pt", "odometry checkpoint")
    bad = tmp_path / "bad.pt"
    ck = torch.load(save_flow_checkpoint(bad, SceneFlowNet(micro())), weights_only=True)
    ck["state_dict"].pop(next(iter(ck["state_dict"])))
    torch.save(ck, bad)
    assert_clean_error(run_cli(*args, "--checkpoint", bad), "bad.pt", "weights do not fit")
    assert_clean_error(run_cli(*args, "--checkpoint", bad, "--baseline", "zero"), "not both")
    assert not out.exists()
    r = run_cli("flow", "train", "--out", tmp_path / "none", "--resume")
    assert_clean_error(r, "config.json", "nothing to resume")
    r = run_cli("flow", "plot", "--data", things, "--checkpoint", bad, "--out", tmp_path / "x.jpg")
    assert_clean_error(r, "x.jpg", ".png")
