"""`dvlo flow ...`: scene flow on the FlyingThings3D subset and on the simulator's extras (spec scene-flow.md).

- `dvlo flow evaluate` scores a baseline predictor or a trained network checkpoint;
- `dvlo flow train` trains the camera-LiDAR network (CamLiFlow's PWC form with DVLO's fusion);
- `dvlo flow plot` draws one pair's prediction beside its ground truth.
"""

from __future__ import annotations

from enum import Enum
from pathlib import Path

import typer

from dvlo.cli.app import app
from dvlo.cli.options import check_device, split_names, writable_dir
from dvlo.errors import DvloInputError

flow_app = typer.Typer(no_args_is_help=True, add_completion=False, rich_markup_mode=None)
app.add_typer(
    flow_app,
    name="flow",
    help="Scene flow (camera + LiDAR) on the FlyingThings3D subset or the simulator's flow extras.",
)


class FlowFormat(str, Enum):
    things = "things"  # FlyingThings3D subset: ROOT/{train,val}/image_clean/left/...
    sim = "sim"  # `dvlo simulate --with-flow` output: ROOT/sequences/XX + ROOT/extras/XX


class Baseline(str, Enum):
    zero = "zero"  # predicts no motion


_EPILOG = """\b
Examples:
  dvlo flow evaluate --data data/flyingthings3d_subset --format things --split val --baseline zero --out runs/ft3d-zero
  dvlo flow evaluate --data data/sim --format sim --split all --baseline zero --out runs/sim-zero
  dvlo flow evaluate --data data/sim --format sim --split 01 --checkpoint runs/flow-small/best.pt --out runs/eval

\b
Layouts:
  things: ROOT/SPLIT/image_clean/left/NNNNNNN.png, disparity/left/NNNNNNN.pfm,
          disparity_change/left/into_future/NNNNNNN.pfm, flow/left/into_future/NNNNNNN.flo (or .pfm),
          flow_occlusions/left/into_future/NNNNNNN.png; one pair per forward-flow file.
  sim:    ROOT/sequences/XX/{velodyne,image_2,calib.txt} and ROOT/extras/XX/{depth_2,flow_2,flow_occ_2,
          scene_flow,moving}/NNNNNN.*; pairs i -> i+1.
"""


@flow_app.command("evaluate", epilog=_EPILOG)
def evaluate_cmd(
    data: Path = typer.Option(..., "--data", help="Dataset root."),
    fmt: FlowFormat = typer.Option(FlowFormat.things, "--format", help="Dataset layout."),
    split: str = typer.Option(
        None, "--split", help="things: the split folder, train or val (default val). sim: 'all' (default) or "
        "sequences like 00,03."
    ),
    baseline: Baseline = typer.Option(None, "--baseline", help="Evaluate a baseline predictor."),
    checkpoint: Path = typer.Option(None, "--checkpoint", help="Evaluate a trained flow network (last.pt, best.pt)."),
    out: Path = typer.Option(..., "--out", help="Folder for metrics.json."),
    limit: int = typer.Option(None, "--limit", min=1, help="Evaluate only the first N pairs."),
    progress: bool = typer.Option(True, "--progress/--no-progress", help="Show a progress bar."),
    device: str = typer.Option("cpu", "--device", callback=check_device, help="cpu or cuda (network only)."),
) -> None:
    """Score a predictor on a split: EPE2D, ACC1px, EPE3D (all and non-occluded), ACC.05, pooled over all pairs.

    Points are a fixed draw per cloud (seed 0), so the numbers repeat exactly: 8192 for a baseline, the network's
    own n_points for a checkpoint. Writes OUT/metrics.json.
    """
    from dvlo.flow.evaluate import BASELINES, evaluate_flow, open_flow_dataset, write_metrics_json
    from dvlo.flow.metrics import format_metrics

    if baseline is not None and checkpoint is not None:
        raise DvloInputError(checkpoint, "give either --baseline or --checkpoint, not both")
    if baseline is None and checkpoint is None:
        raise DvloInputError(None, "nothing to evaluate: give --baseline zero or --checkpoint CK")
    split = split or ("val" if fmt is FlowFormat.things else "all")
    split_names(split, "--split")
    writable_dir(out)
    if checkpoint is not None:
        predictor, net_cfg = _network_predictor(checkpoint, device)
        dataset = open_flow_dataset(data, fmt.value, split, _data_config(fmt, net_cfg.n_points))
        what = f"network {checkpoint}"
    else:
        predictor = BASELINES[baseline.value]()
        dataset = open_flow_dataset(data, fmt.value, split)
        what = f"{predictor.name} baseline"
    result = evaluate_flow(dataset, predictor, limit=limit, progress=progress, desc=f"flow eval {fmt.value}/{split}")
    typer.echo(format_metrics(result, f"{what} on {data} ({fmt.value}, split {split})"))
    write_metrics_json(out / "metrics.json", result)
    typer.echo(f"wrote {out / 'metrics.json'}")


