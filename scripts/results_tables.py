"""The README's result tables, made from the raw outputs committed under docs/results/ (and training/ablations/).

    .venv/bin/python scripts/results_tables.py            # print every table, in the README's order
    .venv/bin/python scripts/results_tables.py --write    # rewrite the marked blocks of README.md and MODEL_CARD.md
    .venv/bin/python scripts/results_tables.py --check    # exit 1, naming the block, where a document differs

In README.md (and MODEL_CARD.md, which shows the held-out table too) each table sits between the lines
`<!-- results:NAME -->` and `<!-- /results:NAME -->`; the script owns everything between them, the table and the
line that names its host, date, commit and raw output. tests/test_results_tables.py checks that the documents
hold what this script prints. Where the raw outputs come from: docs/results/README.md.
"""

from __future__ import annotations

import argparse
import csv
import json
import re
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
RESULTS = REPO / "docs" / "results"
DOCUMENTS = ("README.md", "MODEL_CARD.md")

HELD_OUT = (("21", "urban"), ("22", "suburban"), ("23", "highway"), ("24", "tunnel"))  # seen since 2026-12-18
TEST = (("50", "urban, turns"), ("51", "suburban, turns"), ("52", "mixed, turns"), ("53", "suburban"),
        ("54", "highway"), ("55", "tunnel"), ("56", "highway, KITTI 01"))  # the test set of 2026-12-18
SHIPPED_TEST = "test-2026-12-18-r20-epoch19"  # the test set run once for the shipped checkpoint
METHODS = ("dvlo", "dvlo-align", "kiss-icp")  # dvlo.pipeline.COMPARED, in its order
LABELS = {"dvlo": "DVLO", "dvlo-align": "DVLO + direct alignment", "kiss-icp": "KISS-ICP"}
VARIANTS = ("fused", "lidar-only", "lof-only", "gof-only", "attention", "conv")


# ---- reading ---------------------------------------------------------------------------------------------------

def read_json(path: Path) -> dict:
    return json.loads(path.read_text())


def md_tables(path: Path) -> dict[str, list[dict[str, str]]]:
    """{heading: rows} for every markdown table under a `###` heading of a file dvlo benchmark wrote."""
    tables: dict[str, list[dict[str, str]]] = {}
    heading, header = None, None
    for line in path.read_text().splitlines():
        if line.startswith("### "):
            heading, header = line[4:].strip(), None
        elif line.startswith("|") and heading is not None:
            cells = [c.strip() for c in line.strip().strip("|").split("|")]
            if header is None:
                header = cells
            elif not all(set(c) <= set("-:") for c in cells):
                tables.setdefault(heading, []).append(dict(zip(header, cells)))
        elif not line.strip():
            header = None
    return tables


def by_variant(rows: list[dict[str, str]]) -> dict[str, dict[str, str]]:
    return {r["Variant"]: r for r in rows}


def validation_epochs(run: Path) -> list[tuple[int, int, float]]:
    """(epoch, step, validation t_rel %) of every validation row of a run's log.csv."""
    with open(run / "log.csv", newline="") as f:
        return [(int(r["epoch"]), int(r["step"]), float(r["val_t_rel"])) for r in csv.DictReader(f) if r["val_t_rel"]]


# ---- formatting ------------------------------------------------------------------------------------------------

def fmt(v: float | None, digits: int) -> str:
    return "-" if v is None else f"{v:.{digits}f}"


def bold_if(text: str, best: bool) -> str:
    return f"**{text}**" if best and text != "-" else text


def best_of(values: list[float | None], digits: int) -> list[bool]:
    """Which values are the lowest once rounded as printed (ties all bold)."""
    shown = [None if v is None else round(v, digits) for v in values]
    low = min((v for v in shown if v is not None), default=None)
    return [v is not None and v == low for v in shown]


def table(header: list[str], rows: list[list[str]]) -> list[str]:
    return ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)] + ["| " + " | ".join(r) + " |" for r in rows]


