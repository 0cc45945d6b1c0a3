import numpy as np
import pytest
import torch

from gaussdet.render import isolated_group_weights, pixel_weights, rasterize
from gaussdet.render._raster import build_rows, composite
from gaussdet.render._project import RasterSettings, View, project
from tests.render import oracle


@pytest.fixture(autouse=True, params=["numba", "torch"])
def cpu_backend(request, monkeypatch):
    """Every test here runs on both CPU backends: the compiled kernel and the torch reference."""
    monkeypatch.setenv("GAUSSDET_CPU_BACKEND", request.param)
    return request.param


def random_scene(seed, n=120, W=32, H=32, dense=False):
    rng = np.random.default_rng(seed)
    spread = 0.6 if dense else 1.2  # dense: Gaussians pile up so pixels reach the T stop
    means = np.stack([rng.uniform(-spread, spread, n), rng.uniform(-spread, spread, n), rng.uniform(-0.8, 0.8, n)], 1)
    quats = rng.normal(size=(n, 4))
    scales = rng.uniform(0.02, 0.25 if dense else 0.15, (n, 3))
    opac = rng.uniform(0.05, 1.0, n)
    if dense:
        opac[: n // 2] = rng.uniform(0.9, 1.0, n // 2)  # makes pixels saturate (T stop)
    colors = rng.uniform(0, 1, (n, 3))
    vm = np.eye(4)
    vm[2, 3] = 4.0  # camera at z=-4 looking +z
    K = np.array([[40.0, 0, W / 2 + 0.3], [0, 42.0, H / 2 - 0.2], [0, 0, 1]])
    return means, quats, scales, opac, colors, vm, K, W, H


def to_t(*arrs):
    return [torch.as_tensor(a, dtype=torch.float64) for a in arrs]


@pytest.mark.parametrize("seed,dense,tile", [(0, False, 16), (1, True, 16), (2, True, 8), (3, False, 4)])
def test_matches_bruteforce_oracle(seed, dense, tile):
    means, quats, scales, opac, colors, vm, K, W, H = random_scene(seed, dense=dense)
    ref_img, ref_alpha, ref_max, ref_sum = oracle.render(means, quats, scales, opac, colors, vm, K, W, H)
    out = rasterize(*to_t(means, quats, scales, opac, colors, vm, K), W, H, tile_size=tile)
    np.testing.assert_allclose(out.colors.numpy(), ref_img, atol=1e-5)
    np.testing.assert_allclose(out.alphas.numpy(), ref_alpha, atol=1e-5)
    np.testing.assert_allclose(out.max_weight.numpy(), ref_max, atol=1e-5)
    np.testing.assert_allclose(out.sum_weight.numpy(), ref_sum, atol=1e-5)
    assert ref_alpha.max() > 0.5  # the scene is not empty
    if dense:
        assert (ref_alpha > 1 - 2e-4).any()  # some pixels hit the T stop


def test_alpha_max_parameter_is_used():
    means, quats, scales, opac, colors, vm, K, W, H = random_scene(4, n=60, dense=True)
    opac[:20] = 0.9999  # the clamp only matters where o exp(-sigma) > 0.99
    ref = oracle.render(means, quats, scales, opac, colors, vm, K, W, H, alpha_max=0.999)
    out = rasterize(*to_t(means, quats, scales, opac, colors, vm, K), W, H, alpha_max=0.999)
    np.testing.assert_allclose(out.colors.numpy(), ref[0], atol=1e-5)
    out99 = rasterize(*to_t(means, quats, scales, opac, colors, vm, K), W, H, alpha_max=0.99)
    assert np.abs(out99.colors.numpy() - ref[0]).max() > 1e-4


def test_isolated_groups_equal_each_group_alone():
    means, quats, scales, opac, colors, vm, K, W, H = random_scene(5, n=150, dense=True)
    groups = np.random.default_rng(0).integers(0, 7, len(means))
    ref = oracle.render(means, quats, scales, opac, colors, vm, K, W, H, groups=groups)
    t = to_t(means, quats, scales, opac, colors, vm, K)
    gw = isolated_group_weights(t[0], t[1], t[2], t[3], torch.as_tensor(groups), t[5], t[6], W, H)
    np.testing.assert_allclose(gw.max_weight.numpy(), ref[2], atol=1e-5)
    np.testing.assert_allclose(gw.sum_weight.numpy(), ref[3], atol=1e-5)
    # ... and each group rendered alone with the plain renderer gives the same weights.
    for g in range(7):
        sel = groups == g
        alone = rasterize(*to_t(means[sel], quats[sel], scales[sel], opac[sel], colors[sel], vm, K), W, H)
        np.testing.assert_allclose(gw.max_weight.numpy()[sel], alone.max_weight.numpy(), atol=1e-5)
        np.testing.assert_allclose(gw.sum_weight.numpy()[sel], alone.sum_weight.numpy(), atol=1e-5)
    # Occlusion matters: the full-scene weights differ from the isolated ones.
    full = rasterize(*t, W, H)
    assert (gw.sum_weight - full.sum_weight).abs().max() > 1e-2


@pytest.mark.parametrize("min_weight", [0.2, 0.5])
def test_isolated_groups_min_weight_keeps_weights_above_it_exact(min_weight):
    means, quats, scales, opac, colors, vm, K, W, H = random_scene(6, n=200, dense=True)
    groups = np.random.default_rng(1).integers(0, 3, len(means))  # few groups: deep rows
    ref = oracle.render(means, quats, scales, opac, colors, vm, K, W, H, groups=groups)
    t = to_t(means, quats, scales, opac, colors, vm, K)
    above = ref[2] > min_weight
    assert above.sum() > 20 and (~above).sum() > 20
    gw = isolated_group_weights(t[0], t[1], t[2], t[3], torch.as_tensor(groups), t[5], t[6], W, H,
                                min_weight=min_weight, tile_size=8)
    # Small chunks (as in big scenes) so that stopped pixels really skip later Gaussians.
    proj = project(View(t[0], t[1], t[2], t[3], t[5], t[6], W, H, RasterSettings()))
    rows = build_rows(proj, W, H, 8, group_ids=torch.as_tensor(groups))
    small = composite(rows, proj, W, H, 8, None, 0.99, per_pixel=False, budget=64 * 2, t_stop=min_weight)
    for mw, sw in ((gw.max_weight.numpy(), gw.sum_weight.numpy()), (small.max_weight.numpy(), small.sum_weight.numpy())):
        np.testing.assert_allclose(mw[above], ref[2][above], atol=1e-5)
        assert (mw[~above] <= min_weight + 1e-6).all()
        assert (sw <= ref[3] + 1e-6).all()  # weight is only ever lost, after the stop
    assert (ref[3] - small.sum_weight.numpy()).max() > 1e-3  # pixels did stop early


def test_pixel_weights_reproduce_feature_render():
    means, quats, scales, opac, colors, vm, K, W, H = random_scene(6, n=100)
    t = to_t(means, quats, scales, opac, colors, vm, K)
    feats = torch.randn(len(means), 5, dtype=torch.float64)
    Wm = pixel_weights(t[0], t[1], t[2], t[3], t[5], t[6], W, H)
    assert Wm.shape == (W * H, len(means))
    out = rasterize(t[0], t[1], t[2], t[3], feats, t[5], t[6], W, H)
    np.testing.assert_allclose(torch.sparse.mm(Wm, feats).reshape(H, W, 5).numpy(), out.colors.numpy(), atol=1e-10)
    # autograd through the sparse weights: d(sum F)/d f_i = accumulated weight of i
    f = feats.clone().requires_grad_(True)
    torch.sparse.mm(Wm, f).sum().backward()
    np.testing.assert_allclose(f.grad[:, 0].numpy(), out.sum_weight.numpy(), atol=1e-10)


def test_float32_close_to_float64_and_background_and_depth():
    means, quats, scales, opac, colors, vm, K, W, H = random_scene(7)
    t64 = to_t(means, quats, scales, opac, colors, vm, K)
    t32 = [x.float() for x in t64]
    bg = torch.tensor([0.2, 0.4, 0.6])
    o64 = rasterize(*t64, W, H, background=bg.double(), render_depth=True)
    o32 = rasterize(*t32, W, H, background=bg, render_depth=True)
    assert o32.colors.dtype == torch.float32
    np.testing.assert_allclose(o32.colors.numpy(), o64.colors.numpy(), atol=1e-4)
    T = 1 - o64.alphas
    ref = oracle.render(means, quats, scales, opac, colors, vm, K, W, H)[0] + T.numpy()[..., None] * bg.numpy()
    np.testing.assert_allclose(o64.colors.numpy(), ref, atol=1e-5)
    # depth = sum w z: check against rendering z as a feature
    z = (torch.as_tensor(means) @ torch.as_tensor(vm[:3, :3]).T + torch.as_tensor(vm[:3, 3]))[:, 2:3]
    oz = rasterize(t64[0], t64[1], t64[2], t64[3], z, t64[5], t64[6], W, H)
    np.testing.assert_allclose(o64.depths.numpy(), oz.colors[..., 0].numpy(), atol=1e-9)


def test_behind_camera_and_empty_scene():
    means, quats, scales, opac, colors, vm, K, W, H = random_scene(8, n=10)
    means[:, 2] = -10.0  # all behind the camera
    out = rasterize(*to_t(means, quats, scales, opac, colors, vm, K), W, H)
    assert float(out.alphas.abs().max()) == 0.0
    assert int(out.radii.abs().max()) == 0
    z = [np.zeros((0, 3)), np.zeros((0, 4)), np.zeros((0, 3)), np.zeros(0), np.zeros((0, 3))]
    out = rasterize(*to_t(*z, vm, K), W, H)
    assert out.colors.shape == (H, W, 3) and float(out.alphas.max()) == 0.0


@pytest.mark.parametrize("grouping", ["singletons", "mixed"])
def test_isolated_groups_many_small_groups_and_edge_tiles(grouping):
    # 30x27 is not a multiple of the tile size: edge tiles have pixels outside the image.
    means, quats, scales, opac, colors, vm, K, W, H = random_scene(9, n=90, W=30, H=27, dense=True)
    n = len(means)
    if grouping == "singletons":
        groups = np.arange(n)  # every (tile, group) row holds one Gaussian
    else:
        groups = np.where(np.arange(n) % 3 == 0, np.arange(n), n + np.arange(n) % 4)
    ref = oracle.render(means, quats, scales, opac, colors, vm, K, W, H, groups=groups)
    t = to_t(means, quats, scales, opac, colors, vm, K)
    for tile in (8, 16):
        gw = isolated_group_weights(t[0], t[1], t[2], t[3], torch.as_tensor(groups), t[5], t[6], W, H, tile_size=tile)
        np.testing.assert_allclose(gw.max_weight.numpy(), ref[2], atol=1e-5)
        np.testing.assert_allclose(gw.sum_weight.numpy(), ref[3], atol=1e-5)
    plain = oracle.render(means, quats, scales, opac, colors, vm, K, W, H)
    out = rasterize(*t, W, H, tile_size=8)
    np.testing.assert_allclose(out.colors.numpy(), plain[0], atol=1e-5)
    np.testing.assert_allclose(out.sum_weight.numpy(), plain[3], atol=1e-5)


def test_gsplat_backend_is_never_imported_on_cpu():
    import sys

    means, quats, scales, opac, colors, vm, K, W, H = random_scene(10, n=20)
    rasterize(*to_t(means, quats, scales, opac, colors, vm, K), W, H)  # backend="auto" on CPU tensors
    assert "gsplat" not in sys.modules

