"""CPU threads for torch and the compiled kernels, set together.

torch's CPU reductions (BLAS, sparse matmuls) round differently with a different number
of threads, so a run is bit-identical to another with the same inputs, seed and thread
count. numba's OpenMP layer shares the OpenMP runtime with torch: setting one without
the other would leave torch computing with numba's count, hence both at once.
"""

from __future__ import annotations

import numba
import torch


def set_threads(n: int | None) -> int:
    """Use ``n`` CPU threads (None: leave the defaults, one per core). Returns the count."""
    if n is None:
        return torch.get_num_threads()
    if n < 1:
        raise ValueError(f"threads must be >= 1, got {n}")
    torch.set_num_threads(n)
    numba.set_num_threads(min(n, numba.config.NUMBA_NUM_THREADS))
    return n