def source_line(folder: str, run: dict, what: str = "") -> str:
    """The line under a table: its command, host, threads, day, commit and raw output."""
    rel = f"docs/results/{folder}/"
    return (f"{what}`{run['command']}`; {run['host']}, {run['threads']}, {run['date']}, commit {run['commit']}. "
            f"Raw output: [{rel}]({rel}).")


def run_info(folder: str, threads: str) -> dict:
    run = read_json(RESULTS / folder / "run.json")
    return {**run, "threads": threads}


# ---- the tables ------------------------------------------------------------------------------------------------

def odometry_table(folder: str = "heldout-odometry", sequences=HELD_OUT, raw: bool = True) -> list[str]:
    """Simulated sequences (and the real raw frames): the shipped checkpoint, with --align, and KISS-ICP."""
    root = RESULTS / folder
    names = [q for q, _ in sequences] + (["raw0013"] if raw else [])
    metrics = {(m, s): read_json(root / m / s / "metrics.json")["sequences"][s] for m in METHODS for s in names}
    timing = {(m, s): read_json(root / m / s / "timing.json") for m in METHODS for s in names}
    summary = read_json(root / "summary.json")
    kiss = read_json(root / "run.json")["versions"]["kiss-icp"]

    def cells(seq: str, keys: tuple[tuple[str, int], ...]) -> list[str]:
        per_method = {m: [] for m in METHODS}
        for key, digits in keys:
            vals = [metrics[(m, seq)][key] for m in METHODS]
            for m, v, b in zip(METHODS, vals, best_of(vals, digits)):
                per_method[m].append(bold_if(fmt(v, digits), b))
        return [" / ".join(per_method[m]) for m in METHODS]

    def ms(seq: str) -> str:
        return ", ".join(f"{timing[(m, seq)]['ms_per_frame_median']:.1f}" for m in METHODS)

    rows = []
    for seq, preset in sequences:
        rows.append([f"{seq} {preset}"] + cells(seq, (("t_rel", 2), ("r_rel", 2), ("ate_rmse", 3))) + [ms(seq)])
    means = []
    for key in ("t_rel", "r_rel"):
        means.append([sum(metrics[(m, s)][key] for s, _ in sequences) / len(sequences) for m in METHODS])
    mean_cells = {m: [] for m in METHODS}
    for vals in means:
        for m, v, b in zip(METHODS, vals, best_of(vals, 2)):
            mean_cells[m].append(bold_if(fmt(v, 2), b))
    mean_label = f"mean {sequences[0][0]}-{sequences[-1][0]} (t_rel / r_rel)"
    rows.append([mean_label] + [" / ".join(mean_cells[m]) for m in METHODS] + [""])
    if raw:
        rows.append(["real KITTI raw 0013, 5 frames (ATE only)"] + cells("raw0013", (("ate_rmse", 3),))
                    + [ms("raw0013")])
    header = ["sequence", "DVLO (the network)", "+ `--align`", f"KISS-ICP {kiss}",
              "ms a frame: DVLO, + align, KISS-ICP"]
    run = run_info(folder, f"{summary['threads']} thread{'s' * (summary['threads'] != 1)}")
    return (["t_rel % / r_rel °/100 m / ATE m (SE(3)-aligned), and the median ms a frame; the best of the three in "
             "bold."] + [""] + table(header, rows) + ["", source_line(folder, run)])


