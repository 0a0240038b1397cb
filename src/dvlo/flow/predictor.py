"""Flow checkpoints and the network as a `FlowPredictor` (`dvlo flow evaluate --checkpoint`).

A checkpoint holds the format tag, a version, the FlowNetConfig and the weights, and is read with
`torch.load(weights_only=True)`: a foreign file cannot run code. Anything else is refused with a DvloInputError
that names the file.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import torch

from dvlo.checkpoint import read_payload, write_payload
from dvlo.errors import DvloInputError
from dvlo.flow.config import FlowNetConfig
from dvlo.flow.network import FlowCollate, SceneFlowNet
from dvlo.flow.sample import FlowPrediction, FlowSample

FORMAT = "dvlo-flow-checkpoint"
VERSION = 1


def save_flow_checkpoint(path: str | Path, model: SceneFlowNet, extra: dict[str, Any] | None = None) -> Path:
    """Weights + config + version, atomically. `extra`: plain values only (epoch, step, metrics)."""
    return write_payload(path, FORMAT, VERSION, model, extra)


def load_flow_checkpoint(path: str | Path, device: str | torch.device = "cpu") -> tuple[SceneFlowNet, dict]:
    """The network (eval mode, on `device`) and the checkpoint's `extra`; DvloInputError for anything else."""
    path = Path(path)
    payload = read_payload(path, FORMAT, VERSION)
    try:
        cfg = FlowNetConfig.from_dict(payload["config"])
    except (ValueError, TypeError, KeyError) as e:
        raise DvloInputError(path, f"invalid flow network config in checkpoint: {str(e).splitlines()[0]}") from None
    model = SceneFlowNet(cfg)
    try:
        model.load_state_dict(payload["state_dict"])
    except (RuntimeError, KeyError, TypeError) as e:
        raise DvloInputError(path, f"weights do not fit the checkpoint's config: {str(e).splitlines()[0]}") from None
    return model.to(device).eval(), dict(payload.get("extra") or {})


class NetworkFlowPredictor:
    """`FlowSample -> FlowPrediction` with the network: resize, pad and FPS as in training, then the full-size
    outputs (2D at the sample's image size in px, 3D per pc1 point in m)."""

    name = "network"

    def __init__(self, model: SceneFlowNet, device: str | torch.device = "cpu") -> None:
        self.model, self.device = model, torch.device(device)
        self.collate = FlowCollate(model.config)

    @torch.no_grad()
    def __call__(self, sample: FlowSample) -> FlowPrediction:
        x = self.collate([sample]).to(self.device)
        out = self.model(x)
        flow2d = out.flow2d[0][0].permute(1, 2, 0).cpu().numpy().astype(np.float32)  # [H, W, 2]
        flow3d = out.flow3d[0][0].cpu().numpy().astype(np.float32)  # [N, 3]
        return FlowPrediction(flow2d, flow3d)


def load_predictor(path: str | Path, device: str = "cpu") -> tuple[NetworkFlowPredictor, FlowNetConfig]:
    model, _ = load_flow_checkpoint(path, device)
    return NetworkFlowPredictor(model, device), model.config