def _network_predictor(checkpoint: Path, device: str):
    from dvlo.flow.predictor import load_predictor

    return load_predictor(checkpoint, device)


def _data_config(fmt: FlowFormat, n_points: int):
    """The dataset's config with the network's points per cloud (a small network trains and runs on fewer)."""
    from dvlo.flow.sample import SamplingConfig

    sampling = SamplingConfig(n_points=n_points)
    if fmt is FlowFormat.things:
        from dvlo.flow.things import ThingsConfig

        return ThingsConfig(sampling=sampling)
    from dvlo.flow.sim import SimFlowConfig

    return SimFlowConfig(sampling=sampling)


_TRAIN_EPILOG = """\b
Examples:
  dvlo flow train --data data/flyingthings3d_subset --format things --config paper --batch-size 8 --out runs/flow
  dvlo flow train --data data/sim --format sim --train 00 --val 01 --config small --batch-size 2 \\
      --max-minutes 5 --out runs/flow-small
  dvlo flow train --out runs/flow-small --resume
"""


@flow_app.command("train", epilog=_TRAIN_EPILOG)
def train_cmd(
    data: Path = typer.Option(None, "--data", help="Dataset root (not needed with --resume)."),
    fmt: FlowFormat = typer.Option(FlowFormat.things, "--format", help="Dataset layout."),
    train: str = typer.Option(None, "--train", help="things: split folder (train). sim: sequences, e.g. 00,02, "
                              "or all."),
    val: str = typer.Option(None, "--val", help="Validation split, for choosing best.pt (things: val; sim: "
                            "sequences). 'none' to skip."),
    config: str = typer.Option("paper", "--config", help="paper, small, or a JSON file of network config fields."),
    fusion: str = typer.Option(None, "--fusion", help="Override the config: dvlo or camliflow."),
    detach: bool = typer.Option(None, "--detach/--no-detach", help="Override the config: detach the 2D features "
                                "that enter the Local Fuser."),
    out: Path = typer.Option(..., "--out", help="Run folder (config.json, state.pt, last.pt, best.pt, log.csv)."),
    resume: bool = typer.Option(False, "--resume", help="Continue the run in --out exactly where it stopped."),
    epochs: int = typer.Option(600, "--epochs", help="Epochs (CamLiFlow: 600); the cosine schedule spans them."),
    batch_size: int = typer.Option(32, "--batch-size", help="Pairs per step (CamLiFlow: 32)."),
    workers: int = typer.Option(2, "--workers", help="DataLoader worker processes (FPS runs there)."),
    threads: int = typer.Option(None, "--threads", help="torch threads (default: torch's; 1 is fastest on 2 cores)."),
    seed: int = typer.Option(0, "--seed"),
    val_limit: int = typer.Option(200, "--val-limit", help="Validate on the first N validation pairs."),
    max_steps: int = typer.Option(None, "--max-steps", help="Stop (with a checkpoint) after this many steps in total; "
                                  "a resumed run keeps the limit it was started with unless given a new one."),
    max_minutes: float = typer.Option(None, "--max-minutes", help="Stop (with a checkpoint) after this long."),
    checkpoint_every: int = typer.Option(None, "--checkpoint-every", help="Also save every N steps."),
    no_augment: bool = typer.Option(False, "--no-augment", help="Turn off colour jitter and flips."),
    device: str = typer.Option("cpu", "--device", callback=check_device, help="cpu or cuda."),
    progress: bool = typer.Option(True, "--progress/--no-progress", help="Show a progress bar."),
) -> None:
    """Train the scene-flow network with the multi-scale loss, AdamW and the warm-up + cosine schedule."""
    import json

    from dvlo.flow.config import FlowNetConfig
    from dvlo.flow.train import AugmentConfig, FlowTrainConfig, FlowTrainer, resolve_flow_config

    if threads is not None:
        import torch

        torch.set_num_threads(threads)

    if resume:
        saved = out / "config.json"
        if not saved.is_file():
            raise DvloInputError(saved, "nothing to resume: no run folder config")
        try:
            doc = json.loads(saved.read_text())
            cfg = FlowTrainConfig.model_validate(doc["train"])
            net_cfg = FlowNetConfig.from_dict(doc["model"])
        except (ValueError, KeyError, TypeError) as e:
            raise DvloInputError(saved, f"not a flow run config: {str(e).splitlines()[0]}") from None
        # the step limit is the run's total, the time limit this process's
        cfg = cfg.model_copy(update={"max_steps": max_steps if max_steps is not None else cfg.max_steps,
                                     "max_minutes": max_minutes})
    else:
        if data is None:
            raise DvloInputError(None, "--data is needed to start a run")
        is_things = fmt is FlowFormat.things
        val_split = val if val is not None else ("val" if is_things else None)
        if val_split is not None and val_split.lower() == "none":
            val_split = None
        cfg = FlowTrainConfig(
            data=str(data), format=fmt.value, train_split=train or ("train" if is_things else "all"),
            val_split=val_split, val_limit=val_limit, model=config, epochs=epochs, batch_size=batch_size,
            workers=workers, seed=seed, max_steps=max_steps, max_minutes=max_minutes,
            checkpoint_every_steps=checkpoint_every, augment=AugmentConfig(enabled=not no_augment))
        net_cfg = resolve_flow_config(config)
        overrides = {}
        if fusion is not None:
            if fusion not in ("dvlo", "camliflow"):
                raise DvloInputError(None, f"--fusion must be dvlo or camliflow, not {fusion!r}")
            overrides["fusion"] = fusion
        if detach is not None:
            overrides["detach_2d_into_local_fuser"] = detach
        net_cfg = net_cfg.model_copy(update=overrides) if overrides else net_cfg
        net_cfg = FlowNetConfig.from_dict(net_cfg.to_dict())  # validated again after the overrides
    trainer = FlowTrainer(cfg, out, resume=resume, device=device, progress=progress, net_cfg=net_cfg)
    result = trainer.fit()
    typer.echo(f"stopped after epoch {result['epoch']}, step {result['global_step']} ({result['stopped']}); "
               f"best validation EPE3D {result['best_val_epe3d']}; run folder {out}")


