"""`dvlo train`: train DVLO on KITTI-layout sequences (real KITTI or simulated)."""

from __future__ import annotations

from pathlib import Path

import typer

from dvlo.cli.app import app, note_cropped_images
from dvlo.cli.bag_options import with_bag_options
from dvlo.cli.options import check_device, positive_finite, split_names, writable_dir
from dvlo.data.bag import BagOptions


def parse_sequences(text: str, option: str = "--train") -> list[str]:
    """'00-06' -> 00..06; '00,02,05' -> those; mixed '00-02,07' works too. Names keep their width; any other name
    (a bag's file name, e.g. 'drive-3.bag') is kept as it is."""
    from dvlo.errors import DvloInputError

    out: list[str] = []
    for part in split_names(text, option):
        a, _, b = part.partition("-")
        if a.isdigit() and b.isdigit():
            if int(a) > int(b):
                raise DvloInputError(None, f"bad sequence range {part!r}: use e.g. 00-06")
            out += [f"{i:0{len(a)}d}" for i in range(int(a), int(b) + 1)]
        else:
            out.append(part)
    return out


def _saved_train_config(text: str):
    """The `train` section of a run folder's config.json (ValueError if it has none)."""
    import json

    from dvlo.train.config import TrainConfig

    saved = json.loads(text)
    if not isinstance(saved, dict) or "train" not in saved:
        raise ValueError("no 'train' section")
    return TrainConfig.model_validate(saved["train"])


