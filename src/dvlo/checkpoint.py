"""DVLO checkpoints: weights + the config they were trained with + a format version, in one torch file.

Loading uses `torch.load(weights_only=True)` (no pickled code runs) and refuses, with a `DvloInputError` naming the
file, anything that is not a DVLO checkpoint of a known version, and any checkpoint whose config differs from the
one the caller expects or whose weights do not fit its own config.
"""

from __future__ import annotations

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


def save_checkpoint(path: str | Path, model: DVLO, extra: dict[str, Any] | None = None) -> Path:
    """Write weights, config and version atomically (nothing half-written on failure). `extra`: plain values only
    (epoch, step, metrics), since loading accepts only tensors and primitive containers."""
    path = Path(path)
    payload = {
        "format": FORMAT,
        "version": VERSION,
        "dvlo_version": __version__,
        "config": model.config.to_dict(),
        "state_dict": {k: v.detach().cpu() for k, v in model.state_dict().items()},
        "extra": dict(extra or {}),
    }
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(path) as tmp:
        torch.save(payload, tmp)
    return path


def read_checkpoint(path: str | Path) -> dict[str, Any]:
    """The raw checkpoint dict, validated for format and version."""
    path = Path(path)
    if not path.is_file():
        raise DvloInputError(path, "checkpoint not found")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # torch raises many types for a corrupt or foreign file
        raise DvloInputError(path, f"not a readable DVLO checkpoint ({e.__class__.__name__})") from None
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        raise DvloInputError(path, "not a DVLO checkpoint (no 'format: dvlo-checkpoint' entry)")
    if payload.get("version") != VERSION:
        raise DvloInputError(path, f"checkpoint format version {payload.get('version')} is not {VERSION}")
    for key in ("config", "state_dict"):
        if not isinstance(payload.get(key), dict):
            raise DvloInputError(path, f"checkpoint has no {key}")
    return payload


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