@flow_app.command("plot", epilog="Example:  dvlo flow plot --data data/sim --format sim --split 01 --index 3 "
                  "--checkpoint runs/flow-small/best.pt --out flow.png")
def plot_cmd(
    data: Path = typer.Option(..., "--data", help="Dataset root."),
    fmt: FlowFormat = typer.Option(FlowFormat.things, "--format", help="Dataset layout."),
    split: str = typer.Option(None, "--split", help="As for evaluate."),
    index: int = typer.Option(0, "--index", min=0, help="Which pair of the split."),
    checkpoint: Path = typer.Option(..., "--checkpoint", help="Trained flow network."),
    out: Path = typer.Option(..., "--out", help="PNG to write."),
    device: str = typer.Option("cpu", "--device", callback=check_device, help="cpu or cuda."),
) -> None:
    """Draw source, target and predicted points coloured by error, and the 2D flow beside its ground truth."""
    from dvlo.flow.evaluate import open_flow_dataset
    from dvlo.viz.flow_plots import plot_flow_pair

    if out.suffix.lower() != ".png":
        raise DvloInputError(out, "--out must be a .png file")
    predictor, net_cfg = _network_predictor(checkpoint, device)
    split = split or ("val" if fmt is FlowFormat.things else "all")
    dataset = open_flow_dataset(data, fmt.value, split, _data_config(fmt, net_cfg.n_points))
    if index >= len(dataset):
        raise DvloInputError(data, f"--index {index} is past the split's {len(dataset)} pairs")
    sample = dataset[index]
    plot_flow_pair(sample, predictor(sample), out, title=f"{checkpoint.name} ({net_cfg.fusion} fusion) on "
                   f"{fmt.value}/{split} pair {sample.name}")
    typer.echo(f"wrote {out}")
