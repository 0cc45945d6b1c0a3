"""Distinct colours for ids (instance groups, labels)."""

from __future__ import annotations

import numpy as np


def group_colors(ids: np.ndarray, seed: int = 0) -> np.ndarray:
    """[N] group ids -> [N, 3] distinct colours in [0, 1] (grey for -1)."""
    rng = np.random.default_rng(seed)
    k = int(ids.max()) + 2 if len(ids) else 1
    pal = rng.uniform(0.15, 1.0, (k, 3))
    pal[-1] = 0.5
    return pal[np.where(ids >= 0, ids, k - 1)]