def demo_table() -> list[str]:
    """`dvlo demo`: sequence 20 (mixed, seed 2026), the three methods."""
    folder = "demo"
    summary = read_json(RESULTS / folder / "summary.json")
    methods = summary["methods"]
    names = [m for m in METHODS if m in methods]
    cols = (("t_rel", 2), ("r_rel", 2), ("ate_rmse", 3))
    best = {key: dict(zip(names, best_of([methods[m][key] for m in names], d))) for key, d in cols}
    rows = [[LABELS[m]] + [bold_if(fmt(methods[m][key], d), best[key][m]) for key, d in cols]
            + [f"{methods[m]['ms_per_frame_median']:.1f}"] for m in names]
    first = methods[names[0]]
    threads = {methods[m]["threads"] for m in names}
    run = run_info(folder, "/".join(map(str, sorted(threads))) + f" thread{'s' * (threads != {1})}")
    intro = (f"Simulated sequence {summary['sequence']} ({first['frames']} frames, {first['path_length']:.0f} m; "
             "mixed preset, seed 2026, used by no training run):")
    return [intro, ""] + table(["method", "t_rel %", "r_rel °/100 m", "ATE m", "ms a frame"], rows) + [
        "", source_line(folder, run)]


def real_drive_table() -> list[str]:
    """Real KITTI raw drive 0009 (validation only): per-frame RPE and ATE of the three methods."""
    folder = "raw-0009"
    metrics = {m: read_json(RESULTS / folder / m / "metrics.json")["sequences"]["09"] for m in METHODS}
    timing = {m: read_json(RESULTS / folder / m / "timing.json") for m in METHODS}
    cols = (("rpe_trans_mean", 3), ("rpe_rot_mean", 3), ("ate_rmse", 3))
    best = {k: dict(zip(METHODS, best_of([metrics[m][k] for m in METHODS], d))) for k, d in cols}
    kiss = metrics["kiss-icp"]
    rows = [[LABELS[m]] + [bold_if(fmt(metrics[m][k], d), best[k][m]) for k, d in cols]
            + [f"{metrics[m]['rpe_trans_mean'] / kiss['rpe_trans_mean']:.2f} / "
               f"{metrics[m]['rpe_rot_mean'] / kiss['rpe_rot_mean']:.2f}", f"{timing[m]['ms_per_frame_median']:.1f}"]
            for m in METHODS]
    first = metrics["dvlo"]
    run = run_info(folder, "1 thread")
    intro = (f"KITTI raw 2011_09_26_drive_0009, frames 0-{first['frames'] - 1} ({first['path_length']:.0f} m, real, "
             "not motion-compensated; validation only, never trained on):")
    return [intro, ""] + table(["method", "RPE m a frame", "RPE ° a frame", "ATE m", "RPE ÷ KISS-ICP's (t / r)",
                                "ms a frame"], rows) + ["", source_line(folder, run)]


def test_table() -> list[str]:
    """The test set of 2026-12-18 (50-56): the shipped checkpoint, with --align, and KISS-ICP, evaluated once for it.
    Each shipped checkpoint has its own folder; the earlier ones stay as the record of their one evaluation."""
    return odometry_table(SHIPPED_TEST, TEST, raw=False)


def latency_table() -> list[str]:
    """`benchmarks/latency.py --json`: the streaming step of each network at the paper size, and KISS-ICP."""
    folder = "latency"
    lat = read_json(RESULTS / folder / "latency.json")
    rows = [[name, fmt(r["median_ms"], 1), fmt(r["p90_ms"], 1), fmt(r["median_cpu_ms"], 1),
             "-" if r["gflop"] is None else fmt(r["gflop"], 2), fmt(r.get("floor_ms"), 1), f"{r['peak_rss_mib']:.0f}"]
            for name, r in lat["rows"].items()]
    threads = lat["threads"]
    run = run_info(folder, f"{threads} thread{'s' * (threads != 1)}")
    intro = (f"Batch 1, {lat['config']} config, fresh weights (seed 0), {lat['frames']} timed frames after "
             f"{lat['warmup']} warm-up, the DVLO rows interleaved frame by frame; on {lat['device']}. The floor is "
             f"the row's matrix products and convolutions at the host's matmul rate:")
    first = [f"{name}: {', '.join(f'{t:.1f}' for t in times)} s" for name, times in (lat["compile_s"] or {}).items()]
    compiled = ["", f"The first three frames of each added row (the compile): {'; '.join(first)}."] if first else []
    return [intro, ""] + table(["method", "median ms a frame", "p90 ms", "median CPU ms", "GFLOP a frame",
                                "floor ms", "peak RSS MiB"], rows) + compiled + ["", source_line(folder, run)]


