"""The training curve of a run folder (runs/NAME/log.csv), or of runs that continue each other, as a PNG: loss
terms per level and validation t_rel / r_rel."""

from __future__ import annotations

import csv
from pathlib import Path

from dvlo.fileio import atomic_path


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


def plot_learning_curves(run_dir: str | Path, out_png: str | Path, title: str = "", processes: int = 1) -> None:
    """Validation against training effort, for one `dvlo train` run folder: the pooled per-frame RPE and the mean
    t_rel against the pairs seen (left) and against the training wall time (right, the sum of the logged intervals:
    validation time left out). Pairs per step = batch size × `processes` (config.json has no DDP world size)."""
    import json

    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    run_dir = Path(run_dir)
    train = json.loads((run_dir / "config.json").read_text())["train"]
    per_step = train["batch_size"] * processes
    with (run_dir / "log.csv").open(newline="") as f:
        rows = [r for r in csv.DictReader(f) if r.get("step")]
    hours, last_step, clock = {}, 0, 0.0  # step -> training hours up to it
    for r in rows:
        step = int(float(r["step"]))
        if r.get("pairs_per_s"):  # the interval since the last logged rate
            clock += (step - last_step) * per_step / float(r["pairs_per_s"]) / 3600.0
            last_step = step
        hours[step] = clock
    fig = Figure(figsize=(12, 4.2), layout="constrained")
    FigureCanvasAgg(fig)
    for ax, xlabel, x_of in zip(fig.subplots(1, 2), (f"pairs seen (×1000, {per_step} a step)", "training hours"),
                                (lambda s: s * per_step / 1000.0, lambda s: hours[s])):
        val = [r for r in rows if r.get("val_rpe_t") or r.get("val_t_rel")]
        xs = [x_of(int(float(r["step"]))) for r in val]
        rpe = [float(r["val_rpe_t"]) if r.get("val_rpe_t") else float("nan") for r in val]
        t_rel = [float(r["val_t_rel"]) if r.get("val_t_rel") else float("nan") for r in val]
        ax.plot(xs, rpe, "o-", color="tab:green", label="validation RPE (pooled per-frame, m)")
        ax.set_ylabel("RPE, m", color="tab:green")
        ax.set_xlabel(xlabel)
        ax.grid(alpha=0.3)
        twin = ax.twinx()
        twin.plot(xs, t_rel, "s--", color="tab:red", label="validation t_rel %")
        twin.set_ylabel("t_rel %", color="tab:red")
        ax.legend(handles=ax.get_lines() + twin.get_lines(), fontsize=8, loc="upper right")
    if title:
        fig.suptitle(title)
    with atomic_path(out_png) as tmp:
        fig.savefig(tmp, dpi=100)
