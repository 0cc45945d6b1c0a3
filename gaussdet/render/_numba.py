"""Compiled, multi-threaded CPU kernels (numba) for tile compositing.

The same rules as the torch reference (:mod:`gaussdet.render._raster`, gsplat 1.5.3's
classic ``RasterizeToPixels3DGSFwd``): pixel centre (x + 0.5, y + 0.5);
sigma = 0.5 (a dx^2 + c dy^2) + b dx dy, dx = mean - centre; skip if sigma < 0;
alpha = min(alpha_max, o exp(-sigma)); skip if alpha < 1/255; stop, excluding the
Gaussian, when T (1 - alpha) <= 1e-4. Arithmetic is float64 throughout.

* :func:`bin_tiles`: every visible Gaussian into the tiles its box touches, each tile's
  list in depth order (a stable counting sort of the depth-sorted Gaussians).
* :func:`composite`: per pixel, front to back over its tile's list: composited
  features, final transmittance, and per Gaussian the max and sum of its blending
  weights (thread-local buffers, summed at the end).
* :func:`isolated`: the same weights with every instance group composited alone: a
  tile's Gaussians are remapped to local group slots and each (group, pixel) keeps its
  own transmittance, all groups in one pass. ``t_stop`` also stops a (group, pixel)
  once its transmittance falls to ``t_stop`` (after including the Gaussian that took it
  there): later weights there are below ``t_stop``, so max weights above it are exact.

The two compositing kernels are compiled with fast-math (vectorised selects and
reductions; every value they see is finite: :func:`bin_tiles` receives only Gaussians with
finite projected parameters and opacity >= 1/255, and ``exp`` sees a clamped argument). The
result differs from strict IEEE order by ~1e-15.

Tiles are visited in a fixed shuffled order so the threads' shares of dense and empty
image regions even out; results do not depend on the order (each pixel is one thread's).
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np

ALPHA_MIN = 1.0 / 255.0
T_MIN = 1e-4
BOX_MARGIN = 0.01  # pixels


@nb.njit(cache=True)
def bin_tiles(order, x0, x1, y0, y1, tw, n_tiles):
    """order: [V] visible Gaussians by depth; x0..y1: [N] tile ranges (end exclusive).
    Returns (start [n_tiles + 1] int64, ids [M] int32): tile t holds ids[start[t]:start[t+1]]."""
    start = np.zeros(n_tiles + 1, np.int64)
    for g in order:
        for ty in range(y0[g], y1[g]):
            for tx in range(x0[g], x1[g]):
                start[ty * tw + tx + 1] += 1
    for t in range(n_tiles):
        start[t + 1] += start[t]
    fill = start[:-1].copy()
    ids = np.empty(start[n_tiles], np.int32)
    for g in order:
        for ty in range(y0[g], y1[g]):
            for tx in range(x0[g], x1[g]):
                t = ty * tw + tx
                ids[fill[t]] = g
                fill[t] += 1
    return start, ids


@nb.njit(cache=True, inline="always")
def _box(gx, gy, ex, ey, x_lo, x_hi, y_lo, y_hi):
    """The tile's pixels (end exclusive) whose centres lie in the Gaussian's opacity-aware
    box: outside it sigma > log(255 o), so alpha < 1/255. The box is the ellipse's bounding
    box, exact up to the float32 rounding of ``extent`` (~1e-6 px); BOX_MARGIN covers it."""
    px0 = max(x_lo, int(math.ceil(gx - ex - 0.5 - BOX_MARGIN)))
    px1 = min(x_hi, int(math.floor(gx + ex - 0.5 + BOX_MARGIN)) + 1)
    py0 = max(y_lo, int(math.ceil(gy - ey - 0.5 - BOX_MARGIN)))
    py1 = min(y_hi, int(math.floor(gy + ey - 0.5 + BOX_MARGIN)) + 1)
    return px0, px1, py0, py1


@nb.njit(cache=True, inline="always")
def _exp_neg(s):
    """exp(-s) for 0 <= s <= 8 (sigma is used only up to log(255) = 5.54), branch-free so
    row loops vectorise: (exp(-s/16))^16 with a degree-10 Taylor polynomial on [0, 0.5];
    relative error below 1e-10 (gsplat evaluates __expf, error ~1e-7)."""
    x = -s * 0.0625
    p = 1.0 + x * (1.0 + x * (0.5 + x * (1.0 / 6.0 + x * (1.0 / 24.0 + x * (1.0 / 120.0 + x * (
        1.0 / 720.0 + x * (1.0 / 5040.0 + x * (1.0 / 40320.0 + x * (1.0 / 362880.0 + x / 3628800.0)))))))))
    p = p * p
    p = p * p
    p = p * p
    return p * p


@nb.njit(cache=True, inline="always")
def _row_alpha(out, gx, dy, a, b, c, o, lim, px0, px1, alpha_max):
    """alpha of one Gaussian at the pixels [px0, px1) of one row, 0 where it is skipped
    (sigma < 0, sigma > log(255 o), or alpha < 1/255). Branch-free: vectorises."""
    for px in range(px0, px1):
        dx = gx - (px + 0.5)
        sigma = 0.5 * (a * dx * dx + c * dy * dy) + b * dx * dy
        al = min(alpha_max, o * _exp_neg(min(max(sigma, 0.0), 8.0)))
        ok = (sigma >= 0.0) & (sigma <= lim) & (al >= ALPHA_MIN)
        out[px - px0] = al if ok else 0.0


@nb.njit(parallel=True, cache=True, fastmath=True)
def composite(start, ids, perm, mx, my, ca, cb, cc, op, ex, ey, feats, width, height, tw, ts, alpha_max, nthreads):
    """Plain compositing. feats: [N, D] float64 (D may be 0); ex, ey: [N] box half-sizes.
    Returns colors [H, W, D], T [H, W], wmax [nthreads, N], pair_sum [len(ids)] (each
    (tile, Gaussian) pair's accumulated weight; :func:`sum_pairs` adds them per Gaussian in
    a fixed order, so the sums do not depend on the number of threads).

    Gaussian-outer within a tile: each Gaussian, front to back, visits only the pixels of
    its box; each pixel still sums its Gaussians front to back (the same order as the
    per-pixel rule), stops for good at the T rule, and the tile ends when all have."""
    n = mx.shape[0]
    D = feats.shape[1]
    colors = np.zeros((height, width, D), np.float64)
    T_img = np.ones((height, width), np.float64)
    wmax = np.zeros((nthreads, n), np.float64)
    pair_sum = np.zeros(ids.shape[0], np.float64)
    for i in nb.prange(perm.shape[0]):
        t = perm[i]
        s, e = start[t], start[t + 1]
        if s == e:
            continue
        tid = nb.get_thread_id()
        x_lo, y_lo = (t % tw) * ts, (t // tw) * ts
        x_hi, y_hi = min(x_lo + ts, width), min(y_lo + ts, height)
        tw_px = x_hi - x_lo
        npix = tw_px * (y_hi - y_lo)
        T = np.ones(npix)
        done = np.zeros(npix, np.bool_)
        acc = np.zeros((npix, D))
        al_row = np.empty(ts)
        left = npix
        for k in range(s, e):
            g = ids[k]
            gx, gy, a, b, c, o = mx[g], my[g], ca[g], cb[g], cc[g], op[g]
            lim = math.log(255.0 * o) + 1e-9  # sigma above it: alpha < 1/255 for sure
            px0, px1, py0, py1 = _box(gx, gy, ex[g], ey[g], x_lo, x_hi, y_lo, y_hi)
            best = 0.0
            tot = 0.0
            for py in range(py0, py1):
                dy = gy - (py + 0.5)
                row = (py - y_lo) * tw_px - x_lo
                _row_alpha(al_row, gx, dy, a, b, c, o, lim, px0, px1, alpha_max)
                for px in range(px0, px1):
                    alpha = al_row[px - px0]
                    p = row + px
                    if alpha == 0.0 or done[p]:
                        continue
                    Tp = T[p]
                    nT = Tp * (1.0 - alpha)
                    if nT <= T_MIN:
                        done[p] = True
                        left -= 1
                        continue
                    w = alpha * Tp
                    for d in range(D):
                        acc[p, d] += w * feats[g, d]
                    if w > best:
                        best = w
                    tot += w
                    T[p] = nT
            if tot > 0.0:
                if best > wmax[tid, g]:
                    wmax[tid, g] = best
                pair_sum[k] = tot
            if left == 0:
                break
        for py in range(y_lo, y_hi):
            for px in range(x_lo, x_hi):
                p = (py - y_lo) * tw_px + px - x_lo
                T_img[py, px] = T[p]
                for d in range(D):
                    colors[py, px, d] = acc[p, d]
    return colors, T_img, wmax, pair_sum


@nb.njit(parallel=True, cache=True, fastmath=True)
def isolated(start, ids, perm, mx, my, ca, cb, cc, op, ex, ey, group, n_groups, width, height, tw, ts, alpha_max,
             t_stop, nthreads):
    """Isolated-groups weights. group: [N] int32 in [0, n_groups).
    Returns wmax [nthreads, N], pair_sum [len(ids)] (see :func:`composite`)."""
    n = mx.shape[0]
    wmax = np.zeros((nthreads, n), np.float64)
    pair_sum = np.zeros(ids.shape[0], np.float64)
    slot = np.full((nthreads, n_groups), -1, np.int32)  # group -> local slot, per thread
    stop = max(t_stop, 0.0)
    for i in nb.prange(perm.shape[0]):
        t = perm[i]
        s, e = start[t], start[t + 1]
        if s == e:
            continue
        tid = nb.get_thread_id()
        m = e - s
        lg = ids[s:e]
        loc = np.empty(m, np.int32)
        members = np.empty(m, np.int32)  # the groups met in this tile, by slot
        nloc = 0
        for k in range(m):
            gr = group[lg[k]]
            j = slot[tid, gr]
            if j < 0:
                j = nloc
                slot[tid, gr] = j
                members[j] = gr
                nloc += 1
            loc[k] = j
        x_lo, y_lo = (t % tw) * ts, (t // tw) * ts
        x_hi, y_hi = min(x_lo + ts, width), min(y_lo + ts, height)
        tw_px = x_hi - x_lo
        npix = tw_px * (y_hi - y_lo)
        T = np.ones((nloc, npix))  # 0 marks a stopped (group, pixel)
        active = np.full(nloc, npix, np.int64)
        al_row = np.empty(ts)
        for k in range(m):
            j = loc[k]
            if active[j] == 0:
                continue
            g = lg[k]
            gx, gy, a, b, c, o = mx[g], my[g], ca[g], cb[g], cc[g], op[g]
            lim = math.log(255.0 * o) + 1e-9
            px0, px1, py0, py1 = _box(gx, gy, ex[g], ey[g], x_lo, x_hi, y_lo, y_hi)
            best = 0.0
            tot = 0.0
            for py in range(py0, py1):
                dy = gy - (py + 0.5)
                row = (py - y_lo) * tw_px - x_lo
                _row_alpha(al_row, gx, dy, a, b, c, o, lim, px0, px1, alpha_max)
                for px in range(px0, px1):
                    alpha = al_row[px - px0]
                    p = row + px
                    Tp = T[j, p]
                    if alpha == 0.0 or Tp == 0.0:
                        continue
                    nT = Tp * (1.0 - alpha)
                    if nT <= T_MIN:
                        T[j, p] = 0.0
                        active[j] -= 1
                        continue
                    w = alpha * Tp
                    if w > best:
                        best = w
                    tot += w
                    if nT <= stop:
                        T[j, p] = 0.0
                        active[j] -= 1
                    else:
                        T[j, p] = nT
            if tot > 0.0:
                if best > wmax[tid, g]:
                    wmax[tid, g] = best
                pair_sum[s + k] = tot
        for j in range(nloc):
            slot[tid, members[j]] = -1
    return wmax, pair_sum


@nb.njit(cache=True)
def sum_pairs(ids, pair_sum, n):
    """[N] per-Gaussian sums of the pairs' weights, in tile order whatever the threads."""
    out = np.zeros(n, np.float64)
    for k in range(ids.shape[0]):
        out[ids[k]] += pair_sum[k]
    return out


def tile_order(n_tiles: int) -> np.ndarray:
    """A fixed shuffled visiting order of the tiles (balances the threads)."""
    return np.random.default_rng(0).permutation(n_tiles).astype(np.int64)
