"""The compiled CPU kernel's results do not depend on the number of threads."""

import numba
import numpy as np
import torch

from gaussdet.render import isolated_group_weights, rasterize
from tests.render.test_rasterize import random_scene, to_t


def test_same_bits_whatever_the_number_of_threads(monkeypatch):
    """A batch worker declaring 1 CPU must give the bits of a 2-thread run: the compiled
    kernel adds the per-Gaussian weight sums in tile order, not per thread."""
    monkeypatch.setenv("GAUSSDET_CPU_BACKEND", "numba")

    means, quats, scales, opac, colors, vm, K, W, H = random_scene(7, n=400, W=96, H=80, dense=True)
    t = to_t(means, quats, scales, opac, colors, vm, K)
    groups = torch.as_tensor(np.random.default_rng(1).integers(0, 9, len(means)))
    before = numba.get_num_threads()
    outs = []
    try:
        for n in sorted({1, numba.config.NUMBA_NUM_THREADS}):
            numba.set_num_threads(n)
            r = rasterize(*t, W, H, tile_size=8)
            g = isolated_group_weights(t[0], t[1], t[2], t[3], groups, t[5], t[6], W, H, tile_size=8)
            outs.append([x.numpy().tobytes() for x in (r.colors, r.sum_weight, r.max_weight, g.sum_weight)])
    finally:
        numba.set_num_threads(before)
    assert all(o == outs[0] for o in outs)


def test_pixel_weights_same_whatever_the_threads_and_buffer_size(monkeypatch):
    """The pixel weights come from per-thread buffers sized from the last view: the same
    coalesced matrix with 1 or 2 threads, and when the buffers start too small (the
    second pass) or large, against the torch reference's entries."""
    import importlib

    raster = importlib.import_module("gaussdet.render.rasterize")
    from gaussdet.render import pixel_weights

    means, quats, scales, opac, colors, vm, K, W, H = random_scene(8, n=400, W=96, H=80, dense=True)
    t = to_t(means, quats, scales, opac, colors, vm, K)
    ref = pixel_weights(t[0], t[1], t[2], t[3], t[5], t[6], W, H, min_weight=1e-3, backend="torch")
    before = numba.get_num_threads()
    outs = []
    try:
        for n in sorted({1, numba.config.NUMBA_NUM_THREADS}):
            numba.set_num_threads(n)
            for per_pixel in (0.0, 1000.0):  # a cap of 4096 triplets: too few here; then ample
                monkeypatch.setattr(raster, "_PAIRS_PER_PIXEL", [per_pixel])
                Wm = pixel_weights(t[0], t[1], t[2], t[3], t[5], t[6], W, H, min_weight=1e-3, backend="numba")
                assert Wm.is_coalesced()
                outs.append((Wm.indices().numpy().tobytes(), Wm.values().numpy().tobytes()))
    finally:
        numba.set_num_threads(before)
    assert Wm.values().numel() > 4096 * numba.config.NUMBA_NUM_THREADS  # the small buffers did overflow
    assert all(o == outs[0] for o in outs)
    assert torch.equal(Wm.indices(), ref.indices())
    np.testing.assert_allclose(Wm.values().numpy(), ref.values().numpy(), atol=1e-12)
