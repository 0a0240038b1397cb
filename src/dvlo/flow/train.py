"""Training of the scene-flow network, on the epoch loop it shares with the odometry trainer (dvlo.train.loop).

Run folder:
    RUN/config.json   FlowTrainConfig + FlowNetConfig as used
    RUN/state.pt      everything to resume exactly (model, optimiser, epoch, step, every RNG)
    RUN/last.pt       deployable flow checkpoint of the newest weights (dvlo.flow.predictor format)
    RUN/best.pt       ... of the epoch with the best validation EPE3D (chosen on the validation split only)
    RUN/log.csv, RUN/tb/   loss terms per level, learning rates, pairs/s, validation metrics

Optimisation (spec scene-flow.md, Loss and training): AdamW, weight decay 1e-6, lr 5e-4 for the 2D parameters and
1e-3 for the 3D ones, linear warm-up for 2 epochs then cosine decay to 1e-5, gradient clipping at 20.
Augmentation: colour jitter (brightness, contrast, saturation 0.3, hue 0.159; the same draw for both frames) and
random horizontal and vertical flips applied consistently to the images, the points and both flows.
"""

from __future__ import annotations

import json
import math
from dataclasses import replace
from pathlib import Path
from typing import Literal

import numpy as np
import torch
from pydantic import BaseModel, Field

from dvlo.errors import DvloInputError
from dvlo.fileio import write_text_atomic
from dvlo.flow.config import PRESETS, FlowNetConfig
from dvlo.flow.loss import finite_or_raise, flow_loss
from dvlo.flow.network import FlowCollate, SceneFlowNet
from dvlo.flow.sample import FlowSample
from dvlo.train.config import resolve_config
from dvlo.train.logger import RunLogger
from dvlo.train.loop import EpochLoop
from dvlo.train.sampler import EpochSampler
from dvlo.train.schedule import warmup_cosine
from dvlo.train.state import load_state, rng_state, save_state, set_rng_state

LEVELS = 5
LOG_FIELDS = ["epoch", "lr2d", "lr3d", "loss", "loss2d", "loss3d"] + [f"epe2d_l{i}" for i in range(LEVELS)] + [
    f"epe3d_l{i}" for i in range(LEVELS)] + ["pairs_per_s", "val_epe2d", "val_acc1px", "val_epe3d",
                                             "val_epe3d_noc", "val_acc05"]


# ------------------------------------------------------------------------------------------------ config
class AugmentConfig(BaseModel):
    """Training augmentation (spec Loss and training, Augmentation)."""

    enabled: bool = True
    brightness: float = 0.3  # factor drawn in [1 - 0.3, 1 + 0.3]
    contrast: float = 0.3
    saturation: float = 0.3
    hue: float = 0.159  # hue shift drawn in [-0.159, 0.159] of a full turn
    hflip: float = 0.5  # probability of a horizontal flip
    vflip: float = 0.5  # probability of a vertical flip


class FlowOptimConfig(BaseModel):
    lr2d: float = 5e-4  # AdamW learning rate of the 2D branch (and point->image fusion)
    lr3d: float = 1e-3  # ... of the 3D branch (and image->point fusion, DVLO's fusers included)
    lr_min: float = 1e-5  # cosine decay ends here
    warmup_epochs: float = 2.0  # linear warm-up before the cosine
    weight_decay: float = 1e-6  # AdamW (decoupled)
    grad_clip: float | None = 20.0  # max gradient norm


class FlowTrainConfig(BaseModel):
    """Everything a scene-flow run needs besides the network config; saved in config.json."""

    data: str = Field(..., description="dataset root")
    format: Literal["things", "sim"] = "things"
    train_split: str = "train"  # things: folder; sim: comma-separated sequences or 'all'
    val_split: str | None = "val"  # model selection only; None: no validation
    val_limit: int | None = 200  # validate on the first N validation pairs (None: all)
    model: str = "paper"  # preset (paper, small) or a JSON file of FlowNetConfig fields
    epochs: int = 600  # CamLiFlow
    batch_size: int = 32  # CamLiFlow; use what fits
    workers: int = 2
    seed: int = 0
    augment: AugmentConfig = AugmentConfig()
    optim: FlowOptimConfig = FlowOptimConfig()
    max_steps: int | None = None  # stop (with a checkpoint) after this many optimiser steps
    max_minutes: float | None = None  # ... or after this much wall time
    checkpoint_every_steps: int | None = None
    val_every_epochs: int = 1
    log_every_steps: int = 10


