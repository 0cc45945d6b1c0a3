"""Compiled, multi-threaded CPU kernels (numba): projection, tile binning, compositing.

The same rules as the torch reference (:mod:`gaussdet.render._project`,
:mod:`gaussdet.render._raster`; gsplat 1.5.3's classic ``RasterizeToPixels3DGSFwd``):
pixel centre (x + 0.5, y + 0.5); sigma = 0.5 (a dx^2 + c dy^2) + b dx dy,
dx = mean - centre; skip if sigma < 0; alpha = min(alpha_max, o exp(-sigma)); skip if
alpha < 1/255; stop, excluding the Gaussian, when T (1 - alpha) <= 1e-4. Arithmetic is
float64 throughout, whatever the input dtype.

* :func:`project`: EWA projection of every Gaussian (``_project.project``'s rules, in
  float64 whatever the input dtype): screen mean, conic, opacity-aware box, tile range.
* :func:`depth_order`, :func:`records`, :func:`bin_tiles`: the visible Gaussians by
  float64 depth (ties by index, as a stable sort); one record per visible Gaussian in
  that order (:data:`REC` columns, then its features), so a tile reads its Gaussians
  nearly in sequence, one or two cache lines each; then every record into the tiles
  its box touches, each tile's list in depth order.
* :func:`composite`: per pixel, front to back: composited features, final
  transmittance, and per Gaussian the max and sum of its blending weights.
* :func:`isolated`: the same weights with every instance group composited alone: a
  tile's Gaussians get local group slots and each (group, pixel) keeps its own
  transmittance, all groups in one pass. ``t_stop`` also stops a (group, pixel) once its
  transmittance falls to ``t_stop`` (after including the Gaussian that took it there):
  later weights there are below ``t_stop``, so max weights above it are exact.

**Why it is fast.** A tile is processed Gaussian by Gaussian (front to back), each over
the rows of its box; a row is the tile's width (16 pixels by default) and branch-free, so
it vectorises (lane indices are unsigned: no wrap-around checks).
exp(-sigma) is not evaluated per pixel: around the tile's centre pixel,
-sigma(q, r) = E(r) + F(q, r), with E quadratic in the row r and F quadratic in the
column q and linear in r. So alpha = o exp(E(r)) * exp(F(q, r)), and from one row to
the next exp(E) and exp(F(q, .)) are updated by products (second differences are the
constants exp(-c) and exp(-b q)); a pixel costs two products instead of an exp.
The factors are exact to ~1e-14 (tested against the per-pixel rule). They need a
positive-definite conic, for which sigma >= 0 (so the sigma < 0 test is moot); a Gaussian
whose factors could leave [exp(-700), exp(340)] in a tile (tiny conics, or far off the
tile) takes the direct per-pixel exp there instead.

The compositing kernels are compiled with fast-math (vectorised selects and
reductions); every value they see is finite: :func:`bin_tiles` receives only Gaussians
with finite projected parameters and opacity >= 1/255. Finished pixels are marked by a
negative transmittance (its magnitude is the final value), padding pixels of edge tiles
start finished. Per-Gaussian sums are kept per (tile, Gaussian) pair and added in tile
order (:func:`sum_pairs`), so no result depends on the number of threads.
Tiles are visited in a fixed shuffled order so the threads' shares of dense and empty
image regions even out.

**Why the first render waits seconds, not half a minute.** numba's ``parallel=True``
passes cost compile time in proportion to the loop body they analyse. Projection,
records, binning and the per-Gaussian gather only need a split of their rows, so they
are ``nogil`` kernels run on row blocks from a few threads (:func:`run_blocks`); the
compositor's prange loop only calls a per-tile function. The first garden render of a
fresh install went from 21.6 s to 10.2 s of compile (benchmarks/compile.py; the
compositor measured ~5% slower on garden views, within the machine's noise). The
isolated and pixel-weight passes, which carry LeRF-scale runs, keep their tile bodies
inside the loop.
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np

from gaussdet.utils.jit import kernel_cache_dir, njit, row_blocks, run_blocks

__all__ = ["kernel_cache_dir"]  # where the kernels are cached (the compile notice names it)

ALPHA_MIN = 1.0 / 255.0
T_MIN = 1e-4
BOX_MARGIN = 0.01  # pixels
E_HI = 340.0  # factor exponents stay below it (a product of two stays finite) ...
E_LO = -700.0  # ... and above it (no factor underflows while its product still matters)
WIDE = 4  # from this many feature channels on, a pixel's channels are contiguous
MAX_TILE = 32  # numba tiles: at most 32 pixels a side (a tile's buffers are per thread)

# Record columns (float64), then the Gaussian's features.
# EXP_MA = exp(-a), EXP_MB = exp(-b), EXP_PB = exp(b), EXP_MC = exp(-c) of the conic (a, b, c).
GX, GY, CA, CB, CC, OP, EXX, EXY, EXP_MA, EXP_MB, EXP_PB, EXP_MC, LIM = range(13)
REC = 13


def project(means, quats, scales, opacities, viewmat, K, width, height, eps2d, near, far, ts, prj, tiles):
    """means [N, 3], quats [N, 4] wxyz, scales [N, 3], opacities [N]: any float dtype;
    viewmat [4, 4], K [3, 3] float64; prj [N, REC] float64 and tiles [N, 4] int32 are
    scratch outputs (any contents; written where the docstring says).
    Returns prj [N, REC] float64 (the record columns: mean x, y, conic a, b, c, opacity,
    box half-sizes, ...; the means for every Gaussian, the rest where ok), depths [N],
    radii [N, 2] int32,
    tiles [N, 4] int32 (x0, x1, y0, y1; end exclusive, ts-pixel tiles), ok [N] bool
    (visible, finite, opacity >= 1/255, touches a tile).
    Rows in blocks on a few threads (nogil kernels: parallel=True cost seconds of
    compile here for a loop that needs no more than a split)."""
    n = means.shape[0]
    depths = np.zeros(n, np.float64)
    radii = np.zeros((n, 2), np.int32)
    ok = np.zeros(n, np.bool_)
    threads = nb.get_num_threads()
    run_blocks(_project_rows, [(lo, hi, means, quats, scales, opacities, viewmat, K, width, height, eps2d, near, far,
                                ts, prj, tiles, depths, radii, ok) for lo, hi in row_blocks(n, threads)], threads)
    return prj, depths, radii, tiles, ok


@njit(nogil=True, error_model="numpy")
def _project_rows(lo, hi, means, quats, scales, opacities, viewmat, K, width, height, eps2d, near, far, ts, prj, tiles,
                  depths, radii, ok):
    """:func:`project` of the Gaussians [lo, hi) into its outputs."""
    tw = (width + ts - 1) // ts
    th = (height + ts - 1) // ts
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    lim_xp = (width - cx) / fx + 0.3 * (0.5 * width / fx)
    lim_xn = cx / fx + 0.3 * (0.5 * width / fx)
    lim_yp = (height - cy) / fy + 0.3 * (0.5 * height / fy)
    lim_yn = cy / fy + 0.3 * (0.5 * height / fy)
    R = viewmat[:3, :3].copy()
    t0, t1, t2 = viewmat[0, 3], viewmat[1, 3], viewmat[2, 3]
    for i in range(lo, hi):
        mx, my, mz = np.float64(means[i, 0]), np.float64(means[i, 1]), np.float64(means[i, 2])
        tx = R[0, 0] * mx + R[0, 1] * my + R[0, 2] * mz + t0
        ty = R[1, 0] * mx + R[1, 1] * my + R[1, 2] * mz + t1
        tz = R[2, 0] * mx + R[2, 1] * my + R[2, 2] * mz + t2
        depths[i] = tz
        depth_ok = (tz > near) & (tz < far)
        z = tz if depth_ok else 1.0
        qw, qx, qy, qz = (np.float64(quats[i, 0]), np.float64(quats[i, 1]), np.float64(quats[i, 2]),
                          np.float64(quats[i, 3]))
        qn = max(math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz), 1e-12)
        qw, qx, qy, qz = qw / qn, qx / qn, qy / qn, qz / qn
        sx_, sy_, sz_ = np.float64(scales[i, 0]), np.float64(scales[i, 1]), np.float64(scales[i, 2])
        # M = rotation of the normalised quaternion, columns scaled: cov_world = M M^T
        m00, m01, m02 = (1 - 2 * (qy * qy + qz * qz)) * sx_, 2 * (qx * qy - qw * qz) * sy_, 2 * (qx * qz + qw * qy) * sz_
        m10, m11, m12 = 2 * (qx * qy + qw * qz) * sx_, (1 - 2 * (qx * qx + qz * qz)) * sy_, 2 * (qy * qz - qw * qx) * sz_
        m20, m21, m22 = 2 * (qx * qz - qw * qy) * sx_, 2 * (qy * qz + qw * qx) * sy_, (1 - 2 * (qx * qx + qy * qy)) * sz_
        # camera-space Mc = R M, so cov_c = Mc Mc^T
        c00 = R[0, 0] * m00 + R[0, 1] * m10 + R[0, 2] * m20
        c01 = R[0, 0] * m01 + R[0, 1] * m11 + R[0, 2] * m21
        c02 = R[0, 0] * m02 + R[0, 1] * m12 + R[0, 2] * m22
        c10 = R[1, 0] * m00 + R[1, 1] * m10 + R[1, 2] * m20
        c11 = R[1, 0] * m01 + R[1, 1] * m11 + R[1, 2] * m21
        c12 = R[1, 0] * m02 + R[1, 1] * m12 + R[1, 2] * m22
        c20 = R[2, 0] * m00 + R[2, 1] * m10 + R[2, 2] * m20
        c21 = R[2, 0] * m01 + R[2, 1] * m11 + R[2, 2] * m21
        c22 = R[2, 0] * m02 + R[2, 1] * m12 + R[2, 2] * m22
        txc = z * min(max(tx / z, -lim_xn), lim_xp)
        tyc = z * min(max(ty / z, -lim_yn), lim_yp)
        j00, j02 = fx / z, -fx * txc / (z * z)
        j11, j12 = fy / z, -fy * tyc / (z * z)
        # J Mc: [2, 3]; cov2d = (J Mc)(J Mc)^T
        u0, u1, u2 = j00 * c00 + j02 * c20, j00 * c01 + j02 * c21, j00 * c02 + j02 * c22
        v0, v1, v2 = j11 * c10 + j12 * c20, j11 * c11 + j12 * c21, j11 * c12 + j12 * c22
        a = u0 * u0 + u1 * u1 + u2 * u2 + eps2d
        b = u0 * v0 + u1 * v1 + u2 * v2
        c = v0 * v0 + v1 * v1 + v2 * v2 + eps2d
        det = max(a * c - b * b, 1e-10)
        ca, cb, cc = c / det, -b / det, a / det
        gx = fx * tx / z + cx
        gy = fy * ty / z + cy
        prj[i, GX] = gx
        prj[i, GY] = gy
        sa, sc = math.sqrt(a), math.sqrt(c)
        rx, ry = math.ceil(3.33 * sa), math.ceil(3.33 * sc)
        inside = (gx + rx > 0) & (gx - rx < width) & (gy + ry > 0) & (gy - ry < height)
        vis = depth_ok & inside
        if vis:
            radii[i, 0] = np.int32(rx)
            radii[i, 1] = np.int32(ry)
        o = np.float64(opacities[i])
        ext = min(math.sqrt(2.0 * math.log(max(o * 255.0, 1.0))), 3.33)
        ex, ey = ext * sa, ext * sc
        vis &= o >= ALPHA_MIN
        x0 = min(max(math.floor((gx - ex) / ts), 0), tw)
        x1 = min(max(math.ceil((gx + ex) / ts), 0), tw)
        y0 = min(max(math.floor((gy - ey) / ts), 0), th)
        y1 = min(max(math.ceil((gy + ey) / ts), 0), th)
        finite = (math.isfinite(ca) & math.isfinite(cb) & math.isfinite(cc) & math.isfinite(o)
                  & math.isfinite(gx) & math.isfinite(gy) & math.isfinite(ex) & math.isfinite(ey))
        if not (vis & finite) or x1 <= x0 or y1 <= y0:
            continue
        ok[i] = True
        tiles[i, 0], tiles[i, 1], tiles[i, 2], tiles[i, 3] = x0, x1, y0, y1
        prj[i, CA], prj[i, CB], prj[i, CC], prj[i, OP] = ca, cb, cc, o
        prj[i, EXX], prj[i, EXY] = ex, ey
        emb = math.exp(-cb)
        prj[i, EXP_MA], prj[i, EXP_MB], prj[i, EXP_PB], prj[i, EXP_MC] = math.exp(-ca), emb, 1.0 / emb, math.exp(-cc)
        prj[i, LIM] = math.log(255.0 * o) + 1e-9  # sigma above it: alpha < 1/255 for sure


def records(prj, tiles, order, feats, depths, with_depth, rec, rtiles):
    """One record per visible Gaussian, in depth order (a tile then reads them nearly in
    sequence): rec [V, REC + D (+ 1)] and their tile ranges [V, 4], record k for Gaussian
    order[k]; ``with_depth`` appends the camera depth as one more feature. rec and rtiles
    are the (scratch) outputs, of those shapes. Returns the number of (tile, record) pairs."""
    threads = nb.get_num_threads()
    blocks = row_blocks(order.shape[0], threads)
    pairs = np.zeros(len(blocks), np.int64)
    run_blocks(_records_rows, [(lo, hi, b, prj, tiles, order, feats, depths, with_depth, rec, rtiles, pairs)
                               for b, (lo, hi) in enumerate(blocks)], threads)
    return int(pairs.sum())


@njit(nogil=True)
def _records_rows(lo, hi, b, prj, tiles, order, feats, depths, with_depth, rec, rtiles, pairs):
    """:func:`records` [lo, hi) into its outputs; their pairs into pairs[b]."""
    D = feats.shape[1]
    n_pairs = 0
    for k in range(lo, hi):
        i = order[k]
        for j in range(REC):
            rec[k, j] = prj[i, j]
        for j in range(4):
            rtiles[k, j] = tiles[i, j]
        n_pairs += (tiles[i, 1] - tiles[i, 0]) * (tiles[i, 3] - tiles[i, 2])
        for d in range(D):
            rec[k, REC + d] = np.float64(feats[i, d])
        if with_depth:
            rec[k, REC + D] = depths[i]
    pairs[b] = n_pairs


def depth_order(depths: np.ndarray, ok: np.ndarray) -> np.ndarray:
    """The Gaussians with ``ok`` by float64 depth, equal depths by index (a stable
    argsort: the oracle's and gsplat's order, here without float32 rounding of the depths).

    Sorted as 64-bit keys (float32 depth bits, index): numpy sorts those with SIMD, ~15x
    faster than a stable argsort. Depths are > near > 0, so their float32 bits order as
    integers; runs of equal float32 depth are then put in float64 order."""
    idx = np.flatnonzero(ok)
    if len(idx) == 0:
        return idx.astype(np.int64)
    d32 = depths[idx].astype(np.float32)
    keys = (d32.view(np.uint32).astype(np.uint64) << np.uint64(32)) | idx.astype(np.uint64)
    keys.sort()
    order = (keys & np.uint64(0xFFFFFFFF)).astype(np.int64)
    _fix_runs(order, (keys >> np.uint64(32)).astype(np.uint32), depths)
    return order


@njit()
def _fix_runs(order, hi, depths):
    """Insertion-sort each run of equal float32 depth by (float64 depth, index)."""
    n = order.shape[0]
    i = 0
    while i < n:
        j = i + 1
        while j < n and hi[j] == hi[i]:
            j += 1
        for k in range(i + 1, j):
            v = order[k]
            dv = depths[v]
            m = k - 1
            while m >= i and (depths[order[m]] > dv or (depths[order[m]] == dv and order[m] > v)):
                order[m + 1] = order[m]
                m -= 1
            order[m + 1] = v
        i = j


def bin_tiles(rtiles, tw, n_tiles, nchunks, ids):
    """rtiles: [V, 4] tile ranges (end exclusive) of the records, in depth order.
    Returns start [n_tiles + 1] int64 and fills ids [M] int32: tile t holds the records
    ids[start[t]:start[t+1]], in depth order. ``nchunks`` slices of the records are
    counted and filled on threads, a slice's records after the previous slice's in each
    tile. ids: the output, sized to the number of pairs (:func:`records` counts them)."""
    v = rtiles.shape[0]
    step = (v + nchunks - 1) // nchunks
    chunks = [(ch, ch * step, min(v, (ch + 1) * step)) for ch in range(nchunks)]
    threads = min(nb.get_num_threads(), nchunks)
    counts = np.zeros((nchunks, n_tiles), np.int64)
    run_blocks(_bin_count, [(ch, lo, hi, rtiles, tw, counts) for ch, lo, hi in chunks], threads)
    per_tile = counts.sum(axis=0)
    start = np.zeros(n_tiles + 1, np.int64)
    np.cumsum(per_tile, out=start[1:])
    if start[-1] != ids.shape[0]:
        raise ValueError("bin_tiles: ids does not have one slot per (tile, record) pair")
    fill = start[:-1][None, :] + np.cumsum(counts, axis=0) - counts  # chunk ch's first slot in each tile
    run_blocks(_bin_fill, [(ch, lo, hi, rtiles, tw, fill, ids) for ch, lo, hi in chunks], threads)
    return start


@njit(nogil=True)
def _bin_count(ch, lo, hi, rtiles, tw, counts):
    """counts[ch, t]: how many of the records [lo, hi) touch tile t."""
    for k in range(lo, hi):
        for ty in range(rtiles[k, 2], rtiles[k, 3]):
            for tx in range(rtiles[k, 0], rtiles[k, 1]):
                counts[ch, ty * tw + tx] += 1


@njit(nogil=True)
def _bin_fill(ch, lo, hi, rtiles, tw, fill, ids):
    """The records [lo, hi) into their tiles' slots from fill[ch] on, in order."""
    for k in range(lo, hi):
        for ty in range(rtiles[k, 2], rtiles[k, 3]):
            for tx in range(rtiles[k, 0], rtiles[k, 1]):
                t = ty * tw + tx
                ids[fill[ch, t]] = k
                fill[ch, t] += 1


