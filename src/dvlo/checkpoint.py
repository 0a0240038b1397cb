"""DVLO checkpoints: weights + the config they were trained with + a format version, in one torch file.

Loading uses `torch.load(weights_only=True)` (no pickled code runs) and refuses, with a `DvloInputError` naming the
file, anything that is not a DVLO checkpoint of a known version, and any checkpoint whose config differs from the
one the caller expects or whose weights do not fit its own config.
"""

from __future__ import annotations

import warnings
from pathlib import Path
from typing import Any

import torch

from dvlo import __version__
from dvlo.errors import DvloInputError
from dvlo.fileio import atomic_path
from dvlo.model.config import DVLOConfig
from dvlo.model.dvlo import DVLO

FORMAT = "dvlo-checkpoint"
VERSION = 1
SHIPPED = Path(__file__).resolve().parent / "assets" / "dvlo.pt"  # package data (pyproject: dvlo = ["assets/*"])


# Every checkpoint kind of the project (odometry here, scene flow in dvlo.flow.predictor): a format tag, so one
# kind is never loaded as another, a version, the config and the weights.
KINDS = {FORMAT: ("DVLO", "an odometry checkpoint"), "dvlo-flow-checkpoint": ("flow", "a scene-flow checkpoint")}


def write_payload(path: str | Path, fmt: str, version: int, model: torch.nn.Module,
                  extra: dict[str, Any] | None = None) -> Path:
    """Weights, `model.config` and version, atomically (nothing half-written on failure). `extra`: plain values
    only (epoch, step, metrics), since loading accepts only tensors and primitive containers."""
    path = Path(path)
    payload = {
        "format": fmt,
        "version": version,
        "dvlo_version": __version__,
        "config": model.config.to_dict(),
        "state_dict": {k: v.detach().cpu() for k, v in model.state_dict().items()},
        "extra": dict(extra or {}),
    }
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(path) as tmp:
        torch.save(payload, tmp)
    return path


def read_payload(path: str | Path, fmt: str, version: int) -> dict[str, Any]:
    """The raw checkpoint dict of kind `fmt`, validated for format and version; `DvloInputError` otherwise."""
    path = Path(path)
    kind = KINDS[fmt][0] if fmt in KINDS else fmt
    if path.is_dir():
        raise DvloInputError(path, "is a folder, not a checkpoint file (e.g. RUN/best.pt)")
    if not path.is_file():
        raise DvloInputError(path, "checkpoint not found")
    try:
        with warnings.catch_warnings():  # torch's note on a foreign pickle protocol; the refusal below says enough
            warnings.simplefilter("ignore", UserWarning)
            payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # torch raises many types for a corrupt or foreign file
        raise DvloInputError(path, f"not a readable {kind} checkpoint ({e.__class__.__name__})") from None
    found = payload.get("format") if isinstance(payload, dict) else None
    if found != fmt:
        other = f"{KINDS[found][1]}, " if found in KINDS else ""
        raise DvloInputError(path, f"{other}not a {kind} checkpoint (no 'format: {fmt}' entry)")
    if payload.get("version") != version:
        raise DvloInputError(path, f"{kind} checkpoint format version {payload.get('version')} is not {version}")
    for key in ("config", "state_dict"):
        if not isinstance(payload.get(key), dict):
            raise DvloInputError(path, f"checkpoint has no {key}")
    return payload


def save_checkpoint(path: str | Path, model: DVLO, extra: dict[str, Any] | None = None) -> Path:
    """Write a DVLO checkpoint (weights, config, version) atomically."""
    return write_payload(path, FORMAT, VERSION, model, extra)


def read_checkpoint(path: str | Path) -> dict[str, Any]:
    """The raw checkpoint dict, validated for format and version."""
    return read_payload(path, FORMAT, VERSION)


def _config_diff(a: DVLOConfig, b: DVLOConfig) -> list[str]:
    da, db = a.to_dict(), b.to_dict()
    return [f"{k}: checkpoint {da[k]!r}, expected {db[k]!r}" for k in da if da[k] != db.get(k)]


def load_checkpoint(
    path: str | Path, expected_config: DVLOConfig | None = None, device: torch.device | str = "cpu"
) -> tuple[DVLO, dict[str, Any]]:
    """Build the model from a checkpoint -> (model in eval mode on `device`, the checkpoint's `extra`).

    With `expected_config`, a checkpoint trained with any other config is refused (the message lists the fields).
    """
    path = Path(path)
    payload = read_checkpoint(path)
    try:
        config = DVLOConfig.from_dict(payload["config"])
    except ValueError as e:
        first = str(e).splitlines()[0]
        raise DvloInputError(path, f"checkpoint config is invalid ({first})") from None
    if expected_config is not None and config != expected_config:
        diff = _config_diff(config, expected_config)
        shown = "; ".join(diff[:3]) + (f"; and {len(diff) - 3} more" if len(diff) > 3 else "")
        raise DvloInputError(path, f"checkpoint config does not match the requested config ({shown})")
    model = DVLO(config)
    try:
        model.load_state_dict(payload["state_dict"], strict=True)
    except RuntimeError as e:
        lines = [l.strip() for l in str(e).splitlines() if l.strip()]
        detail = lines[1] if len(lines) > 1 else lines[0]
        raise DvloInputError(path, f"weights do not fit the checkpoint's config ({detail[:200]})") from None
    return model.to(device).eval(), dict(payload.get("extra") or {})


def shipped_checkpoint() -> Path:
    """The checkpoint packaged with dvlo (src/dvlo/assets/dvlo.pt), for runs without --checkpoint."""
    if not SHIPPED.is_file():
        raise DvloInputError(SHIPPED, "no checkpoint is shipped with this installation; pass --checkpoint PATH "
                                      "(train one with `dvlo train`)")
    return SHIPPED


__all__ = ["FORMAT", "SHIPPED", "VERSION", "load_checkpoint", "read_checkpoint", "save_checkpoint",
           "shipped_checkpoint"]