def resolve_flow_config(spec: str) -> FlowNetConfig:
    """`paper`, `small`, or a JSON file of FlowNetConfig fields."""
    return resolve_config(spec, PRESETS, FlowNetConfig.from_json, "flow network")


def lr_at(cfg: FlowOptimConfig, base: float, progress_epochs: float, total_epochs: int) -> float:
    """Linear warm-up over `warmup_epochs`, then a cosine towards lr_min at the last epoch."""
    return warmup_cosine(base, cfg.lr_min, progress_epochs, cfg.warmup_epochs, total_epochs)


# ------------------------------------------------------------------------------------------ augmentation
def _jitter(images: list[np.ndarray], cfg: AugmentConfig, rng: np.random.Generator) -> list[np.ndarray]:
    """Colour jitter with one draw for both frames (torchvision ColorJitter's four operations, in a fixed order)."""
    from matplotlib.colors import hsv_to_rgb, rgb_to_hsv

    b = rng.uniform(1 - cfg.brightness, 1 + cfg.brightness)
    c = rng.uniform(1 - cfg.contrast, 1 + cfg.contrast)
    s = rng.uniform(1 - cfg.saturation, 1 + cfg.saturation)
    h = rng.uniform(-cfg.hue, cfg.hue)
    out = []
    for img in images:
        x = img.astype(np.float32) / 255.0  # [H, W, 3]
        x = np.clip(x * b, 0, 1)
        gray = x @ np.array([0.299, 0.587, 0.114], np.float32)  # [H, W] luma
        x = np.clip((x - gray.mean()) * c + gray.mean(), 0, 1)
        gray = (x @ np.array([0.299, 0.587, 0.114], np.float32))[..., None]
        x = np.clip((x - gray) * s + gray, 0, 1)
        hsv = rgb_to_hsv(x)
        hsv[..., 0] = (hsv[..., 0] + h) % 1.0
        out.append((hsv_to_rgb(hsv) * 255.0 + 0.5).clip(0, 255).astype(np.uint8))
    return out


def flip_sample(s: FlowSample, horizontal: bool, vertical: bool) -> FlowSample:
    """Mirror images, points and both flows consistently, keeping K: a pixel u maps to W−1−u, so a point's x maps
    to −x + (W−1−2·cx)·z/fx (linear in the point, hence the same map for the flow)."""
    h, w = s.image_size
    K = s.K
    M = np.eye(3)
    sl = [slice(None), slice(None)]
    sign = np.ones(2, np.float32)
    if horizontal:
        M[0] = (-1.0, 0.0, (w - 1 - 2 * K[0, 2]) / K[0, 0])
        sl[1], sign[0] = slice(None, None, -1), -1.0
    if vertical:
        M[1] = (0.0, -1.0, (h - 1 - 2 * K[1, 2]) / K[1, 1])
        sl[0], sign[1] = slice(None, None, -1), -1.0
    M = M.astype(np.float32)
    sl = tuple(sl)
    return replace(
        s, image1=np.ascontiguousarray(s.image1[sl]), image2=np.ascontiguousarray(s.image2[sl]),
        pc1=s.pc1 @ M.T, pc2=s.pc2 @ M.T, flow3d=s.flow3d @ M.T,
        flow2d=np.ascontiguousarray(s.flow2d[sl] * sign), flow2d_valid=np.ascontiguousarray(s.flow2d_valid[sl]),
        occ2d=np.ascontiguousarray(s.occ2d[sl]))


