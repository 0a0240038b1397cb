"""Training of the odometry network: data, model, optimiser, then epochs of steps (the loop shared with the
scene-flow trainer, dvlo.train.loop) with logging, validation on the validation sequences only, and atomic
checkpoints that resume exactly.

Run folder:
    runs/NAME/config.json   TrainConfig + DVLOConfig as used, and the DDP processes (a step's pairs: batch × them)
    runs/NAME/state.pt      everything to resume (overwritten; small enough to commit)
    runs/NAME/last.pt       deployable checkpoint of the newest weights (dvlo.checkpoint format)
    runs/NAME/best.pt       ... of the epoch with the best validation score (`selection_score`; never chosen on
                            test sequences)
    runs/NAME/epochs/       epoch-NNN.pt, each validated epoch's weights (with --keep-epochs)
    runs/NAME/log.csv, runs/NAME/tb/   every loss term, k_x, k_q, learning rate, validation t_rel / r_rel
"""

from __future__ import annotations

import json
import math
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import Tensor
from tqdm import tqdm

from dvlo.compiled import compile_static
from dvlo.data.bag import is_bag, open_sequence
from dvlo.data.frame_cache import CachedPair, CachedPairs, FrameCache
from dvlo.data.pairs import OdometryPairs, PairSample
from dvlo.errors import DvloInputError
from dvlo.fileio import write_text_atomic
from dvlo.machine import denormals_flushed
from dvlo.model.config import PRESETS, DVLOConfig
from dvlo.model.inputs import FrameBatch, batch_frames, stack_cached_frames
from dvlo.train.config import TrainConfig, resolve_config
from dvlo.train.dense_loss import dense_loss
from dvlo.train.distributed import DistInfo, barrier, device_for, init_distributed, shutdown
from dvlo.train.logger import RunLogger
from dvlo.train.loop import EpochLoop
from dvlo.train.match_loss import match_loss
from dvlo.train.sampler import EpochSampler
from dvlo.train.schedule import lr_at_step
from dvlo.train.state import load_state, rng_state, save_state, set_rng_state

LOG_FIELDS = ["epoch", "lr", "loss", "k_x", "k_q"] + [f"l{l}_{k}" for l in range(4) for k in "tq"] + [
    "pairs_per_s", "val_t_rel", "val_r_rel", "val_ate", "val_rpe_t", "val_rpe_r"]


def resolve_model_config(spec: str) -> DVLOConfig:
    """`paper`, `small`, or a JSON file of DVLOConfig fields."""
    return resolve_config(spec, PRESETS, DVLOConfig.from_json, "model")


@dataclass
class PairBatch:
    """A training step's pairs, as the network takes them."""

    source: FrameBatch  # frames i (f1)
    target: FrameBatch  # frames i − 1 (f2)
    T_gt: Tensor  # [B, 4, 4] source LiDAR -> target LiDAR

    def __len__(self) -> int:
        return self.T_gt.shape[0]

    def to(self, device: torch.device) -> "PairBatch":
        return PairBatch(self.source.to(device), self.target.to(device), self.T_gt.to(device))


class PairCollate:
    """`list[PairSample]` -> `PairBatch`: a DataLoader collate_fn, so that padding the scans, resizing and
    normalising the images and making the range images run in the loader process, beside the training step
    (profiled with the main process doing them: about 8 % of a small preset step for the images, 11-19 % for the
    range images, `benchmarks/step_parts.py`). Frames of different N are padded by `batch_frames`. With a frame cache
    (`dvlo.data.frame_cache`) the samples are `CachedPair`s, whose tensors are only stacked."""

    def __init__(self, model_cfg: DVLOConfig) -> None:
        self.model_cfg = model_cfg

    def __call__(self, samples: list[PairSample] | list[CachedPair]) -> PairBatch:
        calibs = [s.calib for s in samples]
        T_gt = torch.as_tensor(np.stack([s.T_gt for s in samples]), dtype=torch.float32)
        if isinstance(samples[0], CachedPair):  # `--frame-cache`: the frames' inputs made once, read back
            return PairBatch(*(stack_cached_frames([getattr(s, name) for s in samples], calibs, self.model_cfg)
                               for name in ("frame1", "frame2")), T_gt)

        def frames(xyz: str, image: str, aug: str) -> FrameBatch:
            return batch_frames([getattr(s, xyz) for s in samples], [getattr(s, image) for s in samples], calibs,
                                self.model_cfg, aug=np.stack([getattr(s, aug) for s in samples]), range_image=True)

        return PairBatch(frames("xyz1", "image1", "aug1"), frames("xyz2", "image2", "aug2"), T_gt)


