"""`dvlo demo --frames N` end to end: the same steps as `make demo` (simulate, three odometries, evaluate, plot) on a
few frames, through the real command; what it prints and every file it says it wrote are checked."""

from __future__ import annotations

import contextlib
import io
import json
import math
from pathlib import Path

import numpy as np
import pytest

from conftest import assert_real_plot

pytestmark = pytest.mark.usefixtures("one_thread")

FRAMES = 4  # ~2 s a frame to simulate and ~1 s for the three methods, on one busy thread
# Written out, not read from dvlo.pipeline.COMPARED: a method dropped there must fail here.
METHODS = ["dvlo", "dvlo-align", "kiss-icp"]
SEQUENCE = "20"  # the demo's held-out sequence (dvlo.demo.DemoData)
# Summary fields that are None by definition on a drive this short: no 100 m segment for the KITTI metrics,
# and per-axis gains need more motion than a few frames give.
NONE_ALLOWED = {"t_rel", "r_rel", "t_gain", "r_gain", "host_steal"}


@pytest.fixture(scope="module")
def demo(tmp_path_factory) -> tuple[Path, str]:
    """One run of the command for all the checks below (it is the slow part: ~30 s on a loaded machine)."""
    from dvlo.cli import main

    out = tmp_path_factory.mktemp("demo") / "out"
    printed = io.StringIO()  # module scope: capsys is per test, so catch stdout here
    with contextlib.redirect_stdout(printed), pytest.raises(SystemExit) as exit_:
        main(["demo", "--out", str(out), "--frames", str(FRAMES), "--workers", "1"])
    assert exit_.value.code == 0, printed.getvalue()
    return out, printed.getvalue()


def numbers(tree, path: str = "") -> list[tuple[str, object]]:
    """Every leaf of a JSON tree that is a number or None, with its path."""
    if isinstance(tree, dict):
        return [leaf for k, v in tree.items() for leaf in numbers(v, f"{path}.{k}")]
    if isinstance(tree, list):
        return [leaf for i, v in enumerate(tree) for leaf in numbers(v, f"{path}[{i}]")]
    if tree is None or (isinstance(tree, (int, float)) and not isinstance(tree, bool)):
        return [(path, tree)]
    return []


def test_summary_names_the_three_methods_with_finite_numbers(demo):
    out, printed = demo
    summary = json.loads((out / "summary.json").read_text())
    assert summary["sequence"] == SEQUENCE
    assert list(summary["methods"]) == METHODS
    for m, s in summary["methods"].items():
        assert s["frames"] == FRAMES and s["method"] == m
        assert s["ate_rmse"] is not None and s["ms_per_frame_median"] > 0, (m, s)
        leaves = numbers(s)
        assert len(leaves) > 20  # the metrics and the timing, not an empty shell
        for path, v in leaves:
            if v is None:
                assert path.split(".")[-1].split("[")[0] in NONE_ALLOWED, (m, path)
            else:
                assert math.isfinite(v), (m, path, v)
    # The printed table: a row per method, its ATE and ms/frame finite numbers; t_rel and r_rel, which need a
    # 100 m segment, print as "-" (never "nan").
    rows = {line.split()[0]: line.split() for line in printed.splitlines()[1:] if line.split()[:1] and
            line.split()[0] in METHODS}
    assert list(rows) == METHODS, printed
    for m, cells in rows.items():
        assert cells[1] == cells[2] == "-", cells
        ate, ms = float(cells[3]), float(cells[4])
        assert math.isfinite(ate) and math.isfinite(ms) and ms > 0, cells
        assert ate == pytest.approx(summary["methods"][m]["ate_rmse"], abs=1e-3)
    for name in ("summary.json", "demo.png", *(f"{m}/{SEQUENCE}.txt" for m in METHODS)):
        assert str(out / name) in printed, name


def test_figure_is_a_real_plot(demo):
    out, _ = demo
    assert_real_plot(out / "demo.png", min_hw=(400, 800))  # 13 × 6.5 in at 110 dpi: 715 × 1430


@pytest.mark.parametrize("method", METHODS)
def test_trajectory_is_kitti_format_from_identity(demo, method):
    out, _ = demo
    lines = (out / method / f"{SEQUENCE}.txt").read_text().splitlines()
    assert len(lines) == FRAMES  # as many poses as frames asked, not the full demo sequence
    poses = np.array([[float(v) for v in line.split()] for line in lines])
    assert poses.shape == (FRAMES, 12) and np.isfinite(poses).all()
    np.testing.assert_allclose(poses[0].reshape(3, 4), np.eye(4)[:3], atol=1e-9)
    # Real motion, not a copy of frame 0: the simulated car drives forward about a metre a frame.
    assert np.linalg.norm(poses[-1].reshape(3, 4)[:, 3]) > 0.5
