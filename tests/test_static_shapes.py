"""Static shapes (`DVLO.set_static_shapes`): the same numbers as the default path, with shapes that do not depend on
the frame, on real KITTI raw frames and on simulated ones."""

from __future__ import annotations

from unittest import mock

import numpy as np
import pytest
import torch
from conftest import RAW_DATE, RAW_DRIVE
from torch.utils._python_dispatch import TorchDispatchMode

from dvlo.model import DVLO, DVLOConfig
from dvlo.model.inputs import batch_frames, range_image_inputs

pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.fixture(scope="module")
def real_frames(real_data):
    from dvlo.data.kitti_raw import KittiRawDrive

    drive = KittiRawDrive(RAW_DATE, RAW_DRIVE)
    return drive.calib, [(drive.scan(i), drive.image(i)) for i in (0, 1, 4)]


@pytest.fixture(scope="module")
def sim_frames(tmp_path_factory):
    from dvlo.data.kitti import KittiOdometrySequence
    from dvlo.sim import SimConfig, simulate_sequence

    root = tmp_path_factory.mktemp("sim")
    simulate_sequence(root, "00", SimConfig(frames=3, seed=31), progress=False)
    seq = KittiOdometrySequence(root, "00")
    return seq.calib, [(seq.scan(i), seq.image(i)) for i in range(3)]


def _model(config: DVLOConfig) -> DVLO:
    torch.manual_seed(0)
    return DVLO(config).eval()


def _poses(model: DVLO, calib, frames) -> list[np.ndarray]:
    cfg = model.config
    batches = [batch_frames([s], [im], calib, cfg) for s, im in frames]
    with torch.no_grad():
        feats = [model.encode(b) for b in batches]
        return [model.estimate(f1, f0).matrix[0].double().numpy() for f0, f1 in zip(feats, feats[1:])]


@pytest.mark.parametrize("which", ["real_frames", "sim_frames"])
@pytest.mark.parametrize("config", [DVLOConfig.paper(), DVLOConfig.small(), DVLOConfig.small(local_fusion="attention")],
                         ids=["paper", "small", "small-attention"])
def test_static_poses_equal_the_default_path(which, config, request):
    calib, frames = request.getfixturevalue(which)
    model = _model(config)
    default = _poses(model, calib, frames)
    static = _poses(model.set_static_shapes(True), calib, frames)
    for a, b in zip(default, static):
        assert np.abs(a[:3, 3] - b[:3, 3]).max() < 1e-5  # m
        assert np.abs(a[:3, :3] - b[:3, :3]).max() < 1e-5  # rotation entries: rad to first order


class _ShapeLog(TorchDispatchMode):
    """Records the output shape of every aten op run under it."""

    def __init__(self):
        super().__init__()
        self.shapes: list[tuple] = []

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        out = func(*args, **(kwargs or {}))
        self.shapes.extend(tuple(t.shape) for t in (out if isinstance(out, (tuple, list)) else [out])
                           if isinstance(t, torch.Tensor))
        return out


def _shapes_seen(model: DVLO, calib, frame) -> list[tuple]:
    """The shape of every op's output while one frame is encoded and estimated against itself, after the range
    image (whose input is the scan, of any size)."""
    batch = batch_frames([frame[0]], [frame[1]], calib, model.config)
    grid = range_image_inputs(batch, model.config)
    with torch.no_grad(), mock.patch("dvlo.model.dvlo._range_image", lambda *_: grid), _ShapeLog() as log:
        f = model.encode(batch)
        model.estimate(f, f)
    return log.shapes


def test_static_shapes_do_not_depend_on_the_frame(real_frames):
    """Two real frames with different point counts, valid pixels and fusable pixels: with static shapes every module
    sees the same shapes; by default (valid-centre compaction, fusable-only centres) they differ."""
    calib, frames = real_frames
    model = _model(DVLOConfig.small())
    thin = (frames[1][0][::3], frames[1][1])  # a third of the points: fewer valid and fusable pixels
    _shapes_seen(model, calib, frames[0])  # the first frame also builds the cached neighbour tables
    assert _shapes_seen(model, calib, frames[0]) != _shapes_seen(model, calib, thin)
    model.set_static_shapes(True)
    assert _shapes_seen(model, calib, frames[0]) == _shapes_seen(model, calib, thin)