class AugmentedFlowDataset:
    """Training view of a flow dataset: the draw for pair i in epoch e comes from default_rng([seed, e, i]), so a
    resumed run augments exactly as the uninterrupted one."""

    def __init__(self, dataset, cfg: AugmentConfig, seed: int) -> None:
        self.dataset, self.cfg, self.seed, self._epoch = dataset, cfg, seed, 0

    @property
    def epoch(self) -> int:
        return self._epoch

    @epoch.setter
    def epoch(self, epoch: int) -> None:
        # The point draws of the wrapped dataset follow the epoch too (PointSampler), for an exact resume.
        self._epoch = epoch
        if hasattr(self.dataset, "sampler"):
            self.dataset.sampler.epoch = epoch

    def __len__(self) -> int:
        return len(self.dataset)

    def __getitem__(self, i: int) -> FlowSample:
        s = self.dataset[i]
        if not self.cfg.enabled:
            return s
        rng = np.random.default_rng([self.seed, self._epoch, i])
        im1, im2 = _jitter([s.image1, s.image2], self.cfg, rng)
        s = replace(s, image1=im1, image2=im2)
        return flip_sample(s, bool(rng.random() < self.cfg.hflip), bool(rng.random() < self.cfg.vflip))


def open_training_sets(cfg: FlowTrainConfig, net_cfg: FlowNetConfig):
    """Training set (random draws of n_points per cloud) and validation set (the fixed draw, seed 0)."""
    from dvlo.flow.evaluate import open_flow_dataset
    from dvlo.flow.sample import SamplingConfig

    sampling = SamplingConfig(n_points=net_cfg.n_points)
    if cfg.format == "things":
        from dvlo.flow.things import FlyingThings3DSubset, ThingsConfig

        dcfg = ThingsConfig(sampling=sampling)
        train = FlyingThings3DSubset(cfg.data, cfg.train_split, dcfg, mode="train", seed=cfg.seed)
    else:
        from dvlo.flow.sim import SimFlowConfig, SimFlowDataset

        dcfg = SimFlowConfig(sampling=sampling)
        seqs = None if cfg.train_split == "all" else [s.strip() for s in cfg.train_split.split(",") if s.strip()]
        train = SimFlowDataset(cfg.data, seqs, dcfg, mode="train", seed=cfg.seed)
    val = open_flow_dataset(cfg.data, cfg.format, cfg.val_split, dcfg) if cfg.val_split else None
    return train, val


