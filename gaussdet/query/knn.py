"""The 16-nearest-neighbour graph of the Gaussian centres, built once per scene.

Holds the forward lists (for the bilateral filter) and the reverse lists (which
Gaussians have j among their neighbours), so a query whose scores are non-zero on S
Gaussians filters only the O(16 S) rows that can change.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from gaussdet.utils.atomic import save_npz


@dataclass
class NeighborIndex:
    idx: np.ndarray  # [N, k] int32, each row starts with the point itself
    dist2: np.ndarray  # [N, k] float32 squared distances
    rev_ptr: np.ndarray  # [N + 1] int64 CSR of reverse neighbours
    rev_idx: np.ndarray  # [N * k] int32
    median_nn: float  # median distance to the k-th neighbour (the scene's scale)

    @classmethod
    def build(cls, means: np.ndarray, k: int = 16) -> "NeighborIndex":
        k = min(k, len(means))
        d, idx = cKDTree(means).query(means, k=k, workers=-1)
        d = np.asarray(d, np.float64).reshape(len(means), k)
        idx = np.asarray(idx, np.int64).reshape(len(means), k)
        flat = idx.reshape(-1)
        order = np.argsort(flat, kind="stable")
        rows = np.repeat(np.arange(len(means)), k)[order]
        ptr = np.zeros(len(means) + 1, np.int64)
        np.cumsum(np.bincount(flat, minlength=len(means)), out=ptr[1:])
        return cls(idx.astype(np.int32), (d * d).astype(np.float32), ptr, rows.astype(np.int32),
                   float(np.median(d[:, -1])) if k > 1 else 1.0)

    def save(self, path: str | Path) -> None:
        save_npz(path, idx=self.idx, dist2=self.dist2, rev_ptr=self.rev_ptr, rev_idx=self.rev_idx,
                 median_nn=np.array(self.median_nn))

    @classmethod
    def load(cls, path: str | Path) -> "NeighborIndex":
        z = np.load(path)
        return cls(z["idx"], z["dist2"], z["rev_ptr"], z["rev_idx"], float(z["median_nn"]))

    def rows_touching(self, nonzero: np.ndarray) -> np.ndarray:
        """Rows whose neighbour list contains any of ``nonzero`` (sorted unique)."""
        if len(nonzero) == 0:
            return nonzero.astype(np.int64)
        starts, ends = self.rev_ptr[nonzero], self.rev_ptr[nonzero + 1]
        lens = ends - starts
        pos = np.repeat(starts - np.cumsum(lens) + lens, lens) + np.arange(int(lens.sum()))
        return np.unique(self.rev_idx[pos])
