"""benchmarks/step_parts.py: every part of the network is timed once a call, and the parts add up to the forward."""

from __future__ import annotations

import json
import sys

from conftest import load_script


def test_parts_add_up_to_the_forward(sequence_template, tmp_path, monkeypatch, one_thread):
    step_parts = load_script("step_parts", "benchmarks")
    out = tmp_path / "parts.json"
    monkeypatch.setattr(sys, "argv", ["step_parts.py", "--data", str(sequence_template), "--sequence", "00",
                                      "--batch-size", "2", "--steps", "1", "--warmup", "0", "--json", str(out)])
    step_parts.main()
    raw = json.loads(out.read_text())
    result = raw["median_s"]
    assert set(raw["loader_median_s"]) == {"loading the pairs", "collating (padding, images, range images)"}
    assert all(v > 0 for v in raw["loader_median_s"].values())
    parts = [k for k in result if k not in ("rest of the forward", "forward", "loss and backward")]
    assert {"point branch", "image branch", "Local Fusers", "refinement (l2, l1, l0)", "range image (§1)"} <= set(parts)
    assert all(result[k] > 0 for k in parts)  # each part's hooks fired
    # the parts do not nest (no time counted twice): together they stay within the forward
    assert 0 <= result["rest of the forward"] and sum(result[k] for k in parts) <= result["forward"]
    assert result["loss and backward"] > 0