# ----------------------------------------------------------------------------------------------- trainer
class FlowTrainer(EpochLoop):
    progress_label = "flow epoch"

    def __init__(self, cfg: FlowTrainConfig, run_dir: str | Path, resume: bool = False, device: str = "cpu",
                 progress: bool = True, net_cfg: FlowNetConfig | None = None, train_set=None, val_set=None):
        """`net_cfg`, `train_set`, `val_set` override what cfg names (tests pass in-memory data)."""
        self.cfg, self.run_dir, self.show_progress = cfg, Path(run_dir), progress
        self.device = torch.device(device)
        self.net_cfg = net_cfg or resolve_flow_config(cfg.model)
        if train_set is None:
            train_set, val_set = open_training_sets(cfg, self.net_cfg)
        self.train_data = AugmentedFlowDataset(train_set, cfg.augment, cfg.seed)
        self.val_set = val_set
        self.sampler = EpochSampler(len(self.train_data), cfg.seed)
        self.steps_per_epoch = len(self.sampler) // cfg.batch_size
        if self.steps_per_epoch == 0:
            raise DvloInputError(Path(cfg.data), f"{len(self.train_data)} training pairs cannot fill one batch of "
                                                 f"{cfg.batch_size}")
        torch.manual_seed(cfg.seed)
        self.model = SceneFlowNet(self.net_cfg).to(self.device)
        groups = self.model.param_groups()
        o = cfg.optim
        self.optimizer = torch.optim.AdamW([{"params": groups["2d"], "lr": o.lr2d, "base_lr": o.lr2d},
                                            {"params": groups["3d"], "lr": o.lr3d, "base_lr": o.lr3d}],
                                           weight_decay=o.weight_decay)
        self.collate = FlowCollate(self.net_cfg)
        self.epoch, self.step_in_epoch, self.global_step = 0, 0, 0
        self.best_epe3d = math.inf
        self.logger = RunLogger(self.run_dir, fields=LOG_FIELDS)
        if resume:
            self._load(self.run_dir / "state.pt")
        else:
            self.run_dir.mkdir(parents=True, exist_ok=True)
            write_text_atomic(self.run_dir / "config.json", json.dumps(
                {"train": cfg.model_dump(mode="json"), "model": self.net_cfg.to_dict()}, indent=2) + "\n")

    # ---- state -----------------------------------------------------------------------------------------------
    def _state(self) -> dict:
        return {"model": self.model.state_dict(), "model_config": self.net_cfg.to_json(),
                "optimizer": self.optimizer.state_dict(), "epoch": self.epoch, "step_in_epoch": self.step_in_epoch,
                "global_step": self.global_step, "best_epe3d": self.best_epe3d, "rng": rng_state()}

    def _load(self, path: Path) -> None:
        state = load_state(path)
        if state.get("model_config") != self.net_cfg.to_json():
            raise DvloInputError(path, "the run's flow network config differs from the one asked for")
        self.model.load_state_dict(state["model"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.epoch, self.step_in_epoch = state["epoch"], state["step_in_epoch"]
        self.global_step, self.best_epe3d = state["global_step"], state["best_epe3d"]
        set_rng_state(state["rng"])

    def _meta(self) -> dict:
        return {"epoch": self.epoch, "global_step": self.global_step, "data": self.cfg.data,
                "format": self.cfg.format, "train_split": self.cfg.train_split}

    def save(self) -> None:
        from dvlo.flow.predictor import save_flow_checkpoint

        save_state(self.run_dir / "state.pt", self._state())
        save_flow_checkpoint(self.run_dir / "last.pt", self.model, extra=self._meta())

    # ---- one step --------------------------------------------------------------------------------------------
    def set_lr(self) -> None:
        progress = self.epoch + self.step_in_epoch / self.steps_per_epoch
        for g in self.optimizer.param_groups:
            g["lr"] = lr_at(self.cfg.optim, g["base_lr"], progress, self.cfg.epochs)

    def train_step(self, batch) -> dict[str, float]:
        self.set_lr()
        x = batch.to(self.device)
        out = self.model(x)
        loss, parts = flow_loss(out, x, self.net_cfg)
        finite_or_raise(loss)
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        if self.cfg.optim.grad_clip is not None:
            torch.nn.utils.clip_grad_norm_(self.model.parameters(), self.cfg.optim.grad_clip)
        self.optimizer.step()
        return parts

    @torch.no_grad()
    def validate(self) -> dict[str, float | None]:
        from dvlo.flow.evaluate import evaluate_flow
        from dvlo.flow.predictor import NetworkFlowPredictor

        self.model.eval()
        m = evaluate_flow(self.val_set, NetworkFlowPredictor(self.model, self.device), limit=self.cfg.val_limit,
                          progress=False)
        self.model.train()
        return {f"val_{k}": m[k] for k in ("epe2d", "acc1px", "epe3d", "epe3d_noc", "acc05")}

    # ---- the loop (dvlo.train.loop) ----------------------------------------------------------------------
    def fit(self) -> dict:
        stopped = self.run_epochs()
        return {"epoch": self.epoch, "global_step": self.global_step, "stopped": stopped,
                "best_val_epe3d": None if math.isinf(self.best_epe3d) else self.best_epe3d}

    def _pairs_in(self, batch) -> int:
        return batch.pc1.shape[0]

    def _lr_fields(self) -> dict[str, float]:
        lrs = [g["lr"] for g in self.optimizer.param_groups]
        return {"lr2d": lrs[0], "lr3d": lrs[1]}

    def _end_of_epoch(self) -> None:
        from dvlo.flow.predictor import save_flow_checkpoint

        if self.val_set is not None and self.epoch % self.cfg.val_every_epochs == 0:
            val = self.validate()
            self.logger.log(self.global_step, {"epoch": self.epoch, **val})
            if val["val_epe3d"] is not None and val["val_epe3d"] < self.best_epe3d:  # validation split only
                self.best_epe3d = val["val_epe3d"]
                save_flow_checkpoint(self.run_dir / "best.pt", self.model, extra={**self._meta(), **val})
        self.save()
