"""The instance-feature optimiser steps only the rows a view sees, with dense Adam's
result (#25: at 1M Gaussians the dense step was half an iteration)."""

import numpy as np
import torch

from gaussdet.grouping.features import _LazyAdam


def test_lazy_adam_equals_dense_adam_on_sparse_rows():
    rng = np.random.default_rng(0)
    n, d, steps, lr = 300, 8, 400, 2.5e-3
    f0 = torch.as_tensor(rng.normal(0, 0.01, (n, d)), dtype=torch.float32)
    dense = torch.nn.Parameter(f0.clone())
    opt = torch.optim.Adam([dense], lr=lr, eps=1e-15)
    lazy = f0.clone()
    lz = _LazyAdam(n, d, lr, steps)
    for t in range(1, steps + 1):
        # a view sees a fifth of the rows; some rows only rarely, some never
        rows = torch.as_tensor(np.sort(rng.choice(n - 20, n // 5, replace=False)))
        g = torch.as_tensor(rng.normal(0, 1e-3, (len(rows), d)), dtype=torch.float32)
        full = torch.zeros(n, d)
        full[rows] = g
        opt.zero_grad()
        dense.grad = full
        opt.step()
        lz.step(lazy, rows, g, t)
    lz.finish(lazy, steps)
    diff = (lazy - dense.detach()).abs().max().item()
    moved = (dense.detach() - f0).abs().max().item()
    assert moved > 0.1  # it really trained
    assert diff < 1e-5 * max(1.0, moved), (diff, moved)
    assert torch.equal(lazy[-20:], f0[-20:])  # never seen: untouched, as in dense Adam


def _dense_level_loss(F, ids, d, d_coarse, d_fine, gen, hard):
    """LaGa's loss written out with one-hot [HW, K] matrices (the formulation before #25)."""
    valid = ids >= 0
    K = int(ids.max()) + 1
    onehot = torch.zeros(F.shape[0], K)
    onehot[valid.nonzero()[:, 0], ids[valid]] = 1.0

    def cos(dd):
        Fl = torch.nn.functional.normalize(F[:, :dd], dim=-1)
        P = torch.nn.functional.normalize(onehot.T @ Fl, dim=-1)
        return Fl @ P.T

    c = cos(d)
    cpos = torch.minimum(c, cos(d_coarse)) if d_coarse else c
    cneg = torch.maximum(c, cos(d_fine)) if d_fine else c
    size = onehot.sum(0)
    pos = ((cpos * onehot).sum(0) / size.clamp_min(1)).mean()
    rate = size / (F.shape[0] - size).clamp_min(1)
    sample = (torch.rand(c.shape, generator=gen) < rate[None, :]).float()
    negmask = torch.clamp(sample + (c.detach() > hard).float(), max=1.0) * (1.0 - onehot)
    neg = ((torch.relu(cneg) * negmask).sum(0) / negmask.sum(0).clamp_min(1)).mean()
    return -pos + neg


def test_gathered_loss_equals_the_one_hot_formulation():
    from gaussdet.grouping.features import _level_loss

    rng = np.random.default_rng(0)
    for trial in range(3):
        F0 = torch.as_tensor(rng.normal(size=(900, 32)), dtype=torch.float32)
        ids = torch.as_tensor(rng.integers(-1, 17, 900))
        for d, dc, df in [(32, 24, None), (24, 16, 32), (16, None, 24), (32, None, None)]:
            got = []
            for fn in (_dense_level_loss, _level_loss):
                F = F0.clone().requires_grad_()
                loss = fn(F, ids, d, dc, df, torch.Generator().manual_seed(trial), 0.5)
                loss.backward()
                got.append((loss.item(), F.grad))
            assert abs(got[0][0] - got[1][0]) < 1e-5
            assert (got[0][1] - got[1][1]).abs().max() < 1e-6


def test_compiled_segment_normalize_matches_torch():
    from gaussdet.grouping.features import segment_normalize

    rng = np.random.default_rng(1)
    x0 = torch.as_tensor(rng.normal(size=(500, 32)), dtype=torch.float32)
    x0[3, :16] = 0.0  # a zero segment: torch's clamp branch
    g = torch.as_tensor(rng.normal(size=(500, 32)), dtype=torch.float32)
    for single in (False, True):
        bounds = (0, 32) if single else (0, 16, 24, 32)
        a = x0.clone().requires_grad_()
        ref = torch.cat([torch.nn.functional.normalize(a[:, lo:hi], dim=-1) for lo, hi in zip(bounds[:-1], bounds[1:])], 1)
        (ref * g).sum().backward()
        b = x0.clone().requires_grad_()
        out = segment_normalize(b, single)
        (out * g).sum().backward()
        assert torch.allclose(out, ref, atol=1e-6)
        assert torch.allclose(b.grad, a.grad, rtol=1e-4, atol=1e-5)
        assert torch.allclose(segment_normalize(x0.double(), single).float(), ref.detach(), atol=1e-6)  # torch path


def test_training_gives_the_same_bits_twice():
    """Same inputs and seed, same features: no step may depend on thread timing (the
    backward of x[idx] with repeated indices did, on the CPU)."""
    from gaussdet.grouping.features import FeatureConfig, train_instance_features
    from gaussdet.grouping.weights import ViewWeights

    rng = np.random.default_rng(3)
    n, hw, nnz = 2000, 12000, 60000  # above torch's parallel grain: a thread-dependent sum would show
    weights, targets = [], []
    for _ in range(3):
        rows = rng.integers(0, hw, nnz)
        cols = rng.integers(0, n, nnz)
        W = torch.sparse_coo_tensor(np.stack([rows, cols]), rng.uniform(0.01, 0.5, nnz), (hw, n),
                                    check_invariants=False).float()
        weights.append(ViewWeights(W))
        targets.append({lv: rng.integers(-1, k, hw) for lv, k in (("s", 30), ("m", 12), ("l", 5))})
    runs = [train_instance_features(range(n), weights, targets, ["s", "m", "l"], FeatureConfig(iterations=12),
                                    progress=False)[0] for _ in range(2)]
    assert torch.equal(runs[0], runs[1])


def test_row_kernels_on_threads_give_the_bits_of_one_block(monkeypatch):
    """Adam's rows and the segment normalisation run on blocks of rows from several
    threads at LeRF scale; a row's bits must not depend on the blocks or the threads."""
    from gaussdet.grouping import features
    from gaussdet.grouping.features import FeatureConfig, train_instance_features
    from gaussdet.grouping.weights import ViewWeights
    from gaussdet.utils.jit import row_blocks

    assert row_blocks(10, 4) == [(0, 10)]  # small: one block
    assert row_blocks(100_000, 4, min_rows=30_000) == [(0, 33333), (33333, 66666), (66666, 100000)]
    rng = np.random.default_rng(5)
    n, hw, nnz = 3000, 4000, 30000
    weights, targets = [], []
    for _ in range(3):
        W = torch.sparse_coo_tensor(np.stack([rng.integers(0, hw, nnz), rng.integers(0, n, nnz)]),
                                    rng.uniform(0.01, 0.5, nnz), (hw, n), check_invariants=False).float()
        weights.append(ViewWeights(W))
        targets.append({lv: rng.integers(-1, k, hw) for lv, k in (("s", 20), ("m", 8), ("l", 4))})

    def train():
        return train_instance_features(range(n), weights, targets, ["s", "m", "l"], FeatureConfig(iterations=10),
                                       progress=False)[0]

    one = train()
    calls = []
    blocks = lambda m: calls.append(m) or row_blocks(m, 4, min_rows=97)  # noqa: E731
    monkeypatch.setattr(features, "_blocks", blocks)
    monkeypatch.setattr(features, "_threads", lambda: 4)
    assert torch.equal(train(), one)
    assert calls and max(calls) >= 4 * 97  # the threaded path ran, on several blocks


def test_view_weights_compaction_is_torch_s_entry_for_entry():
    """ViewWeights builds its compacted CSR and transpose with counting sorts: the same
    crow / col / values as torch's unique + coalesce route, on random and edge patterns."""
    from gaussdet.grouping.weights import ViewWeights

    rng = np.random.default_rng(3)

    def torch_route(W):
        rows, cols = W.indices()
        ucols, local = torch.unique(cols, sorted=True, return_inverse=True)
        Wc = torch.sparse_coo_tensor(torch.stack([rows, local]), W.values(), (W.shape[0], len(ucols)), check_invariants=True)
        return ucols, Wc.coalesce().to_sparse_csr(), Wc.t().coalesce().to_sparse_csr()

    def same(a, b):
        return a.shape == b.shape and all(torch.equal(x, y) for x, y in (
            (a.crow_indices(), b.crow_indices()), (a.col_indices(), b.col_indices()), (a.values(), b.values())))

    for n_rows, n_cols, nnz in ((50, 300, 900), (7, 5, 0), (1, 1, 1), (40, 2000, 30)):
        idx = torch.as_tensor(np.stack([rng.integers(0, n_rows, nnz), rng.integers(0, n_cols, nnz)]))
        W = torch.sparse_coo_tensor(idx, torch.as_tensor(rng.random(nnz)), (n_rows, n_cols), check_invariants=True).coalesce()
        vw = ViewWeights(W)
        ucols, Wc, Wt = torch_route(W)
        assert torch.equal(vw.cols, ucols) and same(vw.W, Wc) and same(vw.Wt, Wt)
        f = torch.randn(n_cols, 4, dtype=torch.float64, requires_grad=True)
        vw.render(f).sum().backward()
        np.testing.assert_allclose(f.grad.numpy(), torch.sparse.mm(W.t(), torch.ones(n_rows, 4, dtype=torch.float64)).numpy())