@torch.no_grad()
def stream_sequences(model, seqs: list[KittiOdometrySequence],
                     device: torch.device | str = "cpu") -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Each sequence through the streaming odometry in eval mode, as a user runs it -> {name: (ground truth, estimate)}
    cam0 poses `[n, 4, 4]`. The model's training mode is restored. (The trainer's validation, and
    scripts/validate_checkpoints.py for checkpoints after the fact.)"""
    from dvlo.odometry import Odometry
    from dvlo.pipeline import run_sequence

    was_training = model.training
    model.eval()
    pairs = {}
    for seq in seqs:
        odo = Odometry(model, seq.calib, device=device)
        run = run_sequence(seq, odo, "dvlo", str(device), progress=False)
        pairs[seq.name] = (seq.poses, run.poses_cam0)
    model.train(was_training)
    return pairs


def validation_fields(metrics: dict) -> dict[str, float | None]:
    """`evaluate_trajectories`' dict -> the validation columns of log.csv."""
    m, pooled = metrics["mean"], metrics["pooled"]
    # Beside the devkit's t_rel of few segments, the per-frame RPE pooled over every validation frame pair: a
    # steadier measure of the learned motion (one 150-frame drive's t_rel swings by points between epochs).
    return {"val_t_rel": m.get("t_rel"), "val_r_rel": m.get("r_rel"), "val_ate": m.get("ate_rmse"),
            "val_rpe_t": pooled["rpe_trans_mean"], "val_rpe_r": pooled["rpe_rot_mean"]}


def selection_score(val: dict[str, float | None], cfg: TrainConfig, previous: str | None) -> tuple[str, float | None]:
    """A validation's log fields -> (the metric's name, its score; lower is better) for choosing best.pt.

    `previous`: the metric the run's best.pt was chosen by, if any. Under "t_rel", a run whose drives were once
    all too short for t_rel keeps comparing ATEs, and the other way round: a t_rel is never compared with an ATE.
    """
    if cfg.select_by == "rpe":
        return "val_rpe", val["val_rpe_t"] + cfg.select_m_per_deg * val["val_rpe_r"]
    metric = "val_t_rel" if val["val_t_rel"] is not None else "val_ate"
    if previous in ("val_t_rel", "val_ate"):
        metric = previous
    return metric, val[metric]


