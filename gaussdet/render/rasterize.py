"""Public rendering functions (CPU or CUDA tensors).

All functions render one camera. Tensors may be float32 or float64 (the output has the
input dtype); everything runs without autograd except where stated.

Backends, one set of rules (gsplat 1.5.3's classic compositing): ``"numba"`` (compiled,
multi-threaded CPU kernels; the default for CPU tensors), ``"torch"`` (vectorised tensor
code, CPU or CUDA: the reference, checked against a per-pixel oracle), ``"gsplat"`` (CUDA
tensors, plain renders). ``backend="auto"`` picks gsplat for CUDA tensors when installed,
else torch on CUDA, and numba on the CPU.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import numba
import numpy as np
import torch
from torch import Tensor

from gaussdet.render import _numba, gsplat_backend
from gaussdet.render._project import Projection, project
from gaussdet.render._raster import build_rows, composite, tiles_to_image


@dataclass
class RenderOutput:
    """What :func:`rasterize` returns.

    colors: [H, W, D] composited features (RGB when D = 3) plus T * background.
    alphas: [H, W] 1 - final transmittance.
    depths: [H, W] accumulated camera depth sum(w z) (None unless asked).
    means2d: [N, 2] projected centres (pixels, +0.5 pixel-centre convention).
    radii: [N, 2] int32 per-axis extents, 0 where culled.
    gaussian_depths: [N] camera-space z.
    max_weight: [N] max over pixels of the blending weight alpha * T ("significance").
    sum_weight: [N] sum over pixels of alpha * T (accumulated weight).
    """

    colors: Tensor | None
    alphas: Tensor
    depths: Tensor | None
    means2d: Tensor
    radii: Tensor
    gaussian_depths: Tensor
    max_weight: Tensor
    sum_weight: Tensor


@dataclass
class GroupWeights:
    """What :func:`isolated_group_weights` returns: per-Gaussian max and accumulated
    weight as if each group were rendered alone ([N] each), plus the projection."""

    max_weight: Tensor
    sum_weight: Tensor
    means2d: Tensor
    radii: Tensor
    gaussian_depths: Tensor


def rasterize(
    means: Tensor,
    quats: Tensor,
    scales: Tensor,
    opacities: Tensor,
    colors: Tensor | None,
    viewmat: Tensor,
    K: Tensor,
    width: int,
    height: int,
    *,
    background: Tensor | None = None,
    render_depth: bool = False,
    near_plane: float = 0.01,
    far_plane: float = 1e10,
    eps2d: float = 0.3,
    alpha_max: float = 0.99,
    tile_size: int | None = None,
    backend: str = "auto",
) -> RenderOutput:
    """Render one view with gsplat's classic compositing.

    Args:
        means: [N, 3] world positions.
        quats: [N, 4] wxyz quaternions (normalised here).
        scales: [N, 3] linear scales.
        opacities: [N] in [0, 1].
        colors: [N, D] post-activation features (RGB, or any D channels), or None
            to compute only alpha and the per-Gaussian weights.
        viewmat: [4, 4] world-to-camera (OpenCV).
        K: [3, 3] intrinsics.
        width, height: image size.
        background: [D] added as T_final * background.
        alpha_max: alpha clamp (0.99 as INRIA and gsplat >= 1.6; 0.999 for gsplat <= 1.5.3).
        tile_size: screen tile side (default 16 for numba, 8 for torch); it changes
            speed only, never a pixel.
        backend: "numba" (CPU), "torch", "gsplat" (CUDA tensors, gsplat 1.5.3: alpha
            clamp 0.999) or "auto" (see the module docstring).
    """
    _check(means, quats, scales, opacities, colors)
    _check_backend(backend, means)
    if backend == "gsplat" or (backend == "auto" and means.is_cuda):
        if backend == "gsplat" or gsplat_backend.available():
            if render_depth:
                raise ValueError("render_depth is implemented by the torch backend only (backend='torch')")
            c, a, m2, r, d, wmax, wsum = gsplat_backend.rasterize_gsplat(
                means, quats, scales, opacities, colors, viewmat, K, width, height, background, near_plane,
                far_plane, eps2d)
            return RenderOutput(c, a, None, m2, r, d, wmax, wsum)
    with torch.no_grad():
        proj = _project(means, quats, scales, opacities, viewmat, K, width, height, eps2d, near_plane, far_plane)
        if _use_numba(backend, means):
            return _rasterize_numba(proj, colors, width, height, tile_size or 16, alpha_max, background, render_depth)
        tile_size = tile_size or 8
        rows = build_rows(proj, width, height, tile_size)
        feats = colors
        if render_depth:
            dcol = proj.depths[:, None]
            feats = dcol if feats is None else torch.cat([feats.to(means.dtype), dcol], dim=1)
        comp = composite(rows, proj, width, height, tile_size, feats, alpha_max, per_pixel=True)
        T = tiles_to_image(comp.T, width, height, tile_size)
        out_c = out_d = None
        if comp.colors is not None:
            img = tiles_to_image(comp.colors, width, height, tile_size)
            if render_depth:
                out_d = img[..., -1]
                img = img[..., :-1]
            if colors is not None:
                out_c = img
                if background is not None:
                    out_c = out_c + T[..., None] * background.to(img.dtype)
        return RenderOutput(out_c, 1.0 - T, out_d, proj.means2d, proj.radii, proj.depths, comp.max_weight, comp.sum_weight)


def isolated_group_weights(
    means: Tensor,
    quats: Tensor,
    scales: Tensor,
    opacities: Tensor,
    group_ids: Tensor,
    viewmat: Tensor,
    K: Tensor,
    width: int,
    height: int,
    *,
    near_plane: float = 0.01,
    far_plane: float = 1e10,
    eps2d: float = 0.3,
    alpha_max: float = 0.99,
    tile_size: int | None = None,
    min_weight: float = 0.0,
    backend: str = "auto",
) -> GroupWeights:
    """Per-Gaussian weights as if every instance group were rendered alone, in one pass.

    Transmittance at a pixel comes only from Gaussians of the same group, so a Gaussian
    hidden behind another object keeps its full weight. This is GaussDet's significance
    for view filtering (paper, section 4.3). Gaussians with a negative group id are
    treated as a group of their own (-1 -> one extra group).

    Args:
        group_ids: [N] int group id per Gaussian.
        min_weight: weights needed only above this value (the significance threshold):
            a pixel stops once its transmittance falls to it, which ends deep rows early.
            ``max_weight`` is exact wherever it exceeds ``min_weight`` and at most
            ``min_weight`` elsewhere; ``sum_weight`` is then a lower bound. 0 = exact.
        backend: "numba" (CPU), "torch" (CPU or CUDA) or "auto" (numba for CPU tensors,
            torch for CUDA tensors: one pass with rows = (tile, group), never a per-group loop).
        (others as :func:`rasterize`)
    Returns:
        :class:`GroupWeights` with max_weight [N], sum_weight [N].
    """
    _check(means, quats, scales, opacities, None)
    _check_backend(backend, means, allow_gsplat=False)
    if group_ids.shape != opacities.shape:
        raise ValueError(f"group_ids has shape {tuple(group_ids.shape)}, expected {tuple(opacities.shape)}")
    with torch.no_grad():
        proj = _project(means, quats, scales, opacities, viewmat, K, width, height, eps2d, near_plane, far_plane)
        g = group_ids.long()
        g = torch.where(g < 0, g.max().clamp_min(0) + 1, g) if len(g) else g
        if _use_numba(backend, means):
            wmax, wsum = _isolated_numba(proj, g, width, height, tile_size or 16, alpha_max, min_weight)
            return GroupWeights(wmax, wsum, proj.means2d, proj.radii, proj.depths)
        tile_size = tile_size or 8
        rows = build_rows(proj, width, height, tile_size, group_ids=g)
        comp = composite(rows, proj, width, height, tile_size, None, alpha_max, per_pixel=False, t_stop=min_weight)
        return GroupWeights(comp.max_weight, comp.sum_weight, proj.means2d, proj.radii, proj.depths)


def pixel_weights(
    means: Tensor,
    quats: Tensor,
    scales: Tensor,
    opacities: Tensor,
    viewmat: Tensor,
    K: Tensor,
    width: int,
    height: int,
    *,
    near_plane: float = 0.01,
    far_plane: float = 1e10,
    eps2d: float = 0.3,
    alpha_max: float = 0.99,
    tile_size: int | None = None,
) -> Tensor:
    """The blending weights of one view as a sparse matrix.

    Feature rendering is linear in the features: ``F = W @ f`` with
    ``W[p, i] = alpha_i(p) T_i(p)``. Precomputing ``W`` once per view at the training
    (mask) resolution lets per-Gaussian features be trained with plain sparse matmuls.
    To render at a lower resolution pass a scaled camera (``Camera.scaled``).

    Returns:
        Coalesced sparse COO tensor [H * W, N] (row-major pixel index ``y * W + x``).
    """
    _check(means, quats, scales, opacities, None)
    n = means.shape[0]
    with torch.no_grad():
        proj = _project(means, quats, scales, opacities, viewmat, K, width, height, eps2d, near_plane, far_plane)
        tile_size = tile_size or 8
        rows = build_rows(proj, width, height, tile_size)
        comp = composite(rows, proj, width, height, tile_size, None, alpha_max, per_pixel=True, collect_pixels=True)
        if comp.pix_index:
            idx = torch.stack([torch.cat(comp.pix_index), torch.cat(comp.pix_gid)])
            val = torch.cat(comp.pix_w)
        else:
            idx = torch.zeros(2, 0, dtype=torch.long, device=means.device)
            val = means.new_zeros(0)
        return torch.sparse_coo_tensor(idx, val, (width * height, n), check_invariants=False).coalesce()


def _project(means, quats, scales, opacities, viewmat, K, width, height, eps2d, near, far) -> Projection:
    dt = means.dtype
    return project(
        means, quats.to(dt), scales.to(dt), opacities.to(dt), viewmat.to(dt), K.to(dt),
        int(width), int(height), eps2d, near, far,
    )


def _check(means, quats, scales, opacities, colors) -> None:
    n = means.shape[0]
    if means.ndim != 2 or means.shape[1] != 3:
        raise ValueError(f"means must be [N, 3], got {tuple(means.shape)}")
    for name, t, shape in (("quats", quats, (n, 4)), ("scales", scales, (n, 3)), ("opacities", opacities, (n,))):
        if tuple(t.shape) != shape:
            raise ValueError(f"{name} must be {list(shape)}, got {tuple(t.shape)}")
    if colors is not None and (colors.ndim != 2 or colors.shape[0] != n):
        raise ValueError(f"colors must be [N, D], got {tuple(colors.shape)}")


BACKENDS = ("auto", "numba", "torch", "gsplat")
CPU_BACKEND_ENV = "GAUSSDET_CPU_BACKEND"


def _check_backend(backend: str, means: Tensor, allow_gsplat: bool = True) -> None:
    if backend not in BACKENDS or (backend == "gsplat" and not allow_gsplat):
        raise ValueError(f"unknown backend '{backend}' (auto, numba, torch{', gsplat' if allow_gsplat else ''})")
    if backend == "numba" and means.is_cuda:
        raise ValueError("the numba backend renders CPU tensors; use backend='torch' or 'gsplat' for CUDA")


def _use_numba(backend: str, means: Tensor) -> bool:
    """On CPU tensors "auto" means numba, unless $GAUSSDET_CPU_BACKEND=torch (the reference)."""
    if backend == "auto" and not means.is_cuda:
        choice = os.environ.get(CPU_BACKEND_ENV, "numba")
        if choice not in ("numba", "torch"):
            raise ValueError(f"${CPU_BACKEND_ENV} must be 'numba' or 'torch', got '{choice}'")
        return choice == "numba"
    return backend == "numba"


def _tiles(proj: Projection, width: int, height: int, ts: int):
    """Per-Gaussian tile ranges and the depth order of the Gaussians that touch a tile."""
    tw, th = (width + ts - 1) // ts, (height + ts - 1) // ts
    m, e = proj.means2d.double(), proj.extent.double()
    x0 = torch.floor((m[:, 0] - e[:, 0]) / ts).clamp(0, tw).long()
    x1 = torch.ceil((m[:, 0] + e[:, 0]) / ts).clamp(0, tw).long()
    y0 = torch.floor((m[:, 1] - e[:, 1]) / ts).clamp(0, th).long()
    y1 = torch.ceil((m[:, 1] + e[:, 1]) / ts).clamp(0, th).long()
    finite = torch.isfinite(proj.conics).all(1) & torch.isfinite(proj.opacities) & torch.isfinite(m).all(1)
    ok = proj.visible & finite & (x1 > x0) & (y1 > y0)  # the fast-math kernels see finite values only
    order = torch.argsort(proj.depths, stable=True)  # equal depths keep index order, as gsplat's radix sort
    order = order[ok[order]]
    start, ids = _numba.bin_tiles(order.numpy(), x0.numpy(), x1.numpy(), y0.numpy(), y1.numpy(), tw, tw * th)
    return start, ids, tw, th


def _params(proj: Projection):
    """(mean x, mean y, conic a, b, c, opacity, box half-width, half-height), float64 [N] each."""
    f = lambda t: np.ascontiguousarray(t.detach().cpu().numpy(), dtype=np.float64)  # noqa: E731
    return (f(proj.means2d[:, 0]), f(proj.means2d[:, 1]), f(proj.conics[:, 0]), f(proj.conics[:, 1]),
            f(proj.conics[:, 2]), f(proj.opacities), f(proj.extent[:, 0]), f(proj.extent[:, 1]))


def _rasterize_numba(proj: Projection, colors, width, height, ts, alpha_max, background, render_depth) -> RenderOutput:
    dt = proj.means2d.dtype
    n = proj.means2d.shape[0]
    start, ids, tw, th = _tiles(proj, width, height, ts)
    parts = [] if colors is None else [colors.detach().to(torch.float64)]
    if render_depth:
        parts.append(proj.depths.to(torch.float64)[:, None])
    feats = torch.cat(parts, 1).numpy() if parts else np.zeros((n, 0))
    img, T, wmax, pairs = _numba.composite(start, ids, _numba.tile_order(tw * th), *_params(proj),
                                          np.ascontiguousarray(feats), width, height, tw, ts, float(alpha_max),
                                          numba.get_num_threads())
    img_t = torch.from_numpy(img)
    T_t = torch.from_numpy(T)
    out_c = out_d = None
    if render_depth:
        out_d = img_t[..., -1].to(dt)
        img_t = img_t[..., :-1]
    if colors is not None:
        out_c = img_t
        if background is not None:
            out_c = out_c + T_t[..., None] * background.to(torch.float64)
        out_c = out_c.to(dt)
    return RenderOutput(out_c, (1.0 - T_t).to(dt), out_d, proj.means2d, proj.radii, proj.depths,
                        torch.from_numpy(wmax.max(0)).to(dt), torch.from_numpy(_numba.sum_pairs(ids, pairs, n)).to(dt))


def _isolated_numba(proj: Projection, g: Tensor, width, height, ts, alpha_max, t_stop):
    dt = proj.means2d.dtype
    start, ids, tw, th = _tiles(proj, width, height, ts)
    ng = int(g.max()) + 1 if len(g) else 1
    wmax, pairs = _numba.isolated(start, ids, _numba.tile_order(tw * th), *_params(proj),
                                 np.ascontiguousarray(g.numpy(), dtype=np.int32), ng, width, height, tw, ts,
                                 float(alpha_max), float(t_stop), numba.get_num_threads())
    wsum = _numba.sum_pairs(ids, pairs, len(g))
    return torch.from_numpy(wmax.max(0)).to(dt), torch.from_numpy(wsum).to(dt)
