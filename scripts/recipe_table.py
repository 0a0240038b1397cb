"""One table of every training run in training/: its recipe, its budget and its validation, from the committed files.

    .venv/bin/python scripts/recipe_table.py [training/small-sim]

Each run folder holds the `config.json` and `log.csv` that `dvlo train` wrote. The budget is the run's logged steps,
the pairs they saw (steps × batch × DDP processes) and the hours of training they took, summed from the logged
pairs/s (the validation passes are not counted). The validation columns are the trainer's own: the mean t_rel over
the run's validation sequences, and the pooled per-frame RPE where the log has it (from run 20 on). The validation
sets and hosts differ between runs, so a row is comparable with the rows of the same validation set only; the model
card and the training log give the paired comparisons that chose the shipped weights.
"""

from __future__ import annotations

import csv
import json
import re
import sys
from pathlib import Path

from dvlo.train.config import TrainConfig, run_processes
from dvlo.train.logger import training_hours

REPO = Path(__file__).resolve().parents[1]


def read_run(folder: Path) -> dict:
    """A run folder -> its config's recipe, its budget and its validation rows."""
    config = json.loads((folder / "config.json").read_text())
    cfg, per_step = config["train"], config["train"]["batch_size"] * run_processes(config)
    with open(folder / "log.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    hours = training_hours(rows, per_step)[-1]
    val = [(int(r["epoch"]), float(r["val_t_rel"]), r.get("val_rpe_t") or None, r.get("val_rpe_r") or None)
           for r in rows if r.get("val_t_rel")]
    steps = max(int(r["step"]) for r in rows)
    return {"cfg": cfg, "processes": run_processes(config), "steps": steps, "pairs": steps * per_step, "hours": hours,
            "val": val}


def recipe(cfg: dict, processes: int = 1) -> str:
    """What a run's config sets, in a few words (the batch only where a step is not the paper's 8 pairs)."""
    aug, o = cfg["augment"], cfg["optim"]
    warmup = f", warm-up {o['warmup_steps']} steps" if o.get("warmup_steps") else ""
    if o.get("schedule", "step") == "cosine":
        schedule = f"lr {o['lr']:g} cosine to {o['lr_min']:g} at step {o.get('cosine_steps') or 'the end'}"
    else:
        schedule = f"lr {o['lr']:g} ×{o['lr_decay']:g}/{o['lr_step_epochs']} ep"
    parts = [schedule + warmup,
             "no augmentation" if not aug["enabled"] else
             ("paper augmentation" if aug.get("probability", 1.0) >= 1 else f"augmentation p {aug['probability']:g}")]
    pairing = cfg.get("pairing") or {}
    if pairing.get("max_gap", 1) > 1 or pairing.get("reverse_probability", 0) > 0:
        parts.append(f"gap ≤{pairing['max_gap']}, reversed {pairing['reverse_probability']:g}")
    if (cfg.get("match") or {}).get("weight", 0) > 0:
        parts.append(f"match loss {cfg['match']['weight']:g}")
    if cfg.get("dense_aux_weight", 0) > 0:
        parts.append(f"dense loss {cfg['dense_aux_weight']:g}")
    batch = cfg.get("batch_size", 8)
    if batch * processes != 8:
        parts.append(f"batch {batch * processes}" + (f" ({processes} processes of {batch})" if processes > 1 else ""))
    parts.append(f"{len(cfg['train'])} training sequences")
    return ", ".join(parts)


def table(root: Path) -> list[str]:
    def run_number(p: Path) -> tuple[int, str]:
        m = re.match(r"(\d+)", p.name)
        return (int(m.group(1)) if m else 10**6, p.name)

    lines = ["| run | starts from | recipe | steps | pairs | hours | validation | best mean t_rel % (epoch) | "
             "pooled RPE m / ° at the lowest RPE (epoch) |", "|---|---|---|---|---|---|---|---|---|"]
    folders = [p for p in root.iterdir() if (p / "log.csv").is_file()]
    extra = sorted(p.parent for p in root.glob("*/*/log.csv") if not (p.parent.parent / "log.csv").is_file())
    for folder in sorted(folders, key=run_number) + extra:
        run = read_run(folder)
        cfg, val = run["cfg"], run["val"]
        init = "random" if cfg.get("init") is None else Path(cfg["init"]).name
        best = min(val, key=lambda v: v[1]) if val else None
        with_rpe = [v for v in val if v[2] is not None]
        # The trainer's selection score, m + select_m_per_deg × °, with the run's own weight.
        per_deg = cfg.get("select_m_per_deg", TrainConfig.model_fields["select_m_per_deg"].default)
        rpe = min(with_rpe, key=lambda v: float(v[2]) + per_deg * float(v[3])) if with_rpe else None
        lines.append(" | ".join([
            f"| `{folder.relative_to(root)}`", init, recipe(cfg, run["processes"]), str(run["steps"]),
            f"{run['pairs']:,}", f"{run['hours']:.1f}", ",".join(cfg["val"]),
            f"{best[1]:.2f} ({best[0]})" if best else "-",
            f"{float(rpe[2]):.3f} / {float(rpe[3]):.3f} ({rpe[0]})" if rpe else "-"]) + " |")
    return lines


def main(argv: list[str] | None = None) -> int:
    args = sys.argv[1:] if argv is None else argv
    root = Path(args[0]) if args else REPO / "training" / "small-sim"
    print("\n".join(table(root)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
