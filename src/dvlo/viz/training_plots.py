"""The training curve of a run folder (runs/NAME/log.csv), or of runs that continue each other, as a PNG: loss
terms per level and validation t_rel / r_rel."""

from __future__ import annotations

import csv
import json
from pathlib import Path

from dvlo.fileio import atomic_path
from dvlo.train.config import run_processes
from dvlo.train.logger import training_hours


def _column(rows: list[dict], key: str) -> tuple[list[float], list[float]]:
    pts = [(float(r["step"]), float(r[key])) for r in rows if r.get(key) not in (None, "")]
    return [p[0] for p in pts], [p[1] for p in pts]


def plot_training_log(log_csvs: str | Path | list[str | Path], out_png: str | Path, title: str = "",
                      phase_names: list[str] | None = None) -> None:
    """One run's log.csv, or several runs that continue each other (each started with `--init` from the one
    before), drawn end to end: each run's steps are offset by the last step of the runs before it, and a dotted
    line marks where a new run starts."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    paths = [log_csvs] if isinstance(log_csvs, (str, Path)) else list(log_csvs)
    rows, starts, offset = [], [], 0.0
    for path in paths:
        with open(path) as f:
            run = [r for r in csv.DictReader(f) if r.get("step")]
        starts.append(offset)
        rows += [{**r, "step": str(float(r["step"]) + offset)} for r in run]
        offset += max((float(r["step"]) for r in run), default=0.0)
    fig = Figure(figsize=(13, 4.2), layout="constrained")
    FigureCanvasAgg(fig)
    ax_t, ax_q, ax_v = fig.subplots(1, 3)
    for level in range(4):
        ax_t.plot(*_column(rows, f"l{level}_t"), lw=1, label=f"l{level}")
        ax_q.plot(*_column(rows, f"l{level}_q"), lw=1, label=f"l{level}")
    ax_t.set_title("translation loss L_t (mean |t − t_gt|, m)")
    ax_q.set_title("rotation loss L_q (‖q_gt − q/‖q‖‖)")
    for ax in (ax_t, ax_q):
        ax.set_xlabel("step")
        ax.set_yscale("log")
        ax.legend(fontsize=8)
        ax.grid(alpha=0.3)
    steps, t_rel = _column(rows, "val_t_rel")
    ax_v.plot(steps, t_rel, "o-", color="tab:red", label="validation t_rel %")
    ax_v.set_xlabel("step")
    ax_v.set_ylabel("t_rel %", color="tab:red")
    ax_v.grid(alpha=0.3)
    steps_r, r_rel = _column(rows, "val_r_rel")
    ax_r = ax_v.twinx()
    ax_r.plot(steps_r, r_rel, "s--", color="tab:blue", label="validation r_rel °/100m")
    ax_r.set_ylabel("r_rel °/100 m", color="tab:blue")
    ax_v.set_title("validation (whole sequences, devkit metric)")
    names = phase_names or [f"run {i + 1}" for i in range(len(paths))]
    for i, x in enumerate(starts[1:], 1):
        for ax in (ax_t, ax_q, ax_v):
            ax.axvline(x, color="k", ls=":", lw=1)
        ax_t.text(x, 1.0 - 0.06 * (i - 1), f" {names[i]}", transform=ax_t.get_xaxis_transform(), va="top",
                  fontsize=8)  # staggered: runs can be short
    if title:
        fig.suptitle(title)
    with atomic_path(out_png) as tmp:
        fig.savefig(tmp, dpi=100)


def _validation_curve(run_dir: Path, processes: int | None = None) -> tuple[int, dict[str, list[float]]]:
    """One run folder -> its DDP processes (as recorded, or `processes`) and its validation rows against its
    effort: pairs seen (thousands), training hours (`training_hours`: validation time left out), pooled RPE m and
    mean t_rel %."""
    config = json.loads((run_dir / "config.json").read_text())
    n = processes or run_processes(config)
    per_step = config["train"]["batch_size"] * n
    with (run_dir / "log.csv").open(newline="") as f:
        rows = [r for r in csv.DictReader(f) if r.get("step")]
    curve: dict[str, list[float]] = {"kpairs": [], "hours": [], "rpe": [], "t_rel": []}
    for r, clock in zip(rows, training_hours(rows, per_step)):
        if r.get("val_rpe_t") or r.get("val_t_rel"):
            curve["kpairs"].append(int(float(r["step"])) * per_step / 1000.0)
            curve["hours"].append(clock)
            curve["rpe"].append(float(r["val_rpe_t"]) if r.get("val_rpe_t") else float("nan"))
            curve["t_rel"].append(float(r["val_t_rel"]) if r.get("val_t_rel") else float("nan"))
    return n, curve


def plot_learning_curves(run_dirs: list[str | Path], out_png: str | Path, title: str = "",
                         processes: list[int] | None = None) -> None:
    """Validation against training effort, for `dvlo train` run folders: the pooled per-frame RPE (solid) and the
    mean t_rel (dashed) against the pairs seen (left) and against the training wall time (right). Pairs per step =
    batch size × the run's DDP processes (from its config.json, or `processes`, one per run, for folders written
    before config.json recorded them). One run: RPE green, t_rel red; several, to compare them at equal budgets:
    one colour per run."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    runs = [Path(r) for r in run_dirs]
    if processes is not None and len(processes) != len(runs):
        raise ValueError(f"{len(processes)} process counts for {len(runs)} runs")
    procs, curves = zip(*(_validation_curve(r, processes[i] if processes else None) for i, r in enumerate(runs)))
    one = len(runs) == 1
    fig = Figure(figsize=(12, 4.2), layout="constrained")
    FigureCanvasAgg(fig)
    for ax, key, xlabel in zip(fig.subplots(1, 2), ("kpairs", "hours"), ("pairs seen (×1000)", "training hours")):
        twin = ax.twinx()
        for i, (run, n, c) in enumerate(zip(runs, procs, curves)):
            rpe_colour, t_colour = ("tab:green", "tab:red") if one else (f"C{i}", f"C{i}")
            name = "" if one else f"{run.name} ({n} process{'es' if n > 1 else ''}): "
            ax.plot(c[key], c["rpe"], "o-", color=rpe_colour, label=f"{name}validation RPE (pooled per-frame, m)")
            twin.plot(c[key], c["t_rel"], "s--", color=t_colour, alpha=1.0 if one else 0.5,
                      label=f"{name}validation t_rel %")
        ax.set_ylabel("RPE, m (solid)", color="tab:green" if one else "black")
        twin.set_ylabel("t_rel % (dashed)", color="tab:red" if one else "black")
        ax.set_xlabel(xlabel)
        ax.grid(alpha=0.3)
        ax.legend(handles=ax.get_lines() + twin.get_lines(), fontsize=7, loc="upper right")
    if title:
        fig.suptitle(title)
    with atomic_path(out_png) as tmp:
        fig.savefig(tmp, dpi=100)