@njit(inline="always")
def _box(gx, gy, ex, ey, x_lo, x_hi, y_lo, y_hi):
    """The tile's pixels (end exclusive) whose centres lie in the Gaussian's opacity-aware
    box: outside it sigma > log(255 o), so alpha < 1/255. The box is the ellipse's bounding
    box, exact up to rounding (~1e-6 px); BOX_MARGIN covers it."""
    px0 = max(x_lo, int(math.ceil(gx - ex - 0.5 - BOX_MARGIN)))
    px1 = min(x_hi, int(math.floor(gx + ex - 0.5 + BOX_MARGIN)) + 1)
    py0 = max(y_lo, int(math.ceil(gy - ey - 0.5 - BOX_MARGIN)))
    py1 = min(y_hi, int(math.floor(gy + ey - 0.5 + BOX_MARGIN)) + 1)
    return px0, px1, py0, py1


@njit(inline="always")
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


@njit(inline="always", fastmath=True)
def _pair_setup(rec, g, x_lo, y_lo, ts, r0, r1, L, Cb):
    """The factors of exp(-sigma) of Gaussian g over the tile rows [r0, r1) (module
    docstring), origin at the tile pixel (h, h), h = (ts - 1) // 2. Fills
    L[q] = exp(F(q, r0)) and Cb[q] = exp(-b (q - h)); returns (fast, R, P):
    R = o exp(E(r0)), P = exp(E(r0 + 1) - E(r0)). fast is False when a factor could leave
    [exp(E_LO), exp(E_HI)]: the caller evaluates exp per pixel."""
    a, b, c, o = rec[g, CA], rec[g, CB], rec[g, CC], rec[g, OP]
    h = (ts - 1) // 2
    gX = rec[g, GX] - (x_lo + 0.5 + h)
    gY = rec[g, GY] - (y_lo + 0.5 + h)
    al = a * gX + b * gY
    be = b * gX + c * gY
    s0 = 0.5 * a * gX * gX + b * gX * gY + 0.5 * c * gY * gY
    ra = np.float64(r0 - h)
    rb = np.float64(r1 - 1 - h)
    if not ((a > 0.0) & (c > 0.0) & (a * c > b * b)):
        return False, 0.0, 0.0
    # E(r) = -s0 + be r - c r^2 / 2: concave, min at the ends, max at its vertex
    Ea = -s0 + be * ra - 0.5 * c * ra * ra
    Eb = -s0 + be * rb - 0.5 * c * rb * rb
    rv = min(max(be / c, ra), rb)
    fast = (Ea >= E_LO) & (Eb >= E_LO) & ((-s0 + be * rv - 0.5 * c * rv * rv) <= E_HI)
    Da = be - c * ra - 0.5 * c
    Db = be - c * rb - 0.5 * c
    fast &= (abs(Da) <= E_HI) & (abs(Db) <= E_HI)
    # F(q, r) = al q - a q^2 / 2 - b q r, F(0, r) = 0: concave in q (max at its vertex, min at
    # the ends) and linear in r, so its extremes over the rows are at r0 and r1 - 1
    qa = np.float64(-h)
    qb = np.float64(ts - 1 - h)
    for rr in (ra, rb):
        qw = min(max((al - b * rr) / a, qa), qb)
        fast &= (al * qw - 0.5 * a * qw * qw - b * qw * rr) <= E_HI
        fast &= (al * qa - 0.5 * a * qa * qa - b * qa * rr) >= E_LO
        fast &= (al * qb - 0.5 * a * qb * qb - b * qb * rr) >= E_LO
    g1 = al - 0.5 * a - b * ra  # F(1, r0) - F(0, r0)
    gm = -al - 0.5 * a + b * ra  # F(-1, r0) - F(0, r0)
    fast &= (abs(g1) <= E_HI) & (abs(gm) <= E_HI) & (abs(g1 - a * qb) <= E_HI) & (abs(gm + a * qa) <= E_HI)
    if not fast:
        return False, 0.0, 0.0
    ea, emb, epb = rec[g, EXP_MA], rec[g, EXP_MB], rec[g, EXP_PB]
    L[h] = 1.0
    Cb[h] = 1.0
    eg1 = math.exp(g1)
    G = eg1
    for q in range(h + 1, ts):
        L[q] = L[q - 1] * G
        G *= ea
        Cb[q] = Cb[q - 1] * emb
    G = ea / eg1  # exp(gm): g1 + gm = -a
    for q in range(h - 1, -1, -1):
        L[q] = L[q + 1] * G
        G *= ea
        Cb[q] = Cb[q + 1] * epb
    return True, o * math.exp(Ea), math.exp(Da)