class Trainer(EpochLoop):
    def __init__(self, cfg: TrainConfig, run_dir: str | Path, resume: bool = False, device: str = "cpu",
                 progress: bool = True):
        from dvlo.model import DVLO

        self.cfg, self.run_dir = cfg, Path(run_dir)
        if cfg.threads is not None:
            torch.set_num_threads(cfg.threads)
        self.dist: DistInfo = init_distributed(device)
        self.device = device_for(device, self.dist)
        self.model_cfg = resolve_model_config(cfg.model)
        # load: every sequence is validated before the first step
        if is_bag(cfg.data):  # every name would open the same recording, validation included
            raise DvloInputError(Path(cfg.data), "a bag is one sequence: put the bags in a folder, pass it as --data "
                                                 "and name them in --train and --val")
        train_seqs = [open_sequence(cfg.data, s, cfg.bag) for s in cfg.train]
        self.val_seqs = [open_sequence(cfg.data, s, cfg.bag) for s in cfg.val]
        overlap = set(cfg.train) & set(cfg.val)
        if overlap:
            raise DvloInputError(Path(cfg.data), f"sequences {sorted(overlap)} are in both --train and --val")
        self.show_progress = progress and self.dist.is_main
        self.train_data = OdometryPairs(train_seqs, cfg.augment, seed=cfg.seed, pairing=cfg.pairing)
        if cfg.frame_cache is not None:
            self.train_data = CachedPairs(self.train_data, FrameCache(cfg.frame_cache, self.model_cfg))
        self.collate = PairCollate(self.model_cfg)
        self.sampler = EpochSampler(len(self.train_data), cfg.seed, self.dist.rank, self.dist.world)
        self.steps_per_epoch = len(self.sampler) // cfg.batch_size
        if self.steps_per_epoch == 0:
            raise DvloInputError(Path(cfg.data), f"{len(self.train_data)} training pairs cannot fill one batch of "
                                                 f"{cfg.batch_size} on each of {self.dist.world} process(es)")

        torch.manual_seed(cfg.seed)
        self.model = DVLO(self.model_cfg).to(self.device)
        if cfg.init is not None and not resume:  # a resumed run has its own weights in state.pt
            from dvlo.checkpoint import load_checkpoint

            self.model.load_state_dict(load_checkpoint(cfg.init, expected_config=self.model_cfg)[0].state_dict())
        self.optimizer = torch.optim.Adam(self.model.param_groups(cfg.optim.weight_decay), lr=cfg.optim.lr,
                                          betas=cfg.optim.betas)
        self.ddp = self.model
        if self.dist.enabled:
            self.ddp = torch.nn.parallel.DistributedDataParallel(
                self.model, device_ids=[self.dist.local_rank] if self.device.type == "cuda" else None)
        if cfg.compile:  # the weights stay self.model's: checkpoints and state dicts are the same as eager ones
            # Static shapes (`DVLO.set_static_shapes`): the Local Fuser's centre count would otherwise change every
            # batch, and with dynamo's automatic dynamic shapes that made inductor fail (ValueRangeError, torch
            # 2.13.0); with it, a batch recompiles only when the Local Fuser's bucketed K first takes a new value.
            self.model.set_static_shapes(True).build_tables(self.device)
            self.ddp = compile_static(self.ddp)
        self.epoch, self.step_in_epoch, self.global_step = 0, 0, 0
        # Model selection on the validation sequences (`selection_score`)
        self.best_score, self.best_metric = math.inf, None
        # runs without the auxiliary losses keep their CSV columns
        fields = LOG_FIELDS + (["match"] if cfg.match.weight > 0 else []) + (
            ["dense"] + [f"dense_l{l}" for l in range(4)] if cfg.dense_aux_weight > 0 else [])
        self.logger = RunLogger(self.run_dir, fields=fields, enabled=self.dist.is_main)
        if resume:
            self._load(self.run_dir / "state.pt")
            self.logger.resume_at(self.global_step)
        elif self.dist.is_main:
            self.run_dir.mkdir(parents=True, exist_ok=True)
            write_text_atomic(self.run_dir / "config.json", json.dumps(
                {"train": cfg.model_dump(mode="json"), "model": self.model_cfg.to_dict(), "processes": self.dist.world},
                indent=2) + "\n")

    # ---- state -----------------------------------------------------------------------------------------------
    def _state(self) -> dict:
        return {
            "model": self.model.state_dict(),
            "model_config": self.model_cfg.to_json(),
            "optimizer": self.optimizer.state_dict(),
            "epoch": self.epoch,
            "step_in_epoch": self.step_in_epoch,
            "global_step": self.global_step,
            "best_score": self.best_score,
            "best_metric": self.best_metric or "",
            "rng": rng_state(),
        }

    def _load(self, path: Path) -> None:
        state = load_state(path)
        if DVLOConfig.from_json(state["model_config"]) != self.model_cfg:  # as configs: new fields take defaults
            raise DvloInputError(path, "the run's model config differs from the one asked for; resume with the "
                                       "same --config")
        self.model.load_state_dict(state["model"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.epoch, self.step_in_epoch = state["epoch"], state["step_in_epoch"]
        self.global_step, self.best_score = state["global_step"], state["best_score"]
        self.best_metric = state["best_metric"] or None
        set_rng_state(state["rng"])
        if self.best_metric is not None and (self.best_metric == "val_rpe") != (self.cfg.select_by == "rpe"):
            # a run from before the RPE selection (or one switched back): its best score is in another unit
            if self.dist.is_main:
                tqdm.write(f"{path}: best.pt was chosen by {self.best_metric}; this run now selects by "
                           f"{self.cfg.select_by}, from its next validated epoch on", file=sys.stderr)
            self.best_score, self.best_metric = math.inf, None

    def save(self) -> None:
        from dvlo.checkpoint import save_checkpoint

        if self.dist.is_main:
            save_state(self.run_dir / "state.pt", self._state())
            save_checkpoint(self.run_dir / "last.pt", self.model, extra=self._meta())
        barrier(self.dist)

    def _meta(self) -> dict:
        return {"epoch": self.epoch, "global_step": self.global_step, "data": self.cfg.data,
                "train": self.cfg.train, "val": self.cfg.val, "dense_aux_weight": self.cfg.dense_aux_weight}

    # ---- one step --------------------------------------------------------------------------------------------
    def train_step(self, batch: PairBatch) -> dict[str, float]:
        with denormals_flushed():  # a trained network's denormals off the CPU's slow path (dvlo.machine)
            return self._train_step(batch)

    def _train_step(self, batch: PairBatch) -> dict[str, float]:
        for group in self.optimizer.param_groups:
            group["lr"] = lr_at_step(self.cfg, self.global_step, self.epoch, self.steps_per_epoch)
        batch = batch.to(self.device)
        match, dense = self.cfg.match.weight > 0, self.cfg.dense_aux_weight > 0
        out = self.ddp(batch.source, batch.target, return_levels=match or dense)
        if match or dense:
            out, f1, f2 = out
        loss, parts = self.model.compute_loss(out, batch.T_gt)
        if dense:  # the auxiliary dense motion loss (not the paper's; `dvlo.train.dense_loss`)
            d, levels = dense_loss(out.quats, out.trans, f1, batch.T_gt, self.model_cfg.loss_level_weights)
            loss = loss + self.cfg.dense_aux_weight * d
            parts.update(dense=d.item(), **levels)
        if match:  # the auxiliary correspondence loss (not the paper's; `dvlo.train.match_loss`)
            m = match_loss(f1, f2, batch.T_gt, self.model_cfg.level_grids, self.cfg.match)
            loss = loss + self.cfg.match.weight * m
            parts["match"] = m.item()
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        if self.cfg.optim.grad_clip is not None:
            torch.nn.utils.clip_grad_norm_(self.model.parameters(), self.cfg.optim.grad_clip)
        self.optimizer.step()
        parts["loss"] = parts.pop("total")
        parts["k_x"], parts["k_q"] = self.model.loss.k_x.item(), self.model.loss.k_q.item()
        return parts

    # ---- validation: whole sequences through the streaming odometry, as a user runs them ---------------------
    def validate(self) -> dict[str, float | None]:
        from dvlo.metrics.report import evaluate_trajectories

        # A compiled run trains with static shapes; users stream with the default path, which is also faster eager.
        self.model.set_static_shapes(False)
        try:
            return validation_fields(evaluate_trajectories(stream_sequences(self.model, self.val_seqs, self.device)))
        finally:
            self.model.set_static_shapes(self.cfg.compile)

    # ---- the loop (dvlo.train.loop) ----------------------------------------------------------------------
    def fit(self) -> dict:
        stopped = self.run_epochs()
        return {"epoch": self.epoch, "global_step": self.global_step, "stopped": stopped,
                "best_metric": self.best_metric, "best_score": None if math.isinf(self.best_score) else self.best_score}

    def _pairs_in(self, batch: PairBatch) -> int:
        return len(batch) * self.dist.world

    def _lr_fields(self) -> dict[str, float]:
        return {"lr": self.optimizer.param_groups[0]["lr"]}

    def _close(self) -> None:
        self.logger.close()
        shutdown(self.dist)

    def _end_of_epoch(self) -> None:
        from dvlo.checkpoint import save_checkpoint

        val = {}
        if self.val_seqs and self.epoch % self.cfg.val_every_epochs == 0 and self.dist.is_main:
            val = self.validate()
            self.logger.log(self.global_step, {"epoch": self.epoch, **val})
            metric, score = selection_score(val, self.cfg, self.best_metric)
            extra = {**self._meta(), **val, metric: score}
            if self.cfg.keep_epoch_checkpoints:
                save_checkpoint(self.run_dir / "epochs" / f"epoch-{self.epoch:03d}.pt", self.model, extra=extra)
            if score is not None and score < self.best_score:
                self.best_score, self.best_metric = score, metric
                save_checkpoint(self.run_dir / "best.pt", self.model, extra=extra)
        self.save()
