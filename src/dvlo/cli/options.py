"""Checks of option values that the commands share, made before any work: a bad value is one line and exit 2
(README, "Bad input"), never a traceback nor an hour of work lost at the end."""

from __future__ import annotations

import math
import os
import tempfile
from pathlib import Path

import typer

from dvlo.errors import DvloInputError
from dvlo.fileio import remove_stale_temporaries


def positive_finite(value: float | None) -> float | None:
    """typer callback: a time budget must be a number > 0 (NaN and inf included; options with a `min` refuse NaN
    themselves)."""
    if value is not None and not (math.isfinite(value) and value > 0):
        raise typer.BadParameter(f"{value} is not a finite number > 0")
    return value


def split_names(text: str, option: str) -> list[str]:
    """'00,01' -> ['00', '01']; an empty item ('00,,01', a trailing comma) is refused, not silently dropped."""
    names = [s.strip() for s in text.split(",")]
    if any(not s for s in names):
        raise DvloInputError(None, f"{option} {text!r} has an empty name: separate names by single commas, e.g. 00,01")
    return names


def check_device(device: str) -> str:
    """typer callback of --device: 'cpu', 'cuda' or 'cuda:N', and only a CUDA device that this machine has."""
    import torch

    try:
        dev = torch.device(device)
    except (RuntimeError, ValueError):
        raise typer.BadParameter(f"{device!r} is not a device: use cpu, cuda or cuda:N") from None
    if dev.type not in ("cpu", "cuda"):
        raise typer.BadParameter(f"{device!r}: dvlo runs on cpu or cuda")
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise typer.BadParameter(f"{device}: this torch ({torch.__version__}) sees no CUDA device")
    if dev.type == "cuda" and dev.index is not None and dev.index >= torch.cuda.device_count():
        raise typer.BadParameter(f"{device}: this machine has {torch.cuda.device_count()} CUDA device(s)")
    return device


def writable_dir(path: Path, option: str = "--out") -> Path:
    """Prove, before the work, that the output folder `path` can be written: it, or the nearest folder above it
    that exists (where it will be made), takes a probe file. Nothing is made or left. Then remove the temporaries
    that a killed earlier run left in it or beside it (trees written whole are built beside their place,
    `fileio.atomic_dir`; `fileio.remove_stale_temporaries`).

    A real write, not `os.access`: root passes every access check, and a read-only mount fails only on writing.
    """
    existing = next(p for p in (path, *path.parents) if p.exists())
    if not existing.is_dir():
        where = "is a file" if existing == path else f"lies under {existing}, a file"
        raise DvloInputError(path, f"{option} {where}, not a folder")
    try:
        fd, probe = tempfile.mkstemp(prefix=".dvlo-probe.", dir=existing)
        os.close(fd)
        os.unlink(probe)
    except OSError as e:
        raise DvloInputError(path, f"{option}: cannot write in {existing} ({e.strerror or e.__class__.__name__})"
                             ) from None
    remove_stale_temporaries(path)
    remove_stale_temporaries(path.parent)
    return path