@app.command(
    "train",
    epilog=(
        "Examples:\n\n"
        "  dvlo train --data data/sim --train 00-06 --val 07 --config small --out runs/small\n\n"
        "  dvlo train --data data/sim --train 00-06 --val 07 --config small --out runs/small --resume\n\n"
        "  dvlo train --data data/sim --train 00-06,08-18 --val 07 --config small --init runs/small/last.pt "
        "--out runs/more\n\n"
        "  dvlo train --data data/sim --train 00-06 --val 07 --config small --init runs/small/last.pt "
        "--dense-aux-weight 1 --out runs/dense\n\n"
        "  torchrun --nproc_per_node=4 -m dvlo train --data /data/kitti --train 00-06 --val 07 --out runs/paper\n\n"
        "  dvlo train --data recordings --train drive1.bag,drive2.bag --val drive3.bag --pose-topic /odom "
        "--lidar-topic /velodyne_points --image-topic /camera/color/image_raw --config small --out runs/robot"
    ),
)
@with_bag_options
def train_cmd(
    data: Path = typer.Option(None, "--data", help="KITTI odometry root with poses/, or a folder of bags named in "
                              "--train/--val (with --resume: moves the run's data root, e.g. to another machine)."),
    train: str = typer.Option("00-06", "--train", help="Training sequences, e.g. 00-06 or 00,02."),
    val: str = typer.Option("07", "--val", help="Validation sequences: the best checkpoint is chosen on these."),
    config: str = typer.Option("paper", "--config", help="paper, small, or a JSON file of model config fields."),
    out: Path = typer.Option(..., "--out", help="Run folder (config.json, state.pt, last.pt, best.pt, logs)."),
    resume: bool = typer.Option(False, "--resume", help="Continue the run in --out exactly where it stopped."),
    epochs: int = typer.Option(301, "--epochs", min=1, help="Epochs (paper: 301)."),
    batch_size: int = typer.Option(8, "--batch-size", min=1, help="Pairs per step and process (paper: 8)."),
    lr: float = typer.Option(1e-3, "--lr", min=0.0, help="Initial learning rate (paper: 1e-3)."),
    lr_step_epochs: int = typer.Option(13, "--lr-step-epochs", min=1, help="Decay x0.7 every this many epochs."),
    lr_schedule: str = typer.Option("step", "--lr-schedule", help="step: the paper's decay (--lr-step-epochs); "
                                    "cosine: from --lr to --lr-min over --max-steps (or all --epochs)."),
    lr_min: float = typer.Option(1e-5, "--lr-min", min=0.0, help="The decay's floor (paper: 1e-5)."),
    warmup_steps: int = typer.Option(0, "--warmup-steps", min=0, help="Linear warm-up over this many steps, "
                                     "before either schedule (paper: 0)."),
    workers: int = typer.Option(2, "--workers", min=0, help="DataLoader worker processes."),
    threads: int = typer.Option(None, "--threads", min=1, help="torch threads (default: torch's; 1 is fastest on 2 cores)."),
    seed: int = typer.Option(0, "--seed"),
    compile_step: bool = typer.Option(False, "--compile", help="torch.compile the training step with static "
                                      "shapes (minutes to compile the first time; on a 2-core CPU no faster, see "
                                      "docs/performance-log.md)."),
    init: Path = typer.Option(None, "--init", help="Start from this checkpoint's weights (fresh optimiser and "
                              "schedule); its config must match --config."),
    max_steps: int = typer.Option(None, "--max-steps", min=1, help="Stop (with a checkpoint) after this many steps in "
                                 "total; a resumed run keeps the limit it was started with unless given a new one."),
    max_minutes: float = typer.Option(None, "--max-minutes", callback=positive_finite,
                                      help="Stop (with a checkpoint) after this long."),
    checkpoint_every: int = typer.Option(None, "--checkpoint-every", min=1, help="Also save every N steps."),
    select_by: str = typer.Option("rpe", "--select-by", help="rpe: choose best.pt by the per-frame RPE pooled "
                                  "over every validation frame pair (m + 1 m/deg x deg); t_rel: by the devkit's "
                                  "mean t_rel."),
    keep_epochs: bool = typer.Option(False, "--keep-epochs", help="Also keep each validated epoch's weights as "
                                     "epochs/epoch-NNN.pt (with --resume: from now on)."),
    log_every: int = typer.Option(10, "--log-every", min=1, help="Log (CSV, TensorBoard) every N steps."),
    frame_cache: Path = typer.Option(None, "--frame-cache", help="Keep each training frame's range image and "
                                     "resized image in this folder and read them back from the second epoch on "
                                     "(with --no-augment; the same batches, a fraction of the loader's work; with "
                                     "--resume: from now on)."),
    no_augment: bool = typer.Option(False, "--no-augment", help="Turn off the paper's rigid augmentation."),
    augment_prob: float = typer.Option(1.0, "--augment-prob", min=0.0, max=1.0,
                                       help="Fraction of pairs augmented (paper: 1; images are never augmented)."),
    max_gap: int = typer.Option(1, "--max-gap", min=1, help="Pair frame i with i-g, g uniform in 1..this "
                                "(paper: 1). Points and images move together."),
    reverse_prob: float = typer.Option(0.0, "--reverse-prob", min=0.0, max=1.0,
                                       help="Fraction of pairs swapped in time (paper: 0)."),
    match_weight: float = typer.Option(0.0, "--match-weight", min=0.0,
                                       help="Weight of the auxiliary feature correspondence loss (not the paper's: "
                                       "0; dvlo.train.match_loss)."),
    dense_aux_weight: float = typer.Option(0.0, "--dense-aux-weight", min=0.0,
                                           help="Weight of the auxiliary dense motion loss: each level's points "
                                           "moved by its pose against T_gt (not the paper's: 0; "
                                           "dvlo.train.dense_loss)."),
    device: str = typer.Option("cpu", "--device", callback=check_device, help="cpu or cuda."),
    bag: BagOptions = None,
) -> None:
    """Train on pairs (i, i-1) with the paper's loss, augmentation and optimiser; checkpoint every epoch."""
    from dvlo.data.pairs import AugmentConfig, PairingConfig
    from dvlo.errors import DvloInputError
    from dvlo.fileio import read_config_file
    from dvlo.train.config import MatchLossConfig, OptimConfig, TrainConfig
    from dvlo.train.trainer import Trainer

    if select_by not in ("rpe", "t_rel"):
        raise DvloInputError(None, f"--select-by must be rpe or t_rel, not {select_by!r}")
    if lr_schedule not in ("step", "cosine"):
        raise DvloInputError(None, f"--lr-schedule must be step or cosine, not {lr_schedule!r}")
    if resume:
        saved = out / "config.json"
        if not saved.is_file():
            raise DvloInputError(saved, "nothing to resume: no run folder config")
        cfg = read_config_file(saved, _saved_train_config, "run folder")
    else:
        if data is None:
            raise DvloInputError(None, "--data is required (the KITTI odometry root to train on)")
        cfg = TrainConfig(
            data=str(data), train=parse_sequences(train), val=parse_sequences(val, "--val"), model=config, epochs=epochs,
            batch_size=batch_size, workers=workers, threads=threads, seed=seed, compile=compile_step,
            init=None if init is None else str(init), max_steps=max_steps, max_minutes=max_minutes,
            checkpoint_every_steps=checkpoint_every, log_every_steps=log_every, select_by=select_by,
            keep_epoch_checkpoints=keep_epochs, frame_cache=None if frame_cache is None else str(frame_cache),
            augment=AugmentConfig(enabled=not no_augment, probability=augment_prob),
            pairing=PairingConfig(max_gap=max_gap, reverse_probability=reverse_prob),
            # the cosine's length is fixed here, so that a resumed run with another step budget keeps its schedule
            optim=OptimConfig(lr=lr, lr_step_epochs=lr_step_epochs, lr_min=lr_min, schedule=lr_schedule,
                              warmup_steps=warmup_steps, cosine_steps=max_steps if lr_schedule == "cosine" else None),
            match=MatchLossConfig(weight=match_weight),
            bag=bag,
            dense_aux_weight=dense_aux_weight,
        )
    if resume:  # a resumed run may get a new time or step budget, and its data may have moved
        # The step limit is the run's total (a cosine run's planned length), so it outlives a killed process; the
        # time limit is this process's.
        cfg = cfg.model_copy(update={"max_steps": max_steps if max_steps is not None else cfg.max_steps,
                                     "max_minutes": max_minutes,
                                     "threads": threads if threads is not None else cfg.threads,
                                     "data": str(data) if data is not None else cfg.data,
                                     "keep_epoch_checkpoints": keep_epochs or cfg.keep_epoch_checkpoints,
                                     "frame_cache": str(frame_cache) if frame_cache is not None else cfg.frame_cache})
    writable_dir(out)
    trainer = Trainer(cfg, out, resume=resume, device=device)
    if trainer.dist.is_main:
        note_cropped_images(trainer.train_data.sequences + trainer.val_seqs, trainer.model_cfg)
    result = trainer.fit()
    if trainer.dist.is_main:
        typer.echo(f"stopped after epoch {result['epoch']}, step {result['global_step']} ({result['stopped']}); "
                   f"best {result['best_metric']} {result['best_score']}; run folder {out}")
