"""Two passes of SAM's decoder over image-sized tensors, compiled for the CPU (numba).

After each two-way block's image-to-token attention the image tokens go through ``norm4``,
and the next attention reads them both as they are and with the positional encoding
added. In torch that is two more passes over a fresh [4096, 256] tensor a prompt (a
batch's tokens outgrow the caches, and fresh tensors of that size cost page faults):
:func:`norm_keyed` normalises the tokens where they lie and writes the tokens + positional
encoding beside them, a token at a time with its row in cache. The arithmetic is
torch's LayerNorm (biased variance, eps inside the square root), summed in another order:
float rounding (~1e-7 relative) apart, the same. :func:`token_major_to_image` moves the
upscaled logits to the image layout in one pass (torch's copy through an 8-dimensional
permutation with axes of 2 runs several times slower).
"""

from __future__ import annotations

import numpy as np

from gaussdet.utils.jit import announce_compile, njit, row_blocks, run_blocks

# What each kernel takes to compile on first use (seconds, the 2-core development machine:
# benchmarks/results/compile.json, ``kernels``); the estimate the compile notice gives.
_COMPILE_S = {"_norm_keyed_rows": 0.3, "_token_major_rows": 0.2}


def norm_keyed(x: np.ndarray, weight: np.ndarray, bias: np.ndarray, eps: float, pos: np.ndarray,
               keyed: np.ndarray, mean: np.ndarray, rstd: np.ndarray, threads: int = 1) -> None:
    """``x = LayerNorm(x)`` over its last axis, in place, and ``keyed = x + pos``.

    x, pos, keyed: [N, C] float32, C-contiguous; weight, bias: [C] the LayerNorm's;
    mean, rstd: [N] written, each row's mean and 1 / sqrt(variance + eps) before.
    threads: row blocks run at once (``nogil``).
    """
    announce_compile("the SAM decoder kernels", _KERNELS, _COMPILE_S)
    blocks = [(lo, hi, x, weight, bias, np.float32(eps), pos, keyed, mean, rstd)
              for lo, hi in row_blocks(len(x), threads, 512)]
    run_blocks(_norm_keyed_rows, blocks, threads)


@njit(nogil=True, error_model="numpy", fastmath={"reassoc", "contract", "nsz"})
def _norm_keyed_rows(lo, hi, x, weight, bias, eps, pos, keyed, mean_out, rstd_out):
    c = x.shape[1]
    for i in range(lo, hi):
        mean = np.float32(0.0)
        for j in range(c):
            mean += x[i, j]
        mean /= c
        var = np.float32(0.0)
        for j in range(c):
            d = x[i, j] - mean
            var += d * d
        r = np.float32(1.0) / np.sqrt(var / c + eps)
        mean_out[i] = mean
        rstd_out[i] = r
        for j in range(c):
            o = (x[i, j] - mean) * r * weight[j] + bias[j]
            x[i, j] = o
            keyed[i, j] = o + pos[i, j]


def token_major_to_image(out: np.ndarray, th: int, tw: int, full: np.ndarray) -> None:
    """The upscaled logits from token-major to image layout.

    out: [M, th*tw*16, K] float32, pixel (i, j) of th x tw tokens, then the two stride-2
    steps (a, b) and (a', b'), then K masks; full: [M, K, H, W] written at y = 4i + 2a + a',
    x = 4j + 2b + b' for y < 4*th, x < 4*tw (the rest is left as it is).
    """
    announce_compile("the SAM decoder kernels", _KERNELS, _COMPILE_S)
    _token_major_rows(out, th, tw, full)


@njit(nogil=True, error_model="numpy")
def _token_major_rows(out, th, tw, full):
    for p in range(out.shape[0]):
        for m in range(out.shape[2]):
            for y in range(4 * th):
                i, a, a2 = y // 4, (y // 2) % 2, y % 2
                for x in range(4 * tw):
                    j, b, b2 = x // 4, (x // 2) % 2, x % 2
                    full[p, m, y, x] = out[p, (((i * tw + j) * 2 + a) * 2 + b) * 4 + a2 * 2 + b2, m]


_KERNELS = {"_norm_keyed_rows": _norm_keyed_rows, "_token_major_rows": _token_major_rows}