@njit(inline="always", fastmath=True)
def _alpha_row(al, fast, rec, g, x_lo, y_lo, r, ts, L, Cb, R, P, alpha_max):
    """alpha of Gaussian g over the ts pixels of tile row r (0 where skipped). Advances the
    factors to the next row; returns the next (R, P)."""
    uts = np.uint64(ts)  # unsigned lane indices: no wrap-around checks, so the loop vectorises
    if fast:
        for q in range(np.uint64(0), uts):
            v = min(alpha_max, R * L[q])
            al[q] = v if v >= ALPHA_MIN else 0.0
            L[q] *= Cb[q]
        return R * P, P * rec[g, EXP_MC]
    a, b, c, o, lim = rec[g, CA], rec[g, CB], rec[g, CC], rec[g, OP], rec[g, LIM]
    dy = rec[g, GY] - (y_lo + r + 0.5)
    gxl = rec[g, GX] - x_lo - 0.5
    for q in range(np.uint64(0), uts):
        dx = gxl - q
        sigma = 0.5 * (a * dx * dx + c * dy * dy) + b * dx * dy
        v = min(alpha_max, o * _exp_neg(min(max(sigma, 0.0), 8.0)))
        ok = (sigma >= 0.0) & (sigma <= lim) & (v >= ALPHA_MIN)
        al[q] = v if ok else 0.0
    return R, P


