"""Each view's sparse blending weights, the matrix that makes feature training and
back-projection sparse matmuls: ``F = W_v @ f`` with ``W_v[p, i] = alpha_i(p) T_i(p)``
computed once per view at the mask resolution (:func:`view_weights`).
"""

from __future__ import annotations

import numpy as np
import torch
from tqdm import tqdm

from gaussdet.render.rasterize import pixel_weights
from gaussdet.render.view import camera_tensors
from gaussdet.utils.jit import njit


class ViewWeights:
    """A view's sparse blending weights W [h*w, N], kept on the Gaussians it sees.

    A view sees a fifth to a quarter of a LeRF-size scene, so W is stored with its
    columns compacted to those Gaussians (``cols`` [M], sorted): W_c [h*w, M] (CSR) and
    its transpose (the backward pass of ``W_c @ f`` is one more sparse matmul). Every
    product is the full W's, entry for entry in the same order."""

    def __init__(self, W: torch.Tensor, centres: np.ndarray | None = None):
        """centres: [N] pixel index (y * w + x) of each Gaussian's projected centre, -1
        outside the image (for :meth:`vote`; None without)."""
        W = W.coalesce()
        self.shape = W.shape
        rows, cols = (a.numpy() for a in W.indices())
        vals = W.values()
        crow, local, present, tcrow, trows, perm = _compact_csr(rows, cols, W.shape[0], W.shape[1])
        m = len(present)
        t = torch.from_numpy
        self.cols = t(present)
        self.W = torch.sparse_csr_tensor(t(crow), t(local), vals, (W.shape[0], m), check_invariants=False)
        self.Wt = torch.sparse_csr_tensor(t(tcrow), t(trows), vals[t(perm)], (m, W.shape[0]), check_invariants=False)
        self.nnz = vals.numel()
        self.centres = None if centres is None else np.asarray(centres, np.int64)[present]
        self._seen_weight = None

    def render(self, f: torch.Tensor) -> torch.Tensor:
        """[N, D] -> [h*w, D], differentiable in f."""
        return self.render_seen(f[self.cols])

    def render_seen(self, fs: torch.Tensor) -> torch.Tensor:
        """[M, D] features of the seen Gaussians (``f[cols]``) -> [h*w, D], differentiable."""
        return _SparseRender.apply(fs, self)

    def backproject(self, F: torch.Tensor, out: torch.Tensor) -> torch.Tensor:
        """out += W^T F: [h*w, D] into out [N, D], on the rows this view sees; returns out."""
        return out.index_add_(0, self.cols, torch.sparse.mm(self.Wt, F.contiguous()))

    def vote(self, pixel_labels: np.ndarray, candidates: np.ndarray, out: np.ndarray) -> np.ndarray:
        """out[i, j] += w_i [pixel_labels[c_i] == candidates[i, j]] on the Gaussians this
        view sees, w_i its blending weight summed over the view's pixels and c_i the pixel
        of its projected centre (none outside the image). pixel_labels: [h*w] (-1 none);
        candidates: [N, k]; out: [N, k]; returns out."""
        if self.centres is None:
            raise ValueError("these view weights were built without the Gaussians' centres (view_weights gives them)")
        if self._seen_weight is None:
            self._seen_weight = torch.sparse.mm(self.Wt, torch.ones(self.shape[0], 1, dtype=self.Wt.dtype))[:, 0].numpy()
        c = self.centres
        lab = np.where(c >= 0, np.asarray(pixel_labels)[np.maximum(c, 0)], -1)
        cols = self.cols.numpy()
        out[cols] += np.where(lab[:, None] == candidates[cols], self._seen_weight[:, None].astype(np.float64), 0.0)
        return out

    def coverage(self) -> torch.Tensor:
        return torch.sparse.mm(self.W, torch.ones(len(self.cols), 1))[:, 0]


@njit()
def _compact_csr(rows, cols, n_rows, n_cols):
    """A coalesced [n_rows, n_cols] COO (rows, cols [M], by row then column) with its
    columns compacted to those present: (crow [n_rows + 1], local column [M], the present
    columns [C] sorted) as CSR, and its transpose [C, n_rows] as CSR (crow [C + 1], rows
    [M], perm [M]: the transposed entries' positions in the input). A stable counting sort
    by column keeps each column's rows ascending: the coalesced order, in O(M)."""
    m = rows.shape[0]
    crow = np.zeros(n_rows + 1, np.int64)
    remap = np.zeros(n_cols + 1, np.int64)
    for k in range(m):
        crow[rows[k] + 1] += 1
        remap[cols[k] + 1] = 1
    for r in range(n_rows):
        crow[r + 1] += crow[r]
    for c in range(n_cols):
        remap[c + 1] += remap[c]  # remap[c]: how many present columns come before c
    n_seen = remap[n_cols]
    present = np.empty(n_seen, np.int64)
    for c in range(n_cols):
        if remap[c + 1] > remap[c]:
            present[remap[c]] = c
    local = np.empty(m, np.int64)
    tcrow = np.zeros(n_seen + 1, np.int64)
    for k in range(m):
        lc = remap[cols[k]]
        local[k] = lc
        tcrow[lc + 1] += 1
    for c in range(n_seen):
        tcrow[c + 1] += tcrow[c]
    fill = tcrow[:-1].copy()
    trows = np.empty(m, np.int64)
    perm = np.empty(m, np.int64)
    for k in range(m):
        j = fill[local[k]]
        fill[local[k]] = j + 1
        trows[j] = rows[k]
        perm[j] = k
    return crow, local, present, tcrow, trows, perm


class _SparseRender(torch.autograd.Function):
    @staticmethod
    def forward(ctx, f, vw):
        ctx.vw = vw
        return torch.sparse.mm(vw.W, f)

    @staticmethod
    def backward(ctx, g):
        return torch.sparse.mm(ctx.vw.Wt, g.contiguous()), None


def view_weights(st, cameras, min_weight: float = 1e-3, progress: bool = True) -> list[ViewWeights]:
    """Sparse blending weights of each (mask-resolution) camera, with each Gaussian's
    centre pixel there."""

    out = []
    means = st.means.detach().cpu().numpy().astype(np.float64)
    for cam in tqdm(cameras, desc="grouping: view weights", unit="view", disable=not progress):
        vm, K = camera_tensors(cam)
        W = pixel_weights(st.means, st.quats, st.scales, st.opacities, vm, K, cam.width, cam.height,
                          min_weight=min_weight, near_plane=st.near_plane)
        out.append(ViewWeights(W, centre_pixels(cam, means)))
    return out


def centre_pixels(cam, means: np.ndarray) -> np.ndarray:
    """[N] pixel index (y * width + x) of each centre's projection (floored, as the
    view statistics' centres), -1 behind the camera or outside the image. means: [N, 3]."""
    uv, inside = cam.project(means)
    u, v = np.floor(uv[:, 0]), np.floor(uv[:, 1])
    return np.where(inside, v * cam.width + u, -1).astype(np.int64)
