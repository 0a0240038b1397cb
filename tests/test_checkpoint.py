"""Checkpoints: weights + config + version; safe loading (weights_only); clean refusals naming the file."""

from __future__ import annotations

import pytest
import torch

from dvlo.checkpoint import load_checkpoint, read_checkpoint, save_checkpoint
from dvlo.errors import DvloInputError
from dvlo.model import DVLO, DVLOConfig


class Unsafe:
    """Any class: unpickling it would run import machinery that weights_only=True forbids."""


def tiny() -> DVLOConfig:
    return DVLOConfig.small(grid_hw=(32, 360), image_hw=(96, 324))


@pytest.fixture(scope="module")
def model():
    torch.manual_seed(0)
    m = DVLO(tiny())
    with torch.no_grad():  # make the BN statistics non-default, so a round trip has something to carry
        for name, buf in m.named_buffers():
            if name.endswith("running_mean"):
                buf.normal_()
    return m


def test_round_trip(tmp_path, model):
    path = save_checkpoint(tmp_path / "ckpt" / "dvlo.pt", model, extra={"epoch": 3})
    assert [p.name for p in path.parent.iterdir()] == ["dvlo.pt"]  # atomic: no temp file left behind
    loaded, extra = load_checkpoint(path)
    assert extra == {"epoch": 3}
    assert loaded.config == model.config and not loaded.training
    a, b = model.state_dict(), loaded.state_dict()
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    payload = read_checkpoint(path)
    assert payload["version"] == 1 and DVLOConfig.from_dict(payload["config"]) == tiny()


def test_config_json_round_trip():
    for cfg in (DVLOConfig.paper(), DVLOConfig.small(), tiny().replace(local_fusion="conv", fusion_box=None)):
        assert DVLOConfig.from_json(cfg.to_json()) == cfg
    with pytest.raises(ValueError):
        DVLOConfig.paper().replace(image_channels=(16, 32, 64, 64))  # must equal the point channels


def test_mismatched_config_is_refused(tmp_path, model):
    path = save_checkpoint(tmp_path / "dvlo.pt", model)
    with pytest.raises(DvloInputError) as e:
        load_checkpoint(path, expected_config=DVLOConfig.paper())
    assert e.value.path == path
    assert "does not match" in e.value.problem and "grid_hw" in e.value.problem
    assert str(path) in str(e.value)


def test_weights_that_do_not_fit_their_config_are_refused(tmp_path, model):
    path = tmp_path / "bad.pt"
    payload = read_checkpoint(save_checkpoint(path, model))
    payload["config"] = DVLOConfig.paper().to_dict()  # a config the weights were not trained with
    torch.save(payload, path)
    with pytest.raises(DvloInputError) as e:
        load_checkpoint(path)
    assert e.value.path == path and "do not fit" in e.value.problem


@pytest.mark.parametrize(
    "content,fragment",
    [
        (b"", "not a readable"),
        (b"this is not a torch file", "not a readable"),
    ],
)
def test_corrupt_files_are_refused(tmp_path, content, fragment):
    path = tmp_path / "x.pt"
    path.write_bytes(content)
    with pytest.raises(DvloInputError) as e:
        load_checkpoint(path)
    assert fragment in e.value.problem and e.value.path == path


def test_foreign_and_unsafe_files_are_refused(tmp_path):
    plain = tmp_path / "plain.pt"
    torch.save({"weights": torch.zeros(2)}, plain)
    with pytest.raises(DvloInputError, match="not a DVLO checkpoint"):
        load_checkpoint(plain)
    unsafe = tmp_path / "unsafe.pt"
    torch.save({"format": "dvlo-checkpoint", "obj": Unsafe()}, unsafe)
    with pytest.raises(DvloInputError, match="not a readable"):
        load_checkpoint(unsafe)
    with pytest.raises(DvloInputError, match="not found"):
        load_checkpoint(tmp_path / "missing.pt")
    newer = tmp_path / "newer.pt"
    torch.save({"format": "dvlo-checkpoint", "version": 99, "config": {}, "state_dict": {}}, newer)
    with pytest.raises(DvloInputError, match="version 99"):
        load_checkpoint(newer)
