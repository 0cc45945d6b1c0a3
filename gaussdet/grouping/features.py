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

import warnings
from dataclasses import dataclass

import numpy as np
import torch
from tqdm import tqdm

from gaussdet.errors import ConfigError, GaussDetError
from gaussdet.render.rasterize import pixel_weights
from gaussdet.render.view import camera_tensors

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

    def __post_init__(self):
        if self.iterations < 1:
            raise ConfigError(f"iterations must be >= 1, got {self.iterations}")
        if self.lr <= 0:
            raise ConfigError(f"lr must be > 0, got {self.lr}")


def segment_normalize(f: torch.Tensor, single_level: bool) -> torch.Tensor:
    if single_level:
        return torch.nn.functional.normalize(f, dim=-1)
    parts, s = [], 0
    for d in SEGMENTS:
        parts.append(torch.nn.functional.normalize(f[:, s : s + d], dim=-1))
        s += d
    return torch.cat(parts, dim=1)


def level_feature(f: torch.Tensor, level: str, single_level: bool) -> torch.Tensor:
    """A Gaussian's (or pixel's) feature at a level: segment-normalised prefix, normalised."""
    g = segment_normalize(f, single_level)
    d = 32 if single_level else LEVEL_PREFIX[level]
    return torch.nn.functional.normalize(g[:, :d], dim=-1)


class ViewWeights:
    """A view's sparse blending weights W [h*w, N] (CSR) and its transpose, so the
    backward pass of ``W @ f`` is one more sparse matmul instead of a transpose."""

    def __init__(self, W: torch.Tensor):
        W = W.coalesce()
        self.shape = W.shape
        self.W = W.to_sparse_csr()
        self.Wt = W.t().coalesce().to_sparse_csr()
        self.nnz = W.values().numel()

    def render(self, f: torch.Tensor) -> torch.Tensor:
        """[N, D] -> [h*w, D], differentiable in f."""
        return _SparseRender.apply(f, self)

    def coverage(self) -> torch.Tensor:
        return torch.sparse.mm(self.W, torch.ones(self.shape[1], 1))[:, 0]


class _SparseRender(torch.autograd.Function):
    @staticmethod
    def forward(ctx, f, vw):
        ctx.vw = vw
        return torch.sparse.mm(vw.W, f)

    @staticmethod
    def backward(ctx, g):
        return torch.sparse.mm(ctx.vw.Wt, g.contiguous()), None


def view_weights(st, cameras, min_weight: float = 1e-3, progress: bool = True) -> list[ViewWeights]:
    """Sparse blending weights of each (mask-resolution) camera."""

    out = []
    for cam in tqdm(cameras, desc="grouping: view weights", unit="view", disable=not progress):
        vm, K = camera_tensors(cam)
        W = pixel_weights(st.means, st.quats, st.scales, st.opacities, vm, K, cam.width, cam.height,
                          min_weight=min_weight)
        out.append(ViewWeights(W))
    return out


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
    valid = ids >= 0
    if not bool(valid.any()):
        return None
    K = int(ids.max()) + 1
    onehot = torch.zeros(F.shape[0], K)
    onehot[valid.nonzero()[:, 0], ids[valid]] = 1.0

    def cos(dd):
        Fl = torch.nn.functional.normalize(F[:, :dd], dim=-1)
        P = torch.nn.functional.normalize(onehot.T @ Fl, dim=-1)
        return Fl @ P.T  # [HW, K]

    c = cos(d)
    cpos = torch.minimum(c, cos(d_coarse)) if d_coarse else c
    cneg = torch.maximum(c, cos(d_fine)) if d_fine else c
    size = onehot.sum(0)
    pos = ((cpos * onehot).sum(0) / size.clamp_min(1)).mean()
    outside = 1.0 - onehot
    rate = size / (F.shape[0] - size).clamp_min(1)
    sample = (torch.rand(c.shape, generator=gen) < rate[None, :]).float()
    negmask = torch.clamp(sample + (c.detach() > hard).float(), max=1.0) * outside
    neg = ((torch.relu(cneg) * negmask).sum(0) / negmask.sum(0).clamp_min(1)).mean()
    return -pos + neg


def train_instance_features(st, weights: list[torch.Tensor], targets: list[dict], levels: list[str],
                            cfg: FeatureConfig = FeatureConfig(), progress: bool = True) -> tuple[torch.Tensor, dict]:
    """Train [N, 32] instance features; returns (features, stats with the loss curve)."""
    n = len(st)
    gen = torch.Generator().manual_seed(cfg.seed)
    f = torch.nn.Parameter(torch.randn(n, 32, generator=gen) * 1e-2)
    opt = torch.optim.Adam([f], lr=cfg.lr, eps=1e-15)
    alpha = [w.coverage() for w in weights]
    tids = [{lv: torch.as_tensor(t[lv]) for lv in levels} for t in targets]
    order: list[int] = []
    losses = []
    bar = tqdm(range(cfg.iterations), desc="grouping: instance features", unit="it", disable=not progress)
    for it in bar:
        if not order:
            order = torch.randperm(len(weights), generator=gen).tolist()
        v = order.pop()
        F = weights[v].render(segment_normalize(f, cfg.single_level))  # [HW, 32]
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
        opt.zero_grad(set_to_none=True)
        total.backward()
        opt.step()
        losses.append(float(total.detach()))
        if it % 25 == 0:
            bar.set_postfix(loss=f"{np.mean(losses[-25:]):.3f}")
    return f.detach(), {"loss_first": float(np.mean(losses[:20])), "loss_last": float(np.mean(losses[-20:])),
                        "iterations": cfg.iterations}