@njit(inline="always", fastmath=True)
def _skip_row(fast, rec, g, ts, L, Cb, R, P):
    """Advance the factors past a row without evaluating it."""
    if fast:
        for q in range(np.uint64(0), np.uint64(ts)):
            L[q] *= Cb[q]
        return R * P, P * rec[g, EXP_MC]
    return R, P


@njit()
def _tile(t, tw, ts, width, height):
    x_lo, y_lo = (t % tw) * ts, (t // tw) * ts
    return x_lo, y_lo, min(x_lo + ts, width), min(y_lo + ts, height)


@njit()
def _tile_start(ts, x_lo, x_hi, y_lo, y_hi):
    """A tile's transmittance [ts, ts] (< 0: finished, |T| final; padding starts finished),
    its unfinished pixels per row and in all."""
    T = np.full((ts, ts), -1.0)
    rowleft = np.zeros(ts, np.int64)
    for r in range(y_hi - y_lo):
        for q in range(x_hi - x_lo):
            T[r, q] = 1.0
        rowleft[r] = x_hi - x_lo
    return T, rowleft, (y_hi - y_lo) * (x_hi - x_lo)


@njit(inline="always", fastmath=True)
def _blend_row(Trow, al, wrow, bestv, uts):
    """Composite one row of alphas front to back into the row's transmittance: wrow gets
    the weights, bestv their running max per lane. Returns (sum of the weights, pixels
    newly finished)."""
    tr = 0.0
    kr = 0
    for q in range(np.uint64(0), uts):
        a_ = al[q]
        Tp = Trow[q]
        nT = Tp * (1.0 - a_)
        kill = nT <= T_MIN  # also every finished pixel (Tp < 0)
        w = 0.0 if kill else a_ * Tp
        Trow[q] = -abs(Tp) if kill else nT
        kr += 1 if (kill & (Tp > 0.0)) else 0
        bestv[q] = w if w > bestv[q] else bestv[q]  # a select: max() stops vectorisation
        tr += w
        wrow[q] = w
    return tr, kr


@njit(inline="always", fastmath=True)
def _blend_row_stop(Trow, al, wrow, uts, stop):
    """:func:`_blend_row` (weights only), where a pixel also finishes once its transmittance
    falls to ``stop``, after taking the Gaussian that took it there: later weights there
    are below ``stop``. Returns the pixels newly finished. (Apart from :func:`_blend_row`,
    whose lane loop, the compositor's, then carries no extra compare and no unused max.)"""
    kr = 0
    for q in range(np.uint64(0), uts):
        a_ = al[q]
        Tp = Trow[q]
        nT = Tp * (1.0 - a_)
        kill = nT <= T_MIN  # also every finished pixel (Tp < 0)
        fin = kill | (nT <= stop)
        wrow[q] = 0.0 if kill else a_ * Tp
        Trow[q] = -abs(Tp) if kill else (-nT if fin else nT)
        kr += 1 if (fin & (Tp > 0.0)) else 0
    return kr


@njit()
def _best(bestv, ts):
    best = 0.0
    for q in range(ts):
        best = max(best, bestv[q])
    return best


@njit(inline="always")
def _any_live(T, r0, r1, q0, q1, rowleft):
    """Whether the box rows [r0, r1) x lanes [q0, q1) hold an unfinished pixel (T > 0).
    Outside its box a Gaussian's alpha is 0 and a finished pixel takes no weight, so a
    Gaussian that covers only finished pixels changes nothing: it is skipped before its
    setup (deep in a saturated tile, most are)."""
    for r in range(r0, r1):
        if rowleft[r] > 0:
            for q in range(q0, q1):
                if T[r, q] > 0.0:
                    return True
    return False


@njit(parallel=True, fastmath=True)
def composite(start, ids, perm, rec, D, width, height, tw, ts, alpha_max, nthreads, background, colors, alphas,
              wmax, pair_sum):
    """Plain compositing of the features rec[:, REC:REC + D] (D may be 0) into the given
    outputs (any float dtype; the caller fills them with ``background`` [D] and 0 first):
    colors [H, W, D] (+ T_final * background), alphas [H, W] (1 - T_final); and
    wmax [nthreads, V], pair_sum [len(ids)] (scratch, zeroed here): each thread's max
    weights and each (tile, Gaussian) pair's accumulated weight (:func:`sum_pairs` adds
    them per Gaussian).

    Within a tile each Gaussian, front to back, visits the rows of its box; each pixel
    still sums its Gaussians front to back (the per-pixel rule's order), stops for good at
    the T rule, and the tile ends when all its pixels have."""
    wmax[:] = 0.0
    pair_sum[:] = 0.0
    for i in nb.prange(perm.shape[0]):
        t = perm[i]
        if start[t] < start[t + 1]:
            _composite_tile(t, nb.get_thread_id(), start, ids, rec, D, width, height, tw, ts, alpha_max, background,
                            colors, alphas, wmax, pair_sum)


@njit(fastmath=True, error_model="numpy")
def _composite_tile(t, tid, start, ids, rec, D, width, height, tw, ts, alpha_max, background, colors, alphas, wmax,
                    pair_sum):
    """:func:`composite` of tile t on thread tid. Apart from the prange loop: numba's
    parallel passes then see a few lines, not this body (seconds less to compile). numpy's
    error model, as a prange body has: zero-division checks made it 19% slower here."""
    s, e = start[t], start[t + 1]
    uts = np.uint64(ts)
    uD = np.uint64(D)
    x_lo, y_lo, x_hi, y_hi = _tile(t, tw, ts, width, height)
    T, rowleft, left = _tile_start(ts, x_lo, x_hi, y_lo, y_hi)
    acc = np.zeros((D if D < WIDE else 0, ts, ts))
    acc_wide = np.zeros((ts, ts, D if D >= WIDE else 0))
    al = np.zeros(ts)
    wrow = np.zeros(ts)
    bestv = np.zeros(ts)
    L = np.zeros(ts)
    Cb = np.zeros(ts)
    for k in range(s, e):
        g = ids[k]
        px0, px1, py0, py1 = _box(rec[g, GX], rec[g, GY], rec[g, EXX], rec[g, EXY], x_lo, x_hi, y_lo, y_hi)
        r0, r1 = py0 - y_lo, py1 - y_lo
        if r1 <= r0:
            continue
        q0, q1 = max(px0 - x_lo, 0), px1 - x_lo
        if not _any_live(T, r0, r1, q0, q1, rowleft):
            continue
        fast, R, P = _pair_setup(rec, g, x_lo, y_lo, ts, r0, r1, L, Cb)
        frow = rec[g, REC:]
        for q in range(ts):
            bestv[q] = 0.0
        tot = 0.0
        killed = 0
        for r in range(r0, r1):
            if rowleft[r] == 0:
                R, P = _skip_row(fast, rec, g, ts, L, Cb, R, P)
                continue
            R, P = _alpha_row(al, fast, rec, g, x_lo, y_lo, r, ts, L, Cb, R, P, alpha_max)
            tr, kr = _blend_row(T[r], al, wrow, bestv, uts)
            rowleft[r] -= kr
            killed += kr
            tot += tr
            if D == 3:  # RGB: one lane loop for the three channels
                f0, f1, f2 = frow[0], frow[1], frow[2]
                a0, a1, a2 = acc[0, r], acc[1, r], acc[2, r]
                for q in range(np.uint64(0), uts):
                    w = wrow[q]
                    a0[q] += w * f0
                    a1[q] += w * f1
                    a2[q] += w * f2
            elif D < WIDE:  # few channels: one lane loop per channel
                for d in range(D):
                    f = rec[g, REC + d]
                    accr = acc[d, r]
                    for q in range(np.uint64(0), uts):
                        accr[q] += wrow[q] * f
            else:  # many: one channel loop per pixel of the box
                for q in range(q0, q1):
                    w = wrow[q]
                    accq = acc_wide[r, q]
                    for d in range(np.uint64(0), uD):
                        accq[d] += w * frow[d]
        if tot > 0.0:
            best = _best(bestv, ts)
            if best > wmax[tid, g]:
                wmax[tid, g] = best
            pair_sum[k] = tot
        left -= killed
        if left == 0:
            break
    for y in range(y_lo, y_hi):
        for x in range(x_lo, x_hi):
            Tf = abs(T[y - y_lo, x - x_lo])
            alphas[y, x] = 1.0 - Tf
            for d in range(D):
                c = acc[d, y - y_lo, x - x_lo] if D < WIDE else acc_wide[y - y_lo, x - x_lo, d]
                colors[y, x, d] = c + Tf * background[d]


@njit(parallel=True, fastmath=True)
def isolated(start, ids, perm, rec, group, n_groups, width, height, tw, ts, alpha_max, t_stop, nthreads, wmax,
             pair_sum):
    """Isolated-groups weights. group: [V] int32 in [0, n_groups), by record; wmax and
    pair_sum as :func:`composite`'s."""
    wmax[:] = 0.0
    pair_sum[:] = 0.0
    slot = np.full((nthreads, n_groups), -1, np.int32)  # group -> local slot, per thread
    stop = max(t_stop, 0.0)
    uts = np.uint64(ts)
    for i in nb.prange(perm.shape[0]):
        t = perm[i]
        s, e = start[t], start[t + 1]
        if s == e:
            continue
        tid = nb.get_thread_id()
        m = e - s
        loc = np.empty(m, np.int32)
        members = np.empty(m, np.int32)  # the groups met in this tile, by slot
        nloc = 0
        for k in range(m):
            gr = group[ids[s + k]]
            j = slot[tid, gr]
            if j < 0:
                j = nloc
                slot[tid, gr] = j
                members[j] = gr
                nloc += 1
            loc[k] = j
        x_lo, y_lo, x_hi, y_hi = _tile(t, tw, ts, width, height)
        # per (slot, pixel) transmittance; 0 marks a finished pixel (and the padding)
        T = np.zeros((nloc, ts, ts))
        rowleft = np.zeros((nloc, ts), np.int64)
        for j in range(nloc):
            for r in range(y_hi - y_lo):
                for q in range(x_hi - x_lo):
                    T[j, r, q] = 1.0
                rowleft[j, r] = x_hi - x_lo
        active = np.full(nloc, (y_hi - y_lo) * (x_hi - x_lo), np.int64)
        al = np.zeros(ts)
        bestv = np.zeros(ts)
        L = np.zeros(ts)
        Cb = np.zeros(ts)
        for k in range(m):
            j = loc[k]
            if active[j] == 0:
                continue
            g = ids[s + k]
            px0, px1, py0, py1 = _box(rec[g, GX], rec[g, GY], rec[g, EXX], rec[g, EXY], x_lo, x_hi, y_lo, y_hi)
            r0, r1 = py0 - y_lo, py1 - y_lo
            if r1 <= r0 or not _any_live(T[j], r0, r1, max(px0 - x_lo, 0), px1 - x_lo, rowleft[j]):
                continue
            fast, R, P = _pair_setup(rec, g, x_lo, y_lo, ts, r0, r1, L, Cb)
            for q in range(ts):
                bestv[q] = 0.0
            tot = 0.0
            for r in range(r0, r1):
                if rowleft[j, r] == 0:
                    R, P = _skip_row(fast, rec, g, ts, L, Cb, R, P)
                    continue
                R, P = _alpha_row(al, fast, rec, g, x_lo, y_lo, r, ts, L, Cb, R, P, alpha_max)
                Trow = T[j, r]
                tr = 0.0
                kr = 0
                for q in range(np.uint64(0), uts):
                    a_ = al[q]
                    Tp = Trow[q]
                    nT = Tp * (1.0 - a_)
                    kill = nT <= T_MIN  # also every finished pixel (Tp = 0)
                    w = 0.0 if kill else a_ * Tp
                    fin = kill | (nT <= stop)
                    Trow[q] = 0.0 if fin else nT
                    kr += 1 if (fin & (Tp > 0.0)) else 0
                    bestv[q] = w if w > bestv[q] else bestv[q]  # a select: max() stops vectorisation
                    tr += w
                rowleft[j, r] -= kr
                active[j] -= kr
                tot += tr
            if tot > 0.0:
                best = _best(bestv, ts)
                if best > wmax[tid, g]:
                    wmax[tid, g] = best
                pair_sum[s + k] = tot
        for j in range(nloc):
            slot[tid, members[j]] = -1


@njit(parallel=True, fastmath=True)
def pixel_pairs(start, ids, perm, rec, width, height, tw, ts, alpha_max, min_w, out_pix, out_rec, out_w, used):
    """The blending weights w >= min_w (and > 0) as (pixel y * W + x, record, w) triplets,
    in one pass: thread th appends its tiles' triplets to out_pix / out_rec / out_w
    [threads, cap] and counts them in used [threads] (zeroed here). A thread that finds
    more than cap keeps counting without writing: the caller then runs again with cap at
    least max(used). Which thread takes which tile varies; a pixel's triplets all come
    from its tile, in depth order (:func:`sort_pixel_pairs` puts them in a fixed order)."""
    used[:] = 0
    cap = out_w.shape[1]
    uts = np.uint64(ts)
    stop = max(min_w, T_MIN)  # below min_w a pixel has no weight left to give
    for i in nb.prange(perm.shape[0]):
        t = perm[i]
        s, e = start[t], start[t + 1]
        if s == e:
            continue
        tid = nb.get_thread_id()
        x_lo, y_lo, x_hi, y_hi = _tile(t, tw, ts, width, height)
        T, rowleft, left = _tile_start(ts, x_lo, x_hi, y_lo, y_hi)
        al = np.zeros(ts)
        wrow = np.zeros(ts)
        L = np.zeros(ts)
        Cb = np.zeros(ts)
        pos = used[tid]
        for k in range(s, e):
            g = ids[k]
            px0, px1, py0, py1 = _box(rec[g, GX], rec[g, GY], rec[g, EXX], rec[g, EXY], x_lo, x_hi, y_lo, y_hi)
            r0, r1 = py0 - y_lo, py1 - y_lo
            if r1 <= r0:
                continue
            q0, q1 = max(px0 - x_lo, 0), px1 - x_lo
            if not _any_live(T, r0, r1, q0, q1, rowleft):
                continue
            fast, R, P = _pair_setup(rec, g, x_lo, y_lo, ts, r0, r1, L, Cb)
            for r in range(r0, r1):
                if rowleft[r] == 0:
                    R, P = _skip_row(fast, rec, g, ts, L, Cb, R, P)
                    continue
                R, P = _alpha_row(al, fast, rec, g, x_lo, y_lo, r, ts, L, Cb, R, P, alpha_max)
                kr = _blend_row_stop(T[r], al, wrow, uts, stop)
                rowleft[r] -= kr
                left -= kr
                for q in range(q0, q1):
                    w = wrow[q]
                    if w > 0.0 and w >= min_w:
                        if pos < cap:
                            out_pix[tid, pos] = (y_lo + r) * width + x_lo + q
                            out_rec[tid, pos] = g
                            out_w[tid, pos] = w
                        pos += 1
            if left == 0:
                break
        used[tid] = pos


@njit()
def sort_pixel_pairs(out_pix, out_rec, out_w, used, order, n_pix, rows, cols, vals):
    """The threads' triplets (:func:`pixel_pairs`) as a coalesced COO matrix: rows (pixel)
    [M], cols (Gaussian: ``order[record]``) [M] and vals [M], by row and then column.
    A counting sort by pixel keeps each pixel's triplets in depth order; each pixel's few
    are then insertion-sorted by Gaussian."""
    ptr = np.zeros(n_pix + 1, np.int64)
    for th in range(used.shape[0]):
        for j in range(used[th]):
            ptr[out_pix[th, j] + 1] += 1
    for p in range(n_pix):
        ptr[p + 1] += ptr[p]
    fill = ptr[:-1].copy()
    for th in range(used.shape[0]):
        for j in range(used[th]):
            p = out_pix[th, j]
            m = fill[p]
            fill[p] = m + 1
            cols[m] = order[out_rec[th, j]]
            vals[m] = out_w[th, j]
    for p in range(n_pix):
        a, b = ptr[p], ptr[p + 1]
        for m in range(a, b):
            rows[m] = p
        for m in range(a + 1, b):
            c, v = cols[m], vals[m]
            k = m - 1
            while k >= a and cols[k] > c:
                cols[k + 1] = cols[k]
                vals[k + 1] = vals[k]
                k -= 1
            cols[k + 1] = c
            vals[k + 1] = v


def per_gaussian(order, wmax, ids, pair_sum, out_max, out_sum):
    """Per-record max weight (over the threads' buffers) and summed weight (pairs added in
    tile order) into the per-Gaussian outputs [N] (zero where not visible)."""
    sums = sum_pairs(ids, pair_sum, order.shape[0])
    threads = nb.get_num_threads()
    run_blocks(_per_gaussian_rows, [(lo, hi, order, wmax, sums, out_max, out_sum)
                                    for lo, hi in row_blocks(order.shape[0], threads)], threads)


@njit(nogil=True)
def _per_gaussian_rows(lo, hi, order, wmax, sums, out_max, out_sum):
    """:func:`per_gaussian` of the records [lo, hi)."""
    for k in range(lo, hi):
        best = 0.0
        for th in range(wmax.shape[0]):
            best = max(best, wmax[th, k])
        out_max[order[k]] = best
        out_sum[order[k]] = sums[k]


@njit()
def sum_pairs(ids, pair_sum, n):
    """[N] per-Gaussian sums of the pairs' weights, in tile order whatever the threads."""
    out = np.zeros(n, np.float64)
    for k in range(ids.shape[0]):
        out[ids[k]] += pair_sum[k]
    return out


def tile_order(n_tiles: int) -> np.ndarray:
    """A fixed shuffled visiting order of the tiles (balances the threads)."""
    return np.random.default_rng(0).permutation(n_tiles).astype(np.int64)

