"""The epoch loop shared by the odometry trainer (dvlo.train.trainer) and the scene-flow trainer (dvlo.flow.train).

Both train the same way: epochs of batches from an `EpochSampler` that can start mid-epoch (exact resume), logging
every few steps, a step and a wall-time budget, a periodic mid-epoch checkpoint, and at the end of each epoch
validation, the best checkpoint and the resume state. A budget that runs out on an epoch's last batch still ends
that epoch (validation included), and the resumed run does not repeat it; otherwise the run saves its state once
where it stopped. What differs lives in the subclass hooks below.
"""

from __future__ import annotations

import time
from abc import ABC, abstractmethod
from typing import Any

import torch
from torch.utils.data import DataLoader
from tqdm import tqdm


class EpochLoop(ABC):
    """Base: `run_epochs()` for a trainer that defines the attributes and hooks listed here.

    Attributes: `cfg` (epochs, batch_size, workers, seed, max_steps, max_minutes, checkpoint_every_steps,
    log_every_steps), `model`, `train_data` (a dataset with an `epoch` attribute, for per-epoch augmentation
    draws), `sampler`, `collate`, `steps_per_epoch`, `logger`, `epoch`, `step_in_epoch`, `global_step`,
    `show_progress`.
    """

    progress_label = "epoch"

    # ---- hooks -----------------------------------------------------------------------------------------------
    @abstractmethod
    def train_step(self, batch) -> dict[str, float]:
        """One optimiser step -> the loss terms to log (with 'loss')."""

    @abstractmethod
    def save(self) -> None:
        """Write the resume state and the newest deployable checkpoint."""

    @abstractmethod
    def _end_of_epoch(self) -> None:
        """Validate, keep the best checkpoint (validation split only) and save the resume state."""

    @abstractmethod
    def _pairs_in(self, batch) -> int:
        """Training pairs in one step, all processes together (for pairs/s)."""

    @abstractmethod
    def _lr_fields(self) -> dict[str, float]:
        """The learning rates to log."""

    def _close(self) -> None:
        self.logger.close()

    # ---- the loop --------------------------------------------------------------------------------------------
    def run_epochs(self) -> str:
        """Train until the epochs or a budget run out -> why it stopped: 'epochs', 'max_steps' or 'max_minutes'."""
        cfg, start = self.cfg, time.monotonic()
        # a run resumed at its step limit (which it keeps) has nothing left to do
        stopped = "max_steps" if cfg.max_steps is not None and self.global_step >= cfg.max_steps else None
        self.model.train()
        while self.epoch < cfg.epochs and stopped is None:
            self.train_data.epoch = self.epoch
            self.sampler.set_epoch(self.epoch, start=self.step_in_epoch * cfg.batch_size)
            # A generator of its own: creating a loader must not draw from the global RNG, or a resumed run's
            # dropout would differ from the uninterrupted one.
            loader = DataLoader(self.train_data, batch_size=cfg.batch_size, sampler=self.sampler, drop_last=True,
                                num_workers=cfg.workers, collate_fn=self.collate,
                                generator=torch.Generator().manual_seed(cfg.seed * 7919 + self.epoch))
            bar = tqdm(loader, desc=f"{self.progress_label} {self.epoch}", unit="batch", initial=self.step_in_epoch,
                       total=self.steps_per_epoch, disable=not self.show_progress)
            t_last, n_last = time.monotonic(), 0
            for batch in bar:
                parts: dict[str, Any] = self.train_step(batch)
                self.step_in_epoch += 1
                self.global_step += 1
                n_last += self._pairs_in(batch)
                bar.set_postfix(loss=f"{parts['loss']:.3f}")
                if self.global_step % cfg.log_every_steps == 0:
                    now = time.monotonic()
                    parts["pairs_per_s"] = n_last / max(now - t_last, 1e-9)
                    t_last, n_last = now, 0
                    self.logger.log(self.global_step, {"epoch": self.epoch, **self._lr_fields(), **parts})
                if cfg.max_steps is not None and self.global_step >= cfg.max_steps:
                    stopped = "max_steps"
                elif cfg.max_minutes is not None and time.monotonic() - start > 60 * cfg.max_minutes:
                    stopped = "max_minutes"
                if stopped:
                    break
                if cfg.checkpoint_every_steps and self.global_step % cfg.checkpoint_every_steps == 0:
                    self.save()
            if self.step_in_epoch >= self.steps_per_epoch:  # end of epoch, also when a budget ends exactly here
                self.epoch, self.step_in_epoch = self.epoch + 1, 0
                self._end_of_epoch()
            elif stopped:
                self.save()
        self._close()
        return stopped or "epochs"


__all__ = ["EpochLoop"]