def _benchmark_run() -> dict:
    return read_json(RESULTS / "benchmark-run.json")


def _bench_source(run: dict, files: str) -> str:
    return (f"`dvlo benchmark` ({run['command_note']}); {run['host']}, 1 thread, {run['date']}, commit "
            f"{run['commit']}. Raw output: {files}.")


def variants_table() -> list[str]:
    """What each ablation checkpoint is: its config, the epoch and step kept, validation per epoch."""
    rows = []
    for v in VARIANTS:
        run = REPO / "training" / "ablations" / v
        cfg = read_json(run / "config.json")
        model, train = cfg["model"], cfg["train"]
        epochs = validation_epochs(run)
        epoch, step, _ = min(epochs, key=lambda e: e[2])  # the trainer keeps the lowest validation t_rel
        lof = "-" if model["modality"] == "lidar-only" or model["local_fusion"] == "none" else model["local_fusion"]
        gof = "-" if model["modality"] == "lidar-only" or model["global_fusion"] == "none" else model["global_fusion"]
        per_epoch = " / ".join(bold_if(f"{e[2]:.1f}", e[0] == epoch) for e in epochs)
        rows.append([f"`{v}`", model["modality"], lof, gof, f"{len(epochs)} ({epochs[-1][1]})",
                     f"epoch {epoch}, step {step}", per_epoch])
        if train["batch_size"] != 8 or train["seed"] != 0 or train["val"] != ["07"]:
            raise ValueError(f"{run}: not the setup the README describes")
    header = ["variant", "modality", "Local Fuser", "Global Fuser", "epochs trained (steps)", "checkpoint kept",
              "validation t_rel % on 07, by epoch"]
    return table(header, rows) + [
        "", "From `training/ablations/NAME/`: `config.json` (the setup) and `log.csv` (validation after each epoch; "
        "`best.pt` holds the epoch with the lowest, in bold)."]


def ablation_accuracy_table() -> list[str]:
    """The paper's tables 1, 5 and 6 in one: t_rel per sequence, the means, and the step time in two runs."""
    tables = md_tables(RESULTS / "benchmark-tables.md")
    acc = by_variant(tables["Table 1: accuracy per sequence (none)"])
    time1 = by_variant(tables["Runtime (none)"])
    time2 = by_variant(md_tables(RESULTS / "runtime-rerun.md")["Runtime (none)"])
    rows = []
    for v in VARIANTS + ("kiss-icp",):
        r = acc[v]
        rows.append([f"`{v}`" if v != "kiss-icp" else "KISS-ICP"] + [r[f"{s} t_rel [%]"] for s, _ in HELD_OUT]
                    + [r["Mean t_rel [%]"], r["Mean r_rel [°/100m]"], r["Mean ATE [m]"],
                       time1[v]["ms/frame median"], time2[v]["ms/frame median"]])
    header = (["variant"] + [f"{s} {p}" for s, p in HELD_OUT]
              + ["mean t_rel %", "mean r_rel °/100 m", "mean ATE m", "ms a frame, run 1", "run 2"])
    run = _benchmark_run()
    return table(header, rows) + ["", _bench_source(
        run, "[docs/results/benchmark-tables.md](docs/results/benchmark-tables.md) (accuracy; run 1: all 200 "
        "frames) and [docs/results/runtime-rerun.md](docs/results/runtime-rerun.md) (run 2: the first 50 frames of "
        "each sequence)")]


