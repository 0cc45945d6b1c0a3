"""The gsplat CUDA backend (extra ``gaussdet[cuda]``: ``gsplat==1.5.3`` and ``packaging``).

Used by :func:`gaussdet.render.rasterize` when tensors are on CUDA and gsplat imports;
never imported on the CPU path. Images and alphas come from ``gsplat.rasterization``
(classic mode, dense); per-Gaussian weights from ``rasterize_to_indices_in_range``
(every (pixel, Gaussian) pair that passes the forward's tests, front to back per pixel),
with alpha recomputed at pixel centres and w = alpha * T from an exclusive per-pixel
cumulative product, reduced with ``index_add_`` (accumulated) and ``scatter_reduce_``
(max). gsplat 1.5.3 clamps alpha at 0.999 (not settable): compare it with the torch
backend at ``alpha_max=0.999``.

Status: written against gsplat 1.5.3's API; not yet run on a GPU in this project
(``benchmarks/check_gsplat.py`` is the prepared check against the CPU backend).
"""

from __future__ import annotations

import math

import torch

GSPLAT_ALPHA_MAX = 0.999


def available() -> bool:
    if not torch.cuda.is_available():
        return False
    try:
        import gsplat  # noqa: F401
    except ImportError:
        return False
    return True


def rasterize_gsplat(means, quats, scales, opacities, colors, viewmat, K, width, height, background=None,
                     near_plane=0.01, far_plane=1e10, eps2d=0.3, tile_size=16):
    """Returns (colors [H, W, D] or None, alphas [H, W], means2d [N, 2], radii [N, 2],
    depths [N], max_weight [N], sum_weight [N])."""
    from gsplat.cuda._wrapper import isect_offset_encode, isect_tiles, rasterize_to_indices_in_range
    from gsplat.rendering import rasterization

    n = means.shape[0]
    feats = colors if colors is not None else torch.ones(n, 1, device=means.device, dtype=means.dtype)
    rc, ra, meta = rasterization(means, quats, scales, opacities, feats, viewmat[None], K[None], width, height,
                                 near_plane=near_plane, far_plane=far_plane, eps2d=eps2d, packed=False,
                                 rasterize_mode="classic", tile_size=tile_size,
                                 backgrounds=None if background is None else background[None])
    means2d, conics, radii = meta["means2d"][0], meta["conics"][0], meta["radii"][0]
    op = meta["opacities"][0]
    tw, th = math.ceil(width / tile_size), math.ceil(height / tile_size)
    _, isect_ids, flatten_ids = isect_tiles(means2d[None], radii[None], meta["depths"][0][None], tile_size, tw, th)
    offsets = isect_offset_encode(isect_ids, 1, tw, th)
    T = torch.ones(1, height, width, device=means.device)
    n_isects = flatten_ids.shape[0]
    max_range = int(math.ceil(n_isects / (tile_size * tile_size))) + 1
    gids, pids, _ = rasterize_to_indices_in_range(0, max_range, T, means2d[None], conics[None], op[None], width, height,
                                                  tile_size, offsets, flatten_ids)
    gids, pids = gids.long() % n, pids.long()
    px = (pids % width).to(means.dtype) + 0.5
    py = (pids // width).to(means.dtype) + 0.5
    d = torch.stack([px - means2d[gids, 0], py - means2d[gids, 1]], -1)
    c = conics[gids]
    sigma = 0.5 * (c[:, 0] * d[:, 0] ** 2 + c[:, 2] * d[:, 1] ** 2) + c[:, 1] * d[:, 0] * d[:, 1]
    alpha = (op[gids] * torch.exp(-sigma)).clamp(max=GSPLAT_ALPHA_MAX)
    # pairs are grouped per pixel, front to back: exclusive cumprod of (1 - alpha) per pixel
    log1m = torch.log1p(-alpha)
    csum = torch.cumsum(log1m, 0)
    start = torch.ones_like(pids, dtype=torch.bool)
    start[1:] = pids[1:] != pids[:-1]
    first = torch.cummax(torch.where(start, torch.arange(len(pids), device=pids.device), torch.zeros_like(pids)), 0)[0]
    excl = csum - log1m - torch.where(first > 0, csum[first - 1], torch.zeros_like(csum))
    w = alpha * torch.exp(excl)
    wsum = torch.zeros(n, device=means.device, dtype=means.dtype).index_add_(0, gids, w)
    wmax = torch.zeros(n, device=means.device, dtype=means.dtype).scatter_reduce_(0, gids, w, reduce="amax")
    return (rc[0] if colors is not None else None), ra[0, ..., 0], means2d, radii, meta["depths"][0], wmax, wsum
