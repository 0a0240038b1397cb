"""Shared test fixtures: the real KITTI data the repository carries (data/kitti) and a CLI runner that sees exit codes."""

from __future__ import annotations

import importlib.util
import shutil
from dataclasses import dataclass
from pathlib import Path
from types import ModuleType

import numpy as np
import pytest
from hypothesis import settings

from dvlo.data.calib import Calib
from dvlo.data.kitti import KittiOdometryWriter, read_image, read_scan

# The machine is shared and busy: per-example deadlines would only measure load, not correctness.
settings.register_profile("dvlo", deadline=None, max_examples=60)
settings.load_profile("dvlo")

REPO = Path(__file__).resolve().parents[1]
REAL_DATA = REPO / "data" / "kitti"
RAW_MINI = REAL_DATA / "raw-mini"
RAW_DATE = RAW_MINI / "2011_09_26"
RAW_DRIVE = "2011_09_26_drive_0013_sync"
ODOM_POSES = REAL_DATA / "odometry-poses"


def load_script(name: str, folder: str = "scripts") -> ModuleType:
    """FOLDER/NAME.py as a module (scripts/ and benchmarks/ are not packages)."""
    spec = importlib.util.spec_from_file_location(name, REPO / folder / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="session")
def real_data() -> Path:
    if not REAL_DATA.is_dir():
        pytest.fail(f"real test data not found at {REAL_DATA} (the repository carries it; is the clone complete?)")
    return REAL_DATA


@pytest.fixture(scope="module")
def one_thread():
    """Torch on one thread for a module: exact, order-fixed reductions, and no OpenMP oversubscription when the
    machine is shared (use with `pytestmark = pytest.mark.usefixtures("one_thread")`)."""
    import torch

    old = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(old)


@dataclass
class CliResult:
    code: int
    out: str
    err: str


@pytest.fixture
def run_cli(capsys):
    """Run `dvlo ARGS...` in-process through the real entry point; returns exit code, stdout, stderr."""
    from dvlo.cli import main

    def run(*args: str) -> CliResult:
        capsys.readouterr()
        try:
            main([str(a) for a in args])
            code = 0
        except SystemExit as e:
            code = e.code if isinstance(e.code, int) else (0 if e.code is None else 1)
        captured = capsys.readouterr()
        return CliResult(code, captured.out, captured.err)

    return run


def assert_real_plot(path: str | Path, min_hw: tuple[int, int] = (300, 400), max_hw: tuple[int, int] = (4000, 6000)):
    """The file is a PNG that decodes, of a sane size, and holds a drawing: many colours (lines, text, antialiasing)
    and no single colour over 98 % of it (a blank or flat canvas fails both). Returns the pixels [H, W, 3] uint8."""
    import numpy as np
    from PIL import Image

    with Image.open(path) as im:
        assert im.format == "PNG", im.format
        px = np.asarray(im.convert("RGB"))
    h, w, _ = px.shape
    assert min_hw[0] <= h <= max_hw[0] and min_hw[1] <= w <= max_hw[1], (h, w)
    packed = (px[..., 0].astype(np.uint32) << 16) | (px[..., 1].astype(np.uint32) << 8) | px[..., 2]  # [H, W]
    _, counts = np.unique(packed, return_counts=True)
    assert len(counts) > 16, f"{len(counts)} colours"
    assert counts.max() < 0.98 * h * w, f"one colour covers {counts.max() / (h * w):.1%}"
    return px


def assert_clean_error(result: CliResult, *fragments: str) -> None:
    """The bad-input contract: exit 2, one line on stderr naming the problem, no traceback."""
    assert_one_line_exit(result, 2, *fragments)


def assert_one_line_exit(result: CliResult, code: int, *fragments: str) -> None:
    """Exit `code`, one line on stderr holding every fragment, no traceback."""
    assert result.code == code, (result.code, result.out, result.err)
    lines = [l for l in result.err.strip().splitlines() if l.strip()]
    assert len(lines) == 1, result.err
    assert "Traceback" not in result.err
    for f in fragments:
        assert f in lines[0], (f, lines[0])


# KITTI sequence 00's P2 and Tr (spec simulator.md).
P2 = np.array([[718.856, 0, 607.1928, 45.38225], [0, 718.856, 185.2157, -0.1130887], [0, 0, 1, 0.003779761]])
TR = np.eye(4)
TR[:3, :] = [
    [4.276802385584e-04, -9.999672484946e-01, -8.084491683471e-03, -1.198459927713e-02],
    [-7.210626507497e-03, 8.081198471645e-03, -9.999413164504e-01, -5.403984729748e-02],
    [9.999738645903e-01, 4.859485810390e-04, -7.206933692422e-03, -2.921968648686e-01],
]
CALIB = Calib(P0=P2 * [1, 1, 1, 0], P1=P2 * [1, 1, 1, 0] + [[0, 0, 0, -386.1448], [0, 0, 0, 0], [0, 0, 0, 0]], P2=P2, P3=P2, Tr=TR)


@pytest.fixture(scope="session")
def sequence_template(tmp_path_factory, real_data):
    """A 5-frame odometry sequence made of the real raw scans and images (poses: 1 m steps forward)."""
    root = tmp_path_factory.mktemp("template") / "kitti"
    writer = KittiOdometryWriter(root, "00")
    raw = RAW_DATE / RAW_DRIVE
    for i in range(5):
        scan = read_scan(raw / "velodyne_points" / "data" / f"{i:010d}.bin")
        image = read_image(raw / "image_02" / "data" / f"{i:010d}.png")
        writer.write_frame(i, scan, image)
    poses = np.tile(np.eye(4), (5, 1, 1))
    poses[:, 2, 3] = np.arange(5.0)
    writer.write_meta(CALIB, np.arange(5) * 0.1, poses)
    return root


@pytest.fixture
def sequence_root(sequence_template, tmp_path):
    """A fresh copy per test, so each may damage it."""
    return shutil.copytree(sequence_template, tmp_path / "kitti")
