"""The ablation variants of the paper's tables 1, 5 and 6, as changes to `DVLOConfig.small()`, and the exact
`dvlo train` commands that train each with the shipped model's data, schedule and seed.

    python -m dvlo.experiments.ablations                  # print the train commands
    python -m dvlo.experiments.ablations --write-configs  # (re)write configs/ablations/NAME.json

Each command differs from the shipped model's only in `--config` (the variant's JSON), `--out`, and its length:
three epochs (561 steps), the point at which the shipped run's validation t_rel was best. That checkpoint is the
`fused` row: training is deterministic with one thread (a fresh `fused` run logged bit-identical losses at steps
10 and 20), so a fresh three-epoch `fused` run gives the same checkpoint. The committed results are in
training/ablations/.
"""

from __future__ import annotations

import argparse
import shlex
from pathlib import Path
from typing import Any

from dvlo.model.config import DVLOConfig

# NAME -> the DVLOConfig.small() fields it changes (architecture.md §4-5; paper tables 1, 5, 6).
ABLATIONS: dict[str, dict[str, Any]] = {
    "fused": {},  # the shipped model: cluster Local Fuser + adaptive Global Fuser
    "lidar-only": {"modality": "lidar-only"},  # table 1: no image branch at all
    "lof-only": {"global_fusion": "none"},  # table 5: w/o GoF
    "gof-only": {"local_fusion": "none"},  # table 5: w/o LoF
    "attention": {"local_fusion": "attention"},  # table 6: Swin-like windowed cross-attention
    "conv": {"local_fusion": "conv"},  # table 6: EPNet-like LI-Fusion
}

# The shipped model's training run (data, split, schedule, seed); only --config and --out change per variant.
TRAIN_DATA = "data/sim"
TRAIN_ARGS = ("--train", "00-06,08-10", "--val", "07", "--batch-size", "8", "--seed", "0")
# The ablation schedule: the shipped run's first three epochs, one thread (reductions in a fixed order: exact
# reproduction) and one loader worker, as that run had.
SCHEDULE = ("--epochs", "3", "--threads", "1", "--workers", "1")
CONFIG_DIR = Path("configs/ablations")  # relative to the repository root


def ablation_config(name: str) -> DVLOConfig:
    """The variant's model config."""
    if name not in ABLATIONS:
        raise KeyError(f"unknown ablation {name!r}: one of {', '.join(ABLATIONS)}")
    return DVLOConfig.small(**ABLATIONS[name])


def write_configs(config_dir: str | Path = CONFIG_DIR) -> list[Path]:
    """configs/ablations/NAME.json for every variant (what `dvlo train --config FILE` reads), atomically."""
    from dvlo.fileio import write_text_atomic

    config_dir = Path(config_dir)
    config_dir.mkdir(parents=True, exist_ok=True)
    paths = []
    for name in ABLATIONS:
        path = config_dir / f"{name}.json"
        write_text_atomic(path, ablation_config(name).to_json() + "\n")
        paths.append(path)
    return paths


def train_commands(data: str | Path = TRAIN_DATA, runs: str | Path = "runs/ablations",
                   config_dir: str | Path = CONFIG_DIR, extra: tuple[str, ...] = SCHEDULE) -> dict[str, str]:
    """NAME -> the shell command that trains it (best checkpoint: RUNS/NAME/best.pt)."""
    out = {}
    for name in ABLATIONS:
        args = ["dvlo", "train", "--data", str(data), *TRAIN_ARGS, "--config", str(Path(config_dir) / f"{name}.json"),
                "--out", str(Path(runs) / name), *extra]
        out[name] = shlex.join(args)
    return out


def benchmark_variant_args(runs: str | Path = "runs/ablations") -> list[str]:
    """The `--variant NAME=RUNS/NAME/best.pt` arguments of `dvlo benchmark` for every trained variant."""
    return [f"--variant {name}={Path(runs) / name / 'best.pt'}" for name in ABLATIONS]


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(prog="python -m dvlo.experiments.ablations", description=__doc__.split("\n\n")[0])
    p.add_argument("--data", default=TRAIN_DATA, help="training data root (default: %(default)s)")
    p.add_argument("--runs", default="runs/ablations", help="folder of the run folders (default: %(default)s)")
    p.add_argument("--write-configs", action="store_true", help="(re)write configs/ablations/NAME.json first")
    a = p.parse_args(argv)
    if a.write_configs:
        for path in write_configs():
            print(f"# wrote {path}")
    for name, cmd in train_commands(a.data, a.runs).items():
        print(f"# {name}: {ABLATIONS[name] or 'DVLOConfig.small() unchanged (the shipped model)'}")
        print(cmd)


if __name__ == "__main__":
    main()