def degradation_table() -> list[str]:
    t = by_variant(md_tables(RESULTS / "degradation.md")["Sensor degradation (mean over 21, 22, 23, 24)"])
    kinds = (("none", "none"), ("camera-black", "camera black"), ("camera-overexposed", "camera over-exposed"),
             ("lidar-32", "LiDAR 32 beams"), ("lidar-16", "LiDAR 16 beams"))
    rows = [[f"`{v}`" if v != "kiss-icp" else "KISS-ICP"] + [t[v][f"{k} t_rel [%]"] for k, _ in kinds]
            for v in ("fused", "lidar-only", "kiss-icp")]
    run = _benchmark_run()
    return table(["variant"] + [label for _, label in kinds], rows) + ["", _bench_source(
        run, "[docs/results/degradation.md](docs/results/degradation.md)")]


def flow_table() -> list[str]:
    """Scene flow on held-out simulated sequence 02: zero flow. The two trained fusions have no raw output (their
    2026-12-13 numbers, in `flow-sim/reported-2026-12-13.json`, stay out of the README until they are rerun)."""
    folder = "flow-sim"
    zero = read_json(RESULTS / folder / "zero" / "metrics.json")

    def row(name: str, m: dict) -> list[str]:
        return [name, fmt(m["epe2d"], 2), f"{100 * m['acc1px']:.2f} %", fmt(m["epe3d"], 3), fmt(m["epe3d_noc"], 3),
                f"{100 * m['acc05']:.2f} %"]

    run = run_info(folder, "1 thread")
    return table(["predictor", "EPE2D px", "ACC1px", "EPE3D m", "EPE3D noc m", "ACC.05"], [row("zero flow", zero)]) + [
        "", f"Zero flow: {source_line(folder, run)}"]


TABLES = {  # in the README's order
    "test": test_table,
    "odometry": odometry_table,
    "real-0009": real_drive_table,
    "demo": demo_table,
    "latency": latency_table,
    "variants": variants_table,
    "ablation-accuracy": ablation_accuracy_table,
    "degradation": degradation_table,
    "flow": flow_table,
}


# ---- the documents' blocks -------------------------------------------------------------------------------------

BLOCK = re.compile(r"^<!-- results:(?P<name>[a-z0-9-]+) -->\n(?P<body>.*?)^<!-- /results:(?P=name) -->$",
                   re.MULTILINE | re.DOTALL)


def render(name: str) -> str:
    return "\n".join(TABLES[name]()) + "\n"


def blocks(text: str) -> dict[str, str]:
    """{name: body} of every marked block of a document (the body ends with its last newline)."""
    found: dict[str, str] = {}
    for m in BLOCK.finditer(text):
        if m["name"] in found:
            raise ValueError(f"block {m['name']!r} appears twice")
        found[m["name"]] = m["body"]
    return found


def rewrite(text: str) -> str:
    def sub(m: re.Match) -> str:
        if m["name"] not in TABLES:
            raise ValueError(f"unknown results block {m['name']!r}")
        return f"<!-- results:{m['name']} -->\n{render(m['name'])}<!-- /results:{m['name']} -->"

    return BLOCK.sub(sub, text)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    mode = ap.add_mutually_exclusive_group()
    mode.add_argument("--write", action="store_true", help="rewrite the marked blocks of README.md and MODEL_CARD.md")
    mode.add_argument("--check", action="store_true", help="exit 1 where a marked block differs from the raw files")
    args = ap.parse_args(argv)
    if not (args.write or args.check):
        for name in TABLES:
            print(f"<!-- results:{name} -->\n{render(name)}<!-- /results:{name} -->\n")
        return 0
    stale = []
    for doc in DOCUMENTS:
        path = REPO / doc
        text = path.read_text()
        new = rewrite(text)
        if new != text:
            if args.write:
                path.write_text(new)
                print(f"rewrote {doc}")
            else:
                stale += [f"{doc}: {n}" for n, body in blocks(text).items() if body != render(n)]
    for s in stale:
        print(f"differs from the raw output: {s}", file=sys.stderr)
    return 1 if stale else 0


if __name__ == "__main__":
    sys.exit(main())
