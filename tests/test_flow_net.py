"""The scene-flow network's parts: ops against brute force, the parallel space, shapes, gradients, detach rule."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from dvlo.flow.config import FlowNetConfig
from dvlo.flow.loss import flow_loss, loss_3d
from dvlo.flow.network import FlowCollate, SceneFlowNet
from dvlo.flow.ops import (ParallelSpace, backward_warp, correlation, fps_order, fps_torch, gather, idw_interpolate,
                           knn, knn_bruteforce, pixel_uv)
from dvlo.flow.sample import FlowSample

H, W, N = 64, 192, 512


pytestmark = pytest.mark.usefixtures("one_thread")


def synthetic_sample(seed: int = 0, h: int = H, w: int = W, n: int = N, name: str = "syn") -> FlowSample:
    """A rigidly moving random scene seen by a pinhole camera: consistent points, 3D and 2D flow."""
    r = np.random.default_rng(seed)
    f = 120.0
    K = np.array([[f, 0, (w - 1) / 2], [0, f, (h - 1) / 2], [0, 0, 1.0]])
    u, v, z = r.uniform(0, w - 1, n), r.uniform(0, h - 1, n), r.uniform(4, 25, n)
    pc1 = np.stack([(u - K[0, 2]) * z / f, (v - K[1, 2]) * z / f, z], 1).astype(np.float32)
    t = np.array([0.3, -0.05, -0.5], np.float32) * (1 + 0.2 * seed)
    flow3d = np.tile(t, (n, 1))
    u2, v2, z2 = r.uniform(0, w - 1, n), r.uniform(0, h - 1, n), r.uniform(4, 25, n)
    pc2 = np.stack([(u2 - K[0, 2]) * z2 / f, (v2 - K[1, 2]) * z2 / f, z2], 1).astype(np.float32)
    img1 = (r.random((h, w, 3)) * 255).astype(np.uint8)
    img2 = np.roll(img1, 2, axis=1)
    flow2d = np.zeros((h, w, 2), np.float32)
    flow2d[..., 0] = 2.0
    return FlowSample(name, img1, img2, pc1, pc2, flow3d.astype(np.float32), np.zeros(n, bool), flow2d,
                      np.ones((h, w), bool), np.zeros((h, w), bool), K)


def tiny(**kw) -> FlowNetConfig:
    return FlowNetConfig.tiny(**kw)


# ---------------------------------------------------------------------------------------------------- ops
def test_knn_equals_brute_force():
    g = torch.Generator().manual_seed(0)
    q, r = torch.randn(2, 50, 3, generator=g), torch.randn(2, 300, 3, generator=g)
    idx = knn(q, r, 16)
    ref = knn_bruteforce(q, r, 16)
    d = lambda i: (gather(r, i) - q[:, :, None]).norm(dim=-1)  # noqa: E731
    assert idx.shape == (2, 50, 16)
    torch.testing.assert_close(d(idx), d(ref))  # same distances (ties could reorder equal ones)
    assert (idx == ref).float().mean() > 0.99


def test_fps_prefixes_nested_and_exact():
    pts = np.random.default_rng(1).normal(size=(600, 3)).astype(np.float32)
    order = fps_order(pts, 300)
    assert order[0] == 0 and len(set(order.tolist())) == 300
    np.testing.assert_array_equal(order, fps_torch(torch.from_numpy(pts), 300).numpy())  # the exact FPS order
    assert np.array_equal(fps_order(pts, 75), order[:75])  # the coarser level is a prefix of the finer one
    # FPS property: each new point is the farthest from those chosen before it
    d = np.linalg.norm(pts[:, None] - pts[order[:10]][None], axis=-1).min(1)
    assert np.isclose(d.max(), np.linalg.norm(pts[order[10]] - pts[order[:10]], axis=-1).min())


def test_correlation_equals_brute_force_loop():
    g = torch.Generator().manual_seed(2)
    f1, f2 = torch.randn(1, 5, 6, 7, generator=g), torch.randn(1, 5, 6, 7, generator=g)
    r = 2
    c = correlation(f1, f2, r)
    assert c.shape == (1, 25, 6, 7)
    for y in range(6):
        for x in range(7):
            for dy in range(-r, r + 1):
                for dx in range(-r, r + 1):
                    yy, xx = y + dy, x + dx
                    want = (f1[0, :, y, x] * f2[0, :, yy, xx]).mean() if 0 <= yy < 6 and 0 <= xx < 7 else 0.0
                    assert torch.isclose(c[0, (dy + r) * 5 + dx + r, y, x], torch.as_tensor(want), atol=1e-6)


def test_backward_warp_by_an_integer_shift():
    x = torch.arange(40.0).view(1, 1, 5, 8)
    flow = torch.zeros(1, 2, 5, 8)
    flow[:, 0] = 1.0
    out = backward_warp(x, flow)
    torch.testing.assert_close(out[..., :-1], x[..., 1:])
    assert (out[..., -1] == 0).all()


def test_convex_upsampling_of_a_constant_flow_is_constant_times_4():
    from dvlo.flow.branch2d import ConvexUpsampler

    torch.manual_seed(0)
    up = ConvexUpsampler(8)
    flow = torch.tensor([1.5, -0.75]).view(1, 2, 1, 1).expand(2, 2, 5, 7)
    out = up(flow, torch.randn(2, 8, 5, 7))
    assert out.shape == (2, 2, 20, 28)
    torch.testing.assert_close(out, torch.tensor([6.0, -3.0]).view(1, 2, 1, 1).expand_as(out))


def test_idw_interpolation_reproduces_values_at_the_points_and_constants():
    g = torch.Generator().manual_seed(3)
    ref = torch.randn(1, 40, 3, generator=g)
    vals = torch.randn(1, 4, 40, generator=g)
    torch.testing.assert_close(idw_interpolate(ref, ref, vals), vals, atol=1e-5, rtol=0)
    const = torch.ones(1, 2, 40)
    torch.testing.assert_close(idw_interpolate(torch.randn(1, 9, 3, generator=g), ref, const), torch.ones(1, 2, 9))


def test_parallel_space_round_trip_and_flow_back_to_metres():
    s = synthetic_sample()
    K = torch.from_numpy(s.K).float()[None]
    p = torch.from_numpy(s.pc1)[None].double()
    space = ParallelSpace(K.double(), (H, W))
    q = space.to_space(p)
    torch.testing.assert_close(space.to_metric(q), p)
    # x' follows the spec: u·s_w − (W'−1)/2, W' = round(W/32) = 6, s_w = 5/191; z' = (f·ln z + 1)·min(s_w, s_h)
    u = pixel_uv(p, K.double())[..., 0]
    torch.testing.assert_close(q[..., 0], u * 5 / 191 - 2.5)
    torch.testing.assert_close(q[..., 2], (120 * torch.log(p[..., 2]) + 1) * min(5 / 191, 1 / 63))
    flow = torch.from_numpy(s.flow3d)[None].double()
    f_space = space.to_space(p + flow) - q
    torch.testing.assert_close(space.flow_to_metric(p, q, f_space), flow)
    off = ParallelSpace(K, (H, W), enabled=False)
    assert off.to_space(p) is p


# ------------------------------------------------------------------------------------------------ network
@pytest.fixture(scope="module")
def batch():
    return lambda cfg: FlowCollate(cfg)([synthetic_sample(0), synthetic_sample(1)])


@pytest.mark.parametrize("fusion", ["dvlo", "camliflow"])
def test_shapes_and_no_nan(batch, fusion):
    cfg = tiny(fusion=fusion)
    torch.manual_seed(0)
    net = SceneFlowNet(cfg)
    x = batch(cfg)
    assert x.image1.shape == (2, 3, 64, 192) and x.fps1.shape == (2, N // 2)
    out = net(x)
    assert [tuple(f.shape) for f in out.flow2d] == [(2, 2, H, W)] * 5
    assert [tuple(f.shape) for f in out.flow3d] == [(2, N, 3)] + [(2, N // k, 3) for k in (4, 8, 16, 32)]
    assert all(torch.isfinite(f).all() for f in out.flow2d + out.flow3d)
    for idx, k in zip(out.index3d[1:], (4, 8, 16, 32)):  # levels are prefixes of one FPS order
        torch.testing.assert_close(idx, x.fps1[:, : N // k])


def test_resized_inputs_give_outputs_at_the_original_size():
    cfg = tiny(image_scale=0.5)
    x = FlowCollate(cfg)([synthetic_sample(0, h=100, w=250)])
    assert x.image_hw == (50, 125) and x.image1.shape[2:] == (64, 128)
    torch.testing.assert_close(x.K[0, 0, 0], torch.tensor(60.0))
    out = SceneFlowNet(cfg)(x)
    assert out.flow2d[0].shape == (1, 2, 100, 250)


def _grads(net):
    return {n: (None if p.grad is None else float(p.grad.abs().sum())) for n, p in net.named_parameters()}


@pytest.mark.parametrize("fusion,detach", [("dvlo", False), ("dvlo", True), ("camliflow", True)])
def test_every_parameter_gets_a_gradient(batch, fusion, detach):
    cfg = tiny(fusion=fusion, detach_2d_into_local_fuser=detach)
    torch.manual_seed(0)
    net = SceneFlowNet(cfg)
    x = batch(cfg)
    loss, _ = flow_loss(net(x), x, cfg)
    loss.backward()
    missing = [n for n, g in _grads(net).items() if not g]
    assert not missing, missing


def test_detach_rule_3d_loss_reaches_the_local_fuser_but_not_the_2d_encoder(batch):
    for detach in (True, False):
        cfg = tiny(detach_2d_into_local_fuser=detach)
        torch.manual_seed(0)
        net = SceneFlowNet(cfg)
        x = batch(cfg)
        loss3d, _ = loss_3d(net(x), x, cfg.loss_weights)
        loss3d.backward()
        g = _grads(net)
        enc2d = [v for n, v in g.items() if n.startswith("branch2d.encoder.")]
        local = [v for n, v in g.items() if ".local.fuser." in n]
        assert local and all(v for v in local), "the Local Fuser must learn from the 3D loss"
        if detach:
            assert all(not v for v in enc2d), "with detach on, the 3D loss must not reach the 2D encoder"
        else:
            assert all(v for v in enc2d), "with detach off, the 3D loss reaches the 2D encoder"


def test_region_folds_follow_the_spec_table():
    from dvlo.flow.fusion import RegionLocalFuser

    f = RegionLocalFuser("cluster", 8, (18, 15))
    table = {(144, 240): (8, 16), (72, 120): (4, 8), (36, 60): (2, 4), (18, 30): (1, 2), (9, 15): (1, 1)}
    assert {hw: f.fold(hw) for hw in table} == table


def test_param_groups_split_2d_and_3d():
    net = SceneFlowNet(tiny())
    groups = net.param_groups()
    names = {id(p): n for n, p in net.named_parameters()}
    g3 = {names[id(p)] for p in groups["3d"]}
    g2 = {names[id(p)] for p in groups["2d"]}
    assert not g2 & g3 and len(g2) + len(g3) == len(names)
    assert any(n.startswith("branch3d.") for n in g3) and any(".local.fuser." in n for n in g3)
    assert all(not n.startswith("branch3d.") for n in g2) and any(".to2d_sk." in n for n in g2)


def test_config_round_trip_and_validation():
    cfg = FlowNetConfig.small(fusion="camliflow")
    assert FlowNetConfig.from_json(cfg.to_json()) == cfg
    assert FlowNetConfig().level_points == (4096, 2048, 1024, 512, 256)
    with pytest.raises(ValueError):
        FlowNetConfig(n_points=256)  # the coarsest level would have 8 points < k = 16
    with pytest.raises(ValueError):
        FlowNetConfig(fusion="bogus")
