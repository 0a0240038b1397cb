"""The training curve of a run folder (runs/NAME/log.csv) as a PNG: loss terms, learnable weights, validation."""

from __future__ import annotations

import csv
from pathlib import Path

from dvlo.fileio import atomic_path


def _column(rows: list[dict], key: str) -> tuple[list[float], list[float]]:
    pts = [(float(r["step"]), float(r[key])) for r in rows if r.get(key) not in (None, "")]
    return [p[0] for p in pts], [p[1] for p in pts]


def plot_training_log(log_csv: str | Path, out_png: str | Path, title: str = "") -> None:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    with open(log_csv) as f:
        rows = list(csv.DictReader(f))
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
    if title:
        fig.suptitle(title)
    with atomic_path(out_png) as tmp:
        fig.savefig(tmp, dpi=100)
