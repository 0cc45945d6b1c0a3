"""A mask's full-resolution statistics straight from its low-resolution logits (numba).

SAM's generator upscales every mask that passes its predicted-IoU filter to the image's
size (``Sam.postprocess_masks``: bilinear to the model's input size, crop the padding,
bilinear to the original size) only to count it: its stability score (pixels above
``thr + 1`` over pixels above ``thr - 1``), its area and box (pixels above ``thr``). In
torch that is two interpolations and seven passes over a fresh 0.7-megapixel image a
mask. Both bilinear passes are separable and linear, so their composition is one linear
map per axis with at most three taps (an output pixel reads two intermediate pixels, and
two neighbouring intermediate pixels read at most three low-resolution ones):
``full = R_y @ low @ R_x^T``. :func:`mask_stats` applies it a row at a time and counts
while the row is in registers, so no full-resolution image is ever written;
:func:`mask_bitmaps` writes the thresholded bitmap of the few masks that survive box NMS
with the same arithmetic, so a bitmap's area and box are exactly those counted.

The taps are torch's (``area_pixel_compute_source_index``, align_corners=False, the
same float32 source coordinates and clamping), composed in float64 and rounded once, so
a logit differs from torch's two-pass result by float rounding (~1e-7 relative): only a
pixel within that of a threshold can count differently.
"""

from __future__ import annotations

import numba as nb
import numpy as np

from gaussdet.utils.jit import announce_compile, njit, row_blocks, run_blocks

# What each kernel takes to compile on first use (seconds, the 2-core development machine:
# benchmarks/results/compile.json, ``kernels``); the estimate the compile notice gives.
_COMPILE_S = {"_stats_rows": 0.8, "_bitmap_rows": 0.6}


def composite_taps(n: int, padded: int, cropped: int, out: int) -> tuple[np.ndarray, np.ndarray]:
    """One axis of ``postprocess_masks``: n low-res samples -> bilinear to ``padded`` ->
    the first ``cropped`` kept -> bilinear to ``out``.
    Returns first [out] int64, the first low-res sample each output reads, and weights
    [out, 3] float32 over samples first, first + 1, first + 2 (first + 2 < n always; a
    tap past what an output reads has weight 0)."""
    i0, i1, w0, w1 = _linear_taps(n, padded)
    j0, j1, v0, v1 = _linear_taps(cropped, out)
    dense = np.zeros((out, n))
    rows = np.arange(out)
    for j, v in ((j0, v0), (j1, v1)):  # output -> intermediate j -> low-res i0 / i1
        np.add.at(dense, (rows, i0[j]), v.astype(np.float64) * w0[j])
        np.add.at(dense, (rows, i1[j]), v.astype(np.float64) * w1[j])
    nz = dense != 0
    first = np.where(nz.any(1), nz.argmax(1), 0)
    first = np.minimum(first, n - 3)  # three taps inside the array
    weights = np.zeros((out, 3))
    for k in range(3):
        weights[:, k] = dense[rows, first + k]
    assert np.allclose(weights.sum(1), dense.sum(1)), "a composite tap reads more than three samples"
    return first.astype(np.int64), weights.astype(np.float32)


def _linear_taps(n_in: int, n_out: int):
    """torch's bilinear taps (align_corners=False, output size given) in float32:
    index0, index1, lambda0, lambda1, each [n_out]."""
    scale = np.float32(n_in) / np.float32(n_out)
    src = scale * (np.arange(n_out, dtype=np.float32) + np.float32(0.5)) - np.float32(0.5)
    src = np.maximum(src, np.float32(0))
    i0 = np.minimum(np.floor(src).astype(np.int64), n_in - 1)
    lam1 = np.clip(src - i0.astype(np.float32), 0, 1).astype(np.float32)
    i1 = i0 + (i0 < n_in - 1)
    return i0, i1, np.float32(1) - lam1, lam1


