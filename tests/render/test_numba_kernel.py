"""The compiled kernel's own machinery: both ways of evaluating alpha, the depth order,
the parallel binning, and exactness against the torch reference on real data."""

import numpy as np
import pytest
import torch

from gaussdet.io.gsplat_npz import load_gsplat_test_npz
from gaussdet.render import _numba, isolated_group_weights, rasterize, scene_tensors
from gaussdet.render._project import sh_to_color
from gaussdet.render.view import camera_tensors
from tests.render import oracle
from tests.render.test_rasterize import random_scene, to_t


def _fast_flags(t, W, H, eps2d, ts=16):
    """For every (tile, Gaussian) pair: does the kernel use the factorised alpha?"""
    means, quats, scales, opac = (x.numpy() for x in t[:4])
    n = len(means)
    prj, depths, _, tiles, ok = _numba.project(means, quats, scales, opac, t[5].numpy(), t[6].numpy(), W, H, eps2d,
                                               0.01, 1e10, ts, np.empty((n, _numba.REC)), np.empty((n, 4), np.int32))
    order = _numba.depth_order(depths, ok)
    rec, rtiles = np.empty((len(order), _numba.REC)), np.empty((len(order), 4), np.int32)
    ids = np.empty(_numba.records(prj, tiles, order, np.zeros((n, 0)), depths, False, rec, rtiles), np.int32)
    tw = (W + ts - 1) // ts
    start = _numba.bin_tiles(rtiles, tw, tw * ((H + ts - 1) // ts), 2, ids)
    L, Cb = np.zeros(ts), np.zeros(ts)
    flags = []
    for tile in range(len(start) - 1):
        x_lo, y_lo = (tile % tw) * ts, (tile // tw) * ts
        for k in ids[start[tile]:start[tile + 1]]:
            _, _, py0, py1 = _numba._box(rec[k, 0], rec[k, 1], rec[k, 6], rec[k, 7], x_lo, x_lo + ts, y_lo, y_lo + ts)
            if py1 > py0:
                flags.append(_numba._pair_setup(rec, k, x_lo, y_lo, ts, py0 - y_lo, min(py1, H) - y_lo, L, Cb)[0])
    return np.array(flags)


def test_factorised_and_direct_alpha_both_match_the_oracle(monkeypatch):
    """Tiny Gaussians with almost no dilation have conics of ~1e3: their factors would
    overflow, so those pairs take the direct per-pixel exp; the others the factorised one."""
    monkeypatch.setenv("GAUSSDET_CPU_BACKEND", "numba")
    means, quats, scales, opac, colors, vm, K, W, H = random_scene(11, n=150, W=40, H=36, dense=True)
    scales[::2] = 0.002
    eps2d = 1e-3
    t = to_t(means, quats, scales, opac, colors, vm, K)
    flags = _fast_flags(t, W, H, eps2d)
    assert flags.sum() > 100 and (~flags).sum() >= 10  # both paths are exercised
    ref = oracle.render(means, quats, scales, opac, colors, vm, K, W, H, eps2d=eps2d)
    out = rasterize(*t, W, H, eps2d=eps2d)
    np.testing.assert_allclose(out.colors.numpy(), ref[0], atol=1e-9)
    np.testing.assert_allclose(out.max_weight.numpy(), ref[2], atol=1e-9)
    np.testing.assert_allclose(out.sum_weight.numpy(), ref[3], atol=1e-9)
    groups = np.random.default_rng(2).integers(0, 5, len(means))
    ref_g = oracle.render(means, quats, scales, opac, colors, vm, K, W, H, groups=groups, eps2d=eps2d)
    gw = isolated_group_weights(t[0], t[1], t[2], t[3], torch.as_tensor(groups), t[5], t[6], W, H, eps2d=eps2d)
    np.testing.assert_allclose(gw.max_weight.numpy(), ref_g[2], atol=1e-9)
    np.testing.assert_allclose(gw.sum_weight.numpy(), ref_g[3], atol=1e-9)


def test_depth_order_is_a_stable_float64_sort():
    rng = np.random.default_rng(0)
    d = rng.uniform(1.0, 4.0, 5000)
    d[100:200] = d[100]  # exact ties: by index
    d[300:400] = d[300] + rng.integers(0, 3, 100) * 1e-12  # same float32 value, distinct float64
    ok = rng.random(5000) > 0.2
    order = _numba.depth_order(d, ok)
    idx = np.flatnonzero(ok)
    expected = idx[np.lexsort((idx, d[idx]))]
    np.testing.assert_array_equal(order, expected)
    assert len(_numba.depth_order(d, np.zeros(5000, bool))) == 0


def test_binning_in_parallel_chunks_gives_the_sequential_lists():
    rng = np.random.default_rng(1)
    v, tw, th = 3000, 9, 7
    x0 = rng.integers(0, tw, v)
    y0 = rng.integers(0, th, v)
    rtiles = np.stack([x0, np.minimum(x0 + rng.integers(1, 4, v), tw), y0,
                       np.minimum(y0 + rng.integers(1, 4, v), th)], 1).astype(np.int32)
    m = int(((rtiles[:, 1] - rtiles[:, 0]) * (rtiles[:, 3] - rtiles[:, 2])).sum())
    i1 = np.empty(m, np.int32)
    s1 = _numba.bin_tiles(rtiles, tw, tw * th, 1, i1)
    with pytest.raises(ValueError, match="one slot per"):
        _numba.bin_tiles(rtiles, tw, tw * th, 1, np.empty(m - 1, np.int32))
    for chunks in (2, 5):
        i = np.full(m, -1, np.int32)
        s = _numba.bin_tiles(rtiles, tw, tw * th, chunks, i)
        np.testing.assert_array_equal(s, s1)
        np.testing.assert_array_equal(i, i1)
    for t in (0, 17, 40):  # each tile lists its records in order, once each
        lst = i1[s1[t]:s1[t + 1]]
        tx, ty = t % tw, t // tw
        hit = np.flatnonzero((rtiles[:, 0] <= tx) & (tx < rtiles[:, 1]) & (rtiles[:, 2] <= ty) & (ty < rtiles[:, 3]))
        np.testing.assert_array_equal(lst, hit)


def test_garden_view_matches_the_torch_reference_in_float64(fixtures):
    """The real fixture at full size (111,785 Gaussians, 648x420): the compiled kernel and
    the torch reference agree in float64, plain and isolated."""
    g, cams = load_gsplat_test_npz(fixtures / "gsplat_garden" / "test_garden.npz", seed=0)
    st = scene_tensors(g)
    vm, K = camera_tensors(cams[0])
    W, H = cams[0].width, cams[0].height
    t = [x.double() for x in (st.means, st.quats, st.scales, st.opacities)]
    c = sh_to_color(st.sh.double(), t[0], torch.linalg.inv(vm.double())[:3, 3])
    groups = torch.as_tensor(np.random.default_rng(0).integers(0, 40, len(g)))
    out = {}
    for be in ("numba", "torch"):
        r = rasterize(*t, c, vm.double(), K.double(), W, H, backend=be)
        i = isolated_group_weights(*t, groups, vm.double(), K.double(), W, H, min_weight=0.2, backend=be)
        out[be] = (r, i)
    (rn, i_n), (rt, it) = out["numba"], out["torch"]
    np.testing.assert_allclose(rn.colors.numpy(), rt.colors.numpy(), atol=1e-6)
    np.testing.assert_allclose(rn.alphas.numpy(), rt.alphas.numpy(), atol=1e-6)
    np.testing.assert_allclose(rn.max_weight.numpy(), rt.max_weight.numpy(), atol=1e-6)
    np.testing.assert_allclose(rn.sum_weight.numpy(), rt.sum_weight.numpy(), atol=1e-4)
    assert torch.equal(rn.radii, rt.radii)
    above = (it.max_weight > 0.2) | (i_n.max_weight > 0.2)
    assert above.sum() > 10_000
    np.testing.assert_allclose(i_n.max_weight[above].numpy(), it.max_weight[above].numpy(), atol=1e-6)


def test_tiles_larger_than_the_kernel_supports_are_refused():
    means, quats, scales, opac, colors, vm, K, W, H = random_scene(0, n=10)
    with pytest.raises(ValueError, match="tile_size=64"):
        rasterize(*to_t(means, quats, scales, opac, colors, vm, K), W, H, tile_size=64, backend="numba")


def test_results_never_share_the_reused_working_arrays(monkeypatch):
    """The kernel reuses its working arrays from view to view: what one call returned must
    survive the next call (a larger scene, then a smaller one)."""
    from gaussdet.render.rasterize import release_scratch

    monkeypatch.setenv("GAUSSDET_CPU_BACKEND", "numba")
    a = to_t(*random_scene(12, n=200, dense=True))
    b = to_t(*random_scene(13, n=80))
    groups = torch.as_tensor(np.random.default_rng(0).integers(0, 4, 200))
    ra = rasterize(*a[:7], 32, 32)
    ia = isolated_group_weights(a[0], a[1], a[2], a[3], groups, a[5], a[6], 32, 32)
    keep = [x.clone() for x in (ra.colors, ra.alphas, ra.max_weight, ra.sum_weight, ra.means2d, ia.max_weight)]
    rasterize(*b[:7], 32, 32)
    isolated_group_weights(b[0], b[1], b[2], b[3], groups[:80], b[5], b[6], 32, 32)
    for x, y in zip(keep, (ra.colors, ra.alphas, ra.max_weight, ra.sum_weight, ra.means2d, ia.max_weight)):
        assert torch.equal(x, y)
    release_scratch()
    again = rasterize(*a[:7], 32, 32)
    assert torch.equal(again.colors, ra.colors) and torch.equal(again.sum_weight, ra.sum_weight)
