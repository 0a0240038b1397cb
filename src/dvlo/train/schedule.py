"""Learning-rate schedules: the paper's step decay (spec §7), and a linear warm-up with a cosine decay.

The scene-flow trainer (CamLiFlow's recipe) counts its warm-up and cosine in epochs, the odometry trainer in
optimiser steps; both use `warmup_cosine`.
"""

from __future__ import annotations

import math

from dvlo.train.config import TrainConfig


def warmup_cosine(base: float, floor: float, t: float, warmup: float, total: float) -> float:
    """The rate at progress t: linear from 0 to `base` over `warmup` (never below base/1000, so the first step
    moves), then half a cosine from `base` down to `floor` at `total`, and `floor` after it."""
    if t < warmup:
        return base * max(t / warmup, 1e-3)
    u = min((t - warmup) / max(total - warmup, 1e-9), 1.0)
    return floor + (base - floor) * 0.5 * (1.0 + math.cos(math.pi * u))


def lr_at_epoch(cfg: TrainConfig, epoch: int) -> float:
    """The paper's step decay: lr · decay^(epoch // step), floored (spec §7)."""
    o = cfg.optim
    return max(o.lr * o.lr_decay ** (epoch // o.lr_step_epochs), o.lr_min)


def lr_at_step(cfg: TrainConfig, step: int, epoch: int, steps_per_epoch: int) -> float:
    """The odometry trainer's rate for optimiser step `step` (0-based, counted over the whole run) in `epoch`.

    "step" is the paper's decay, after `warmup_steps` of linear warm-up when asked for (none by default, so the
    default and every earlier run get the paper's rate, bit for bit). "cosine" warms up, then decays to lr_min at
    `cosine_steps` (default: the run's epochs)."""
    o = cfg.optim
    if o.schedule == "cosine":
        total = o.cosine_steps if o.cosine_steps is not None else cfg.epochs * steps_per_epoch
        return warmup_cosine(o.lr, o.lr_min, step, o.warmup_steps, total)
    lr = lr_at_epoch(cfg, epoch)
    return lr * max(step / o.warmup_steps, 1e-3) if step < o.warmup_steps else lr


__all__ = ["lr_at_epoch", "lr_at_step", "warmup_cosine"]
