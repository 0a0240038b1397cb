"""torch.compile for the network: static shapes, a recompile limit that fits its levels, and an on-disk cache.

The network's code runs at several shapes in one step (the same set conv, neighbour search and MLP functions at
four levels, in two cost volumes and three set upconvs), and with static shapes dynamo compiles each shape once.
That is more than dynamo's default limit of 8 variants per function, past which it silently falls back to eager,
so the limit is raised. Inductor keeps what it compiles on disk (its FX graph and AOT autograd caches), by default
under /tmp; here under the user's cache folder, so that a later run, even after a reboot, skips code generation.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path

import torch

CACHE_ENV = "TORCHINDUCTOR_CACHE_DIR"  # inductor's own variable; a folder the user chose is kept
RECOMPILE_LIMIT = 64  # shapes per function: about 12 in one step, times the Local Fuser's few table sizes


def cache_dir() -> Path:
    """Where inductor's compiled code is kept: $TORCHINDUCTOR_CACHE_DIR as the user set it, else
    ~/.cache/dvlo/inductor ($XDG_CACHE_HOME/dvlo/inductor)."""
    from torch._inductor.runtime.cache_dir_utils import default_cache_dir

    # importing torch._dynamo already fills the variable with inductor's default under /tmp: that one is replaced
    chosen = os.environ.get(CACHE_ENV)
    if chosen and os.path.abspath(chosen) != os.path.abspath(default_cache_dir()):
        return Path(chosen)
    return Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "dvlo" / "inductor"


def compile_static(fn: Callable, backend: str = "inductor", mode: str | None = None) -> Callable:
    """`torch.compile(fn)` for static shapes (`DVLO.set_static_shapes`): no dynamic-shape tracing, one compile per
    shape, the raised recompile limit, and inductor's cache in `cache_dir()`. `mode="reduce-overhead"` adds CUDA
    graphs on a GPU (on a CPU inductor leaves them out)."""
    os.environ[CACHE_ENV] = str(cache_dir())  # read by inductor at each compile
    dynamo = torch._dynamo.config
    dynamo.recompile_limit = max(dynamo.recompile_limit, RECOMPILE_LIMIT)
    return torch.compile(fn, dynamic=False, backend=backend, mode=mode)


__all__ = ["CACHE_ENV", "RECOMPILE_LIMIT", "cache_dir", "compile_static"]
