"""Training configuration: the paper's optimisation by default (spec architecture.md §7)."""

from __future__ import annotations

from pathlib import Path
from typing import Any, Callable, Literal

from pydantic import BaseModel, ConfigDict, Field

from dvlo.errors import DvloInputError
from dvlo.fileio import read_config_file

from dvlo.data.bag import BagOptions
from dvlo.data.pairs import AugmentConfig, PairingConfig


class OptimConfig(BaseModel):
    """Adam with coupled L2 weight decay (not AdamW), step decay with a floor (spec §7)."""

    lr: float = 1e-3  # initial learning rate
    betas: tuple[float, float] = (0.9, 0.999)
    weight_decay: float = 1e-4  # coupled L2, as torch.optim.Adam applies it (k_x, k_q: DVLOConfig.decay_loss_weights)
    lr_decay: float = 0.7  # multiply the learning rate by this ...
    lr_step_epochs: int = 13  # ... every this many epochs (the code's schedule; the paper's text says 200k steps)
    lr_min: float = 1e-5  # floor
    # Not the paper's (dvlo.train.schedule): "cosine" decays from lr to lr_min over `cosine_steps` optimiser steps
    # (None: the run's epochs); `warmup_steps` of linear warm-up go first with either schedule. A run warm-started
    # with `--init` has a fresh Adam, whose first steps at the full rate are its largest.
    schedule: Literal["step", "cosine"] = "step"
    warmup_steps: int = Field(0, ge=0)
    cosine_steps: int | None = Field(None, ge=1)
    grad_clip: float | None = None  # max gradient norm; None = no clipping, as the paper


class MatchLossConfig(BaseModel):
    """The auxiliary correspondence loss (`dvlo train --match-weight`); weight 0 trains with the paper's loss only."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    weight: float = 0.0  # added to the paper's loss as weight × (mean over levels of the cross entropy)
    levels: tuple[int, ...] = (0, 1, 2)  # the levels whose cost volumes match features
    window: tuple[int, int] = (3, 9)  # candidates: rows × columns of f2's level grid around T_gt·p
    temperature: float = 0.1  # τ of the softmax over cosine similarities
    max_dist: float = 1.0  # m: a point whose nearest candidate is farther from T_gt·p has no target


class TrainConfig(BaseModel):
    """Everything a run needs besides the model config; saved as config.json in the run folder."""

    data: str = Field(..., description="KITTI odometry root, or a folder of bags named in train/val")
    train: list[str] = Field(default_factory=lambda: [f"{i:02d}" for i in range(7)])  # 00-06
    val: list[str] = Field(default_factory=lambda: ["07"])  # model selection only, never test sequences
    model: str = "paper"  # preset name or a JSON file of DVLOConfig fields
    epochs: int = 301
    batch_size: int = 8
    workers: int = 2  # DataLoader worker processes
    # torch intra-op threads; None = torch's default. On a 2-core CPU with loader workers, 1 trains several times
    # faster than 2 (measured: 3.5 vs 0.2-0.5 pairs/s, small config, while another job ran).
    threads: int | None = None
    # torch.compile the forward (and so the backward) of the training step, with static shapes. Off by default: on
    # the 2-core CPU it took 10 minutes to compile and then ran 0.91-1.06x as fast (benchmarks/train_throughput.py,
    # docs/performance-log.md).
    compile: bool = False
    seed: int = 0
    # Warm start: a dvlo checkpoint whose weights (not its optimiser or schedule) start this run; its config must
    # equal `model`. Recorded here so config.json says where a run's weights came from.
    init: str | None = None
    augment: AugmentConfig = AugmentConfig()
    pairing: PairingConfig = PairingConfig()  # the paper's consecutive pairs; wider gaps and reversal are options
    optim: OptimConfig = OptimConfig()
    match: MatchLossConfig = MatchLossConfig()  # auxiliary correspondence loss; weight 0 (the paper) by default
    bag: BagOptions = BagOptions()  # the topics of the bags among train/val (dvlo.data.bag); unused for KITTI
    # Dense motion loss (`dvlo.train.dense_loss`, not the paper's): weight × Σ_l w_l · mean_p ‖T_l p − T_gt p‖ over
    # each level's valid points, added to the paper's loss. 0 (the paper's loss, bit for bit) by default. A training
    # value, not a DVLOConfig one: the network and its weights are the same either way, so a checkpoint trained with
    # it still loads as (and `--init`s) the paper config; config.json and the checkpoints' `extra` record it.
    dense_aux_weight: float = Field(0.0, ge=0.0)
    # A folder for each training frame's loader work (`dvlo.data.frame_cache`; augmentation off only): the same
    # batches, bit for bit, at a fraction of the loader's time after the first epoch. None: no cache.
    frame_cache: str | None = None
    max_steps: int | None = None  # stop after this many optimiser steps in total (CPU budgets)
    max_minutes: float | None = None  # stop cleanly, with a checkpoint, after this much wall time
    checkpoint_every_steps: int | None = None  # also save mid-epoch, so a killed run resumes near where it was
    val_every_epochs: int = 1
    # How best.pt is chosen on the validation sequences. "rpe": the per-frame RPE pooled over every validation frame
    # pair, translation (m) + select_m_per_deg × rotation (°), thousands of pairs, so it moves little between
    # epochs for no reason. "t_rel": the devkit's mean t_rel (ATE where every drive is under 100 m), the rule before
    # 2026-12-18, which swung by points between epochs of one run on 150-frame drives (#29).
    select_by: Literal["rpe", "t_rel"] = "rpe"
    # 1 m a frame per ° a frame weighs the two about equally at today's errors (about 0.1 m and 0.1° a frame)
    select_m_per_deg: float = Field(1.0, ge=0.0)
    keep_epoch_checkpoints: bool = False  # also keep each validated epoch's weights as epochs/epoch-NNN.pt
    log_every_steps: int = 10


def resolve_config(spec: str, presets: dict[str, Callable[[], Any]], from_json: Callable[[str], Any], what: str):
    """A preset name (`paper`, `small`, ...) or a JSON file of config fields -> the config; `what` names it in
    errors. Shared by the odometry and the scene-flow trainers."""
    if spec in presets:
        return presets[spec]()
    path = Path(spec)
    if not path.is_file():
        raise DvloInputError(path, f"not a preset ({', '.join(presets)}) and no such config file")
    return read_config_file(path, from_json, what)


def run_processes(run_config: dict) -> int:
    """A run folder's config.json (as a dict) -> the DDP processes it trained with; a step takes batch_size × them
    pairs. 1 where the folder does not record them (written before 2026-12-25)."""
    return int(run_config.get("processes", 1))
