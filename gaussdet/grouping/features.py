"""Contrastive instance features (LaGa, ``train_affinity_features.py``), trained on the CPU.

Each Gaussian carries a 32-d feature, nested by granularity: segments [16 | 8 | 8],
each L2-normalised before rendering; level s uses dims [:32], m [:24], l [:16]
(single-level scenes use one 32-d segment). Geometry (and opacity) stay frozen, so a
view's rendered features are ``F = W_v @ f`` with ``W_v`` the view's sparse blending
weights, computed once at the mask resolution: training is sparse matmuls.

Loss per view and level (LaGa): mask prototypes p_k = normalize(sum_{x in k} F(x));
cosine c_k(x); positive term -mean_{x in k} min(c_k, c~_k) with c~ on the next coarser
prefix; negative term mean ReLU(max(c_k, c^_k)) over a balanced random sample of
outside pixels plus every hard negative (c > 0.5), c^ on the next finer prefix; plus the
feature-norm regulariser (1 - mean ||F||)^2 (per level, divided by sqrt(#segments)).
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass

import numpy as np
import torch
from tqdm import tqdm

from gaussdet.errors import ConfigError, GaussDetError
from gaussdet.utils.jit import njit, row_blocks, run_blocks

warnings.filterwarnings("ignore", message=".*Sparse CSR tensor support is in beta.*")

LEVEL_PREFIX = {"s": 32, "m": 24, "l": 16}
SEGMENTS = (16, 8, 8)


@dataclass(frozen=True)
class FeatureConfig:
    iterations: int = 1500
    lr: float = 2.5e-3
    min_mask_pixels: int = 20  # at the mask resolution (LaGa: 400 at full resolution)
    hard_negative: float = 0.5
    single_level: bool = False
    min_weight: float = 1e-3  # blending weights below this are dropped from W_v
    seed: int = 0
    # Each step touches only the Gaussians its view sees (dense Adam's result, exactly up to
    # rounding); False: torch's dense Adam over all N, the reference (benchmarks/scale.py).
    sparse_step: bool = True

    def __post_init__(self):
        if self.iterations < 1:
            raise ConfigError(f"iterations must be >= 1, got {self.iterations}")
        if self.lr <= 0:
            raise ConfigError(f"lr must be > 0, got {self.lr}")


def segment_normalize(f: torch.Tensor, single_level: bool) -> torch.Tensor:
    """[N, 32] -> each segment (16 | 8 | 8, or one of 32) L2-normalised, as
    ``torch.nn.functional.normalize`` (x / max(||x||, 1e-12)) per segment; differentiable.
    Float32 CPU tensors take one compiled pass each way (at 1M Gaussians the torch ops
    were a fifth of a training step)."""
    bounds = (0, 32) if single_level else (0, 16, 24, 32)
    if f.dtype == torch.float32 and f.device.type == "cpu" and f.dim() == 2 and f.shape[1] == 32:
        return _SegmentNormalize.apply(f, bounds)
    parts = [torch.nn.functional.normalize(f[:, a:b], dim=-1) for a, b in zip(bounds[:-1], bounds[1:])]
    return parts[0] if len(parts) == 1 else torch.cat(parts, dim=1)


class _SegmentNormalize(torch.autograd.Function):
    @staticmethod
    def forward(ctx, f, bounds):
        x = f.detach().contiguous().numpy()
        y = np.empty_like(x)
        norms = np.empty((x.shape[0], len(bounds) - 1), np.float32)
        b = np.asarray(bounds, np.int64)
        run_blocks(_segnorm_fwd, [(x[i:j], b, y[i:j], norms[i:j]) for i, j in _blocks(len(x))], _threads())
        yt = torch.from_numpy(y)
        ctx.save_for_backward(yt, torch.from_numpy(norms))
        ctx.bounds = bounds
        return yt

    @staticmethod
    def backward(ctx, g):
        y, norms = ctx.saved_tensors
        gx = np.empty_like(y.numpy())
        g, y, norms, b = g.contiguous().numpy(), y.numpy(), norms.numpy(), np.asarray(ctx.bounds, np.int64)
        run_blocks(_segnorm_bwd, [(g[i:j], y[i:j], norms[i:j], b, gx[i:j]) for i, j in _blocks(len(g))], _threads())
        return torch.from_numpy(gx), None


@njit(nogil=True, error_model="numpy")
def _segnorm_fwd(x, bounds, y, norms):
    """y = x / max(||x||, eps) per segment [bounds[s], bounds[s+1]) of each row; norms: ||x||."""
    eps = np.float32(1e-12)
    for i in range(x.shape[0]):
        for s in range(bounds.shape[0] - 1):
            acc = np.float32(0.0)
            for d in range(bounds[s], bounds[s + 1]):
                acc += x[i, d] * x[i, d]
            nrm = np.float32(np.sqrt(acc))
            norms[i, s] = nrm
            inv = np.float32(1.0) / max(nrm, eps)
            for d in range(bounds[s], bounds[s + 1]):
                y[i, d] = x[i, d] * inv


@njit(nogil=True, error_model="numpy")
def _segnorm_bwd(g, y, norms, bounds, gx):
    """d(x / max(||x||, eps)): (g - y <g, y>) / ||x|| above eps, g / eps below (the clamp)."""
    eps = np.float32(1e-12)
    for i in range(g.shape[0]):
        for s in range(bounds.shape[0] - 1):
            nrm = norms[i, s]
            inv = np.float32(1.0) / max(nrm, eps)
            dot = np.float32(0.0)
            if nrm > eps:
                for d in range(bounds[s], bounds[s + 1]):
                    dot += g[i, d] * y[i, d]
            for d in range(bounds[s], bounds[s + 1]):
                gx[i, d] = (g[i, d] - y[i, d] * dot) * inv


def _threads() -> int:
    return torch.get_num_threads()  # gaussdet.utils.threads.set_threads sets torch's and numba's


def _blocks(n: int) -> list[tuple[int, int]]:
    """Row blocks of the per-row kernels: one a thread (each row's bits do not depend on it)."""
    return row_blocks(n, _threads())


def level_feature(f: torch.Tensor, level: str, single_level: bool) -> torch.Tensor:
    """A Gaussian's (or pixel's) feature at a level: segment-normalised prefix, normalised."""
    g = segment_normalize(f, single_level)
    d = 32 if single_level else LEVEL_PREFIX[level]
    return torch.nn.functional.normalize(g[:, :d], dim=-1)


class _LazyAdam:
    """Adam (torch's formula, betas 0.9/0.999) on the rows of [N, D] that a step's view
    sees, with the same result as dense Adam over all N rows.

    A row without a gradient at a step still moves in dense Adam: m and v decay by beta1
    and beta2 and the parameter takes lr * m_hat / (sqrt(v_hat) + eps). Those skipped
    steps are applied in closed form when the row is next seen (and at the end): after u
    zero steps from step s, the update is lr * m / sqrt(v) * (beta1 / sqrt(beta2))^u *
    sqrt(1 - beta2^(s+u)) / (1 - beta1^(s+u)), summed over u from a table (eps = 1e-15
    is below float32 resolution there; the terms fall below 1e-9 of the first after
    ``HORIZON`` steps). A dense step at 1M Gaussians was about half of an iteration."""

    HORIZON = 256

    def __init__(self, n: int, d: int, lr: float, steps: int, eps: float = 1e-15, betas=(0.9, 0.999)):
        self.lr, self.eps, (self.b1, self.b2) = lr, eps, betas
        self.m = np.zeros((n, d), np.float32)
        self.v = np.zeros((n, d), np.float32)
        self.last = np.zeros(n, np.int64)  # the step each row is up to date with
        t = np.arange(steps + self.HORIZON + 2, dtype=np.float64)
        c = np.zeros_like(t)
        c[1:] = np.sqrt(1 - self.b2 ** t[1:]) / (1 - self.b1 ** t[1:])
        r = self.b1 / np.sqrt(self.b2)
        u = np.arange(1, self.HORIZON + 1)
        # table[s, k] = sum_{j=1..k} r^j c[s + j], k <= HORIZON
        terms = r ** u[None, :] * c[np.arange(steps + 1)[:, None] + u[None, :]]
        self.table = np.concatenate([np.zeros((steps + 1, 1)), np.cumsum(terms, 1)], 1)
        kk = np.arange(steps + 1, dtype=np.float64)
        self.pow1 = self.b1 ** kk  # decay of m over k zero steps
        self.pow2 = self.b2 ** kk

    def _update(self, f: torch.Tensor, rows: torch.Tensor, grad: torch.Tensor | None, t: int) -> None:
        """Rows up to step t: the zero-gradient steps since each row's last, then (with
        ``grad``) step t itself, in one compiled pass over the rows."""
        g = np.zeros((0, f.shape[1]), np.float32) if grad is None else grad.detach().numpy()
        bc1, bc2 = 1 - self.b1 ** t, 1 - self.b2 ** t
        fn, r, has = f.numpy(), rows.numpy(), grad is not None
        rest = (t, has, self.lr, self.b1, self.b2, self.eps, bc1, np.sqrt(bc2), self.table, self.pow1, self.pow2,
                self.HORIZON)
        # rows are distinct: blocks of them update disjoint rows of f, m, v and last
        run_blocks(_adam_rows, [(fn, self.m, self.v, self.last, r[i:j], g[i:j] if has else g) + rest
                                for i, j in _blocks(len(r))], _threads())

    def step(self, f: torch.Tensor, rows: torch.Tensor, grad: torch.Tensor, t: int) -> None:
        """Step t (1-based) with ``grad`` [M, D] for ``rows`` [M] (distinct) of ``f``, in place."""
        self._update(f, rows, grad, t)

    def finish(self, f: torch.Tensor, t: int) -> None:
        """Bring every row up to step t (the last one)."""
        self._update(f, torch.arange(f.shape[0]), None, t)


@njit(nogil=True)
def _adam_rows(f, m, v, last, rows, grad, t, has_grad, lr, b1, b2, eps, bc1, sbc2, table, pow1, pow2, horizon):
    """_LazyAdam's update of ``rows`` in place (f, m, v float32 [N, D]; last int64 [N]):
    the skipped zero-gradient steps in closed form, then step t with grad [M, D]."""
    upto = t - 1 if has_grad else t
    D = f.shape[1]
    for j in range(rows.shape[0]):
        i = rows[j]
        k = upto - last[i]
        if k > 0:
            coef = lr * table[last[i], min(k, horizon)]
            p1, p2 = pow1[min(k, pow1.shape[0] - 1)], pow2[min(k, pow2.shape[0] - 1)]
            for d in range(D):
                mi, vi = np.float64(m[i, d]), np.float64(v[i, d])
                if vi > 0.0:
                    f[i, d] = np.float32(f[i, d] - coef * mi / math.sqrt(vi))
                m[i, d] = np.float32(mi * p1)
                v[i, d] = np.float32(vi * p2)
        if has_grad:
            for d in range(D):
                gd = grad[j, d]
                mi = np.float32(b1 * m[i, d] + (1.0 - b1) * gd)
                vi = np.float32(b2 * v[i, d] + (1.0 - b2) * gd * gd)
                m[i, d], v[i, d] = mi, vi
                f[i, d] = np.float32(f[i, d] - (lr / bc1) * mi / (math.sqrt(vi) / sbc2 + eps))
        last[i] = t if has_grad else upto


def _level_masks(seg: np.ndarray, layer: int, min_px: int) -> np.ndarray:
    """[h*w] local ids of masks with >= min_px pixels, re-indexed 0..k-1, else -1."""
    m = seg[layer].reshape(-1).astype(np.int64)
    valid = m >= 0
    if not valid.any():
        return np.full_like(m, -1)
    counts = np.bincount(m[valid])
    keep = counts >= min_px
    remap = np.full(len(counts), -1, np.int64)
    remap[keep] = np.arange(int(keep.sum()))
    out = np.full_like(m, -1)
    out[valid] = remap[m[valid]]
    return out


def _dedup_against_finer(coarse: np.ndarray, finer: np.ndarray, thr: float = 0.8) -> np.ndarray:
    """LaGa: drop a level's masks whose IoU with a finer-level mask is >= thr (unless all would go)."""
    kc = coarse.max() + 1
    kf = finer.max() + 1
    if kc <= 0 or kf <= 0:
        return coarse
    both = (coarse >= 0) & (finer >= 0)
    inter = np.bincount(coarse[both] * kf + finer[both], minlength=kc * kf).reshape(kc, kf)
    ac = np.bincount(coarse[coarse >= 0], minlength=kc)[:, None]
    af = np.bincount(finer[finer >= 0], minlength=kf)[None, :]
    iou = inter / np.maximum(ac + af - inter, 1)
    drop = (iou >= thr).any(1)
    if drop.all():
        return coarse
    remap = np.where(drop, -1, np.cumsum(~drop) - 1)
    out = np.where(coarse >= 0, remap[np.maximum(coarse, 0)], -1)
    return out


def prepare_targets(maskset, cameras, cfg: FeatureConfig, dedup: bool = True) -> tuple[list[dict], list[str]]:
    """Per view: {level: [h*w] local mask ids}; levels used.

    ``dedup`` drops a level's masks that repeat a finer level's (IoU >= 0.8), as LaGa
    does for training; clustering uses every mask (``dedup=False``), as LaGa's inference.
    """
    levels = ["default"] if cfg.single_level else ["s", "m", "l"]
    layers = {"default": 0, "s": 1, "m": 2, "l": 3}
    targets = []
    for cam in cameras:
        seg = maskset.maps[cam.name]
        t = {lv: _level_masks(seg, layers[lv], cfg.min_mask_pixels) for lv in levels}
        if dedup and not cfg.single_level:
            t["m"] = _dedup_against_finer(t["m"], t["s"])
            t["l"] = _dedup_against_finer(t["l"], t["m"])
        targets.append(t)
    for lv in levels:
        if all(t[lv].max() < 0 for t in targets):
            raise GaussDetError(f"level '{lv}' has no masks of at least {cfg.min_mask_pixels} pixels in any view",
                                maskset.source)
    return targets, levels


def _level_loss(F: torch.Tensor, ids: torch.Tensor, d: int, d_coarse: int | None, d_fine: int | None,
                gen: torch.Generator, hard: float) -> torch.Tensor | None:
    """LaGa's loss of one view and level (see the module docstring). The positive term
    needs each pixel's similarity to its own mask's prototype only, so it is gathered
    ([HW]) rather than taken from the [HW, K] matrix; the negative term needs the matrix."""
    valid = ids >= 0
    if not bool(valid.any()):
        return None
    K = int(ids.max()) + 1
    pix = valid.nonzero()[:, 0]
    own = ids[valid]

    # index_select, not x[idx]: the backward of advanced indexing accumulates repeated
    # indices in a thread-dependent order on the CPU (not the same bits twice); index_select's
    # backward (index_add) is deterministic.
    def parts(dd):
        Fl = torch.nn.functional.normalize(F[:, :dd], dim=-1)
        Fv = torch.index_select(Fl, 0, pix)
        P = torch.nn.functional.normalize(torch.zeros(K, dd).index_add(0, own, Fv), dim=-1)
        return Fl, P, (Fv * torch.index_select(P, 0, own)).sum(-1)  # [V]: each pixel against its own mask

    Fl, P, c_own = parts(d)
    c = Fl @ P.T  # [HW, K]
    if d_coarse:
        c_own = torch.minimum(c_own, parts(d_coarse)[2])
    if d_fine:
        Ff, Pf, _ = parts(d_fine)
        cneg = torch.maximum(c, Ff @ Pf.T)
    else:
        cneg = c
    size = torch.bincount(own, minlength=K).to(F.dtype)
    pos = (torch.zeros(K).index_add(0, own, c_own) / size.clamp_min(1)).mean()
    rate = size / (F.shape[0] - size).clamp_min(1)
    sample = torch.rand(c.shape, generator=gen) < rate[None, :]
    negmask = (sample | (c.detach() > hard)).to(F.dtype)
    negmask[pix, own] = 0.0  # only pixels outside the mask are its negatives
    neg = ((torch.relu(cneg) * negmask).sum(0) / negmask.sum(0).clamp_min(1)).mean()
    return -pos + neg


def train_instance_features(st, weights: list[torch.Tensor], targets: list[dict], levels: list[str],
                            cfg: FeatureConfig = FeatureConfig(), progress: bool = True) -> tuple[torch.Tensor, dict]:
    """Train [N, 32] instance features; returns (features, stats with the loss curve)."""
    n = len(st)
    gen = torch.Generator().manual_seed(cfg.seed)
    f = torch.randn(n, 32, generator=gen) * 1e-2
    if cfg.sparse_step:
        opt = _LazyAdam(n, 32, cfg.lr, cfg.iterations)  # dense Adam's result, touching only the seen rows
    else:
        f = torch.nn.Parameter(f)
        dense = torch.optim.Adam([f], lr=cfg.lr, eps=1e-15)
    alpha = [w.coverage() for w in weights]
    tids = [{lv: torch.as_tensor(t[lv]) for lv in levels} for t in targets]
    order: list[int] = []
    losses = []
    bar = tqdm(range(cfg.iterations), desc="grouping: instance features", unit="it", disable=not progress)
    for it in bar:
        if not order:
            order = torch.randperm(len(weights), generator=gen).tolist()
        v = order.pop()
        if cfg.sparse_step:
            fs = f[weights[v].cols].requires_grad_()  # the Gaussians this view sees
            F = weights[v].render_seen(segment_normalize(fs, cfg.single_level))  # [HW, 32]
        else:
            F = weights[v].render(segment_normalize(f, cfg.single_level))
        total = torch.zeros(())
        for li, lv in enumerate(levels):
            if cfg.single_level:
                d, dc, dfn = 32, None, None
            else:
                d = LEVEL_PREFIX[lv]
                dc = LEVEL_PREFIX[levels[li + 1]] if li + 1 < len(levels) else None
                dfn = LEVEL_PREFIX[levels[li - 1]] if li > 0 else None
            ll = _level_loss(F, tids[v][lv], d, dc, dfn, gen, cfg.hard_negative)
            if ll is not None:
                total = total + ll
        cover = alpha[v] > 0.5
        if bool(cover.any()):
            norms = []
            for lv in levels:
                d = 32 if cfg.single_level else LEVEL_PREFIX[lv]
                nseg = 1 if cfg.single_level else sum(1 for s in np.cumsum(SEGMENTS) if s <= d)
                norms.append(F[cover, :d].norm(dim=-1).mean() / np.sqrt(nseg))
            total = total + (1.0 - torch.stack(norms).mean()) ** 2
        if cfg.sparse_step:
            total.backward()
            opt.step(f, weights[v].cols, fs.grad if fs.grad is not None else torch.zeros_like(fs), it + 1)
        else:
            dense.zero_grad(set_to_none=True)
            total.backward()
            dense.step()
        losses.append(float(total.detach()))
        if it % 25 == 0:
            bar.set_postfix(loss=f"{np.mean(losses[-25:]):.3f}")
    if cfg.sparse_step:
        opt.finish(f, cfg.iterations)
    f = f.detach()
    return f, {"loss_first": float(np.mean(losses[:20])), "loss_last": float(np.mean(losses[-20:])),
                        "iterations": cfg.iterations}
