"""Evaluate a scene-flow predictor over a split: load, predict, pool the metrics, write them.

A predictor is any callable `FlowSample -> FlowPrediction` (`dvlo.flow.sample.FlowPredictor`). The zero-flow
baseline lives here. The network's predictor will plug in the same way once it exists (issue 7).
Evaluation always uses the validation sampling rule (a fixed 8192 points per cloud, seed 0), so its numbers
repeat exactly, whatever the split.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Literal

import numpy as np
from tqdm import tqdm

from dvlo.errors import DvloInputError
from dvlo.fileio import write_text_atomic
from dvlo.flow.metrics import COUNT_KEYS, METRIC_KEYS, FlowMetrics
from dvlo.flow.sample import FlowPrediction, FlowPredictor, FlowSample

DataFormat = Literal["things", "sim"]


class ZeroFlowPredictor:
    """Predicts no motion, in 2D or in 3D. Its errors are the mean ground-truth flow magnitudes, the floor any
    method must beat. On the simulator, static points move with the ego-motion, so zero is not their truth."""

    name = "zero"

    def __call__(self, sample: FlowSample) -> FlowPrediction:
        return FlowPrediction(np.zeros_like(sample.flow2d), np.zeros_like(sample.flow3d))


BASELINES: dict[str, type] = {"zero": ZeroFlowPredictor}


def open_flow_dataset(root: str | Path, fmt: DataFormat, split: str, config=None):
    """The dataset to evaluate, with the fixed validation sampling.

    - things: `split` is the folder under ROOT (train or val).
    - sim: `split` is "all" (every sequence with extras) or a comma-separated list of sequences ("00,03"; the CLI
      refuses empty names).
    """
    if fmt == "things":
        from dvlo.flow.things import FlyingThings3DSubset, ThingsConfig

        return FlyingThings3DSubset(root, split, config or ThingsConfig(), mode="val")
    if fmt == "sim":
        from dvlo.flow.sim import SimFlowConfig, SimFlowDataset

        sequences = None if split == "all" else split.split(",")
        return SimFlowDataset(root, sequences, config or SimFlowConfig(), mode="val")
    raise ValueError(f"unknown flow data format {fmt!r}")


def evaluate_flow(
    dataset, predictor: FlowPredictor, limit: int | None = None, progress: bool = True, desc: str = "flow eval"
) -> dict[str, float | int | None]:
    """Run `predictor` on the first `limit` pairs (all by default) of `dataset`; pooled metrics and counts."""
    n = len(dataset) if limit is None else min(int(limit), len(dataset))
    metrics = FlowMetrics()
    # disable=None: no bar when stderr is not a terminal, so a log keeps one line per error.
    for i in tqdm(range(n), desc=desc, unit="pair", disable=None if progress and n > 1 else True):
        sample = dataset[i]
        metrics.update_sample(sample, predictor(sample))
    return metrics.result()


def write_metrics_json(path: str | Path, result: dict) -> None:
    """metrics.json with exactly the metric and count keys, written atomically; undefined metrics are null."""
    keys = METRIC_KEYS + COUNT_KEYS
    missing = [k for k in keys if k not in result]
    if missing:
        raise ValueError(f"result lacks {missing}")
    clean = {k: (None if isinstance(result[k], float) and not math.isfinite(result[k]) else result[k]) for k in keys}
    write_text_atomic(path, json.dumps(clean, indent=2) + "\n")