def test_static_training_step_gives_the_same_loss_and_gradients(real_frames):
    calib, frames = real_frames
    results = []
    for static in (False, True):
        model = _model(DVLOConfig.small()).train().set_static_shapes(static)
        src = batch_frames([frames[1][0], frames[2][0]], [frames[1][1], frames[2][1]], calib, model.config)
        tgt = batch_frames([frames[0][0], frames[1][0]], [frames[0][1], frames[1][1]], calib, model.config)
        torch.manual_seed(1)  # the same random neighbours in both
        loss, _ = model.compute_loss(model(src, tgt), torch.eye(4).expand(2, 4, 4))
        loss.backward()
        results.append((loss.detach(), [p.grad.clone() for p in model.parameters()]))
    (l0, g0), (l1, g1) = results
    torch.testing.assert_close(l1, l0, rtol=1e-5, atol=1e-6)
    # Each gradient within 0.5 % of its norm: the two paths sum in different orders (every centre against the valid
    # ones), and through BatchNorm's training statistics that reaches 0.06 % on the AMD EPYC host (0.01 % on the
    # Intel Xeon); a centre masked wrongly moves a gradient by percents.
    for a, b in zip(g0, g1):
        assert (b - a).norm() <= 5e-3 * a.norm() + 1e-8, ((b - a).norm(), a.norm())


def test_compiled_streaming_gives_the_eager_poses_without_recompiling(real_frames):
    """`Odometry(compile=...)` traces the static-shape network once: five real frames (replayed 0 1 4 1 0, so every
    scan and its fusable pixels differ from the last) give the eager poses, and only the first two frames compile
    (encode, then estimate). The "eager" backend runs dynamo's captured graphs as they are: our side (tracing,
    guards, static shapes) in seconds; inductor's code generation is torch's."""
    from torch._dynamo.utils import counters

    from dvlo.odometry import Odometry

    calib, frames = real_frames
    order = [frames[i] for i in (0, 1, 2, 1, 0)]
    torch._dynamo.reset()
    counters.clear()
    eager = Odometry(_model(DVLOConfig.small()), calib)
    traced = Odometry(_model(DVLOConfig.small()), calib, compile="eager")
    graphs = []
    for scan, image in order:
        np.testing.assert_allclose(traced.step(scan, image), eager.step(scan, image), atol=1e-5)
        graphs.append(counters["stats"]["unique_graphs"])
    assert traced._encode is not traced.model.encode and eager._encode == eager.model.encode  # compile=False: eager
    assert graphs[0] > 0 and graphs[2:] == [graphs[1]] * 3  # nothing recompiled after the first estimate


def test_compiled_code_is_cached_on_disk(tmp_path):
    """inductor's compiled code goes to ~/.cache/dvlo/inductor (here XDG_CACHE_HOME), and a second process finds it
    there instead of generating it again."""
    import os
    import subprocess
    import sys

    code = ("import torch; from torch._dynamo.utils import counters; from dvlo.compiled import compile_static; "
            "f = compile_static(lambda x: torch.sin(x) * 2 + 1); f(torch.ones(8)); "
            "print(counters['inductor']['fxgraph_cache_hit'])")
    env = {k: v for k, v in os.environ.items() if k != "TORCHINDUCTOR_CACHE_DIR"} | {"XDG_CACHE_HOME": str(tmp_path)}
    runs = [subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=600)
            for _ in range(2)]
    assert [r.returncode for r in runs] == [0, 0], runs[0].stderr[-2000:] + runs[1].stderr[-2000:]
    assert any((tmp_path / "dvlo" / "inductor").rglob("*.py"))  # the generated code is there
    assert [int(r.stdout.split()[-1]) for r in runs] == [0, 1]  # generated by the first, read by the second