def mask_stats(low: np.ndarray, taps_y, taps_x, thr: float, offset: float = 1.0, threads: int | None = None):
    """Counts of the upscaled masks, none of them materialised.

    low: [M, n, n] float32 low-res logits (C-contiguous).
    taps_y, taps_x: :func:`composite_taps` for the rows and the columns.
    Returns counts [M, 3] int64 (pixels above thr + offset, thr - offset, thr) and boxes
    [M, 4] int64 xyxy, max inclusive, of the pixels above thr ([0, 0, 0, 0] if none: SAM's
    ``batched_mask_to_box`` convention)."""
    counts = np.zeros((len(low), 3), np.int64)
    boxes = np.zeros((len(low), 4), np.int64)
    levels = np.array([thr + offset, thr - offset, thr], np.float32)
    _over_masks(_stats_rows, len(low), threads, low, *taps_y, *taps_x, levels, counts, boxes)
    return counts, boxes


def mask_bitmaps(low: np.ndarray, taps_y, taps_x, thr: float, threads: int | None = None) -> np.ndarray:
    """low: [M, n, n] float32 -> [M, H, W] bool, the upscaled logits above thr (the
    arithmetic of :func:`mask_stats`)."""
    out = np.zeros((len(low), len(taps_y[0]), len(taps_x[0])), np.bool_)
    _over_masks(_bitmap_rows, len(low), threads, low, *taps_y, *taps_x, np.float32(thr), out)
    return out


def _over_masks(kernel, m: int, threads: int | None, *args) -> None:
    """``kernel(lo, hi, *args)`` for blocks of the m masks, one block a thread (numba's
    thread count unless given)."""
    announce_compile("the mask-scoring kernels", {"_stats_rows": _stats_rows, "_bitmap_rows": _bitmap_rows}, _COMPILE_S)
    threads = nb.get_num_threads() if threads is None else threads
    run_blocks(kernel, [(lo, hi, *args) for lo, hi in row_blocks(m, threads, min_rows=1)], threads)


@njit(nogil=True, error_model="numpy")
def _horizontal(low, fx, wx, g):
    """g[s, x] = the columns' composite taps applied to row s of low (every row the
    vertical taps read)."""
    for s in range(g.shape[0]):
        for x in range(g.shape[1]):
            j = fx[x]
            g[s, x] = wx[x, 0] * low[s, j] + wx[x, 1] * low[s, j + 1] + wx[x, 2] * low[s, j + 2]


@njit(nogil=True, error_model="numpy")
def _stats_rows(lo, hi, low, fy, wy, fx, wx, levels, counts, boxes):
    """:func:`mask_stats` of masks [lo, hi)."""
    h, w = fy.shape[0], fx.shape[0]
    g = np.empty((fy[h - 1] + 3, w), np.float32)
    cols = np.empty(w, np.bool_)
    t_hi, t_lo, t = levels[0], levels[1], levels[2]
    for i in range(lo, hi):
        _horizontal(low[i], fx, wx, g)
        cols[:] = False
        n_hi = n_lo = n = 0
        y0, y1 = h, -1
        for y in range(h):
            j = fy[y]
            a, b, c = wy[y, 0], wy[y, 1], wy[y, 2]
            row = 0
            for x in range(w):
                v = a * g[j, x] + b * g[j + 1, x] + c * g[j + 2, x]
                n_hi += v > t_hi
                n_lo += v > t_lo
                on = v > t
                row += on
                cols[x] |= on
            if row:
                n += row
                y0 = min(y0, y)
                y1 = y
        counts[i, 0], counts[i, 1], counts[i, 2] = n_hi, n_lo, n
        if n:
            x0 = 0
            while not cols[x0]:
                x0 += 1
            x1 = w - 1
            while not cols[x1]:
                x1 -= 1
            boxes[i, 0], boxes[i, 1], boxes[i, 2], boxes[i, 3] = x0, y0, x1, y1


@njit(nogil=True, error_model="numpy")
def _bitmap_rows(lo, hi, low, fy, wy, fx, wx, t, out):
    """:func:`mask_bitmaps` of masks [lo, hi)."""
    h, w = fy.shape[0], fx.shape[0]
    g = np.empty((fy[h - 1] + 3, w), np.float32)
    for i in range(lo, hi):
        _horizontal(low[i], fx, wx, g)
        for y in range(h):
            j = fy[y]
            a, b, c = wy[y, 0], wy[y, 1], wy[y, 2]
            for x in range(w):
                out[i, y, x] = a * g[j, x] + b * g[j + 1, x] + c * g[j + 2, x] > t
