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
import threading
from dataclasses import dataclass

import numba
import numpy as np
import torch
from torch import Tensor

from gaussdet.render import _numba, gsplat_backend
from gaussdet.render._project import RasterSettings, View, project
from gaussdet.render._raster import build_rows, composite, tiles_to_image
from gaussdet.utils.jit import announce_compile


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


def _view(means, quats, scales, opacities, colors, viewmat, K, width, height, settings: dict,
          allow_gsplat: bool = False) -> View:
    """The shared preamble: shapes and backend checked, the settings read."""
    s = RasterSettings(**settings)
    _check(means, quats, scales, opacities, colors)
    _check_backend(s.backend, means, allow_gsplat)
    return View(means, quats, scales, opacities, viewmat, K, width, height, s)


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
    **settings,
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
        render_depth: also composite camera depth (torch and numba backends).
        settings: :class:`RasterSettings` (near_plane, far_plane, eps2d, alpha_max,
            tile_size, backend).
    """
    v = _view(means, quats, scales, opacities, colors, viewmat, K, width, height, settings, allow_gsplat=True)
    s = v.s
    if s.backend == "gsplat" or (s.backend == "auto" and means.is_cuda):
        if s.backend == "gsplat" or gsplat_backend.available():
            if render_depth:
                raise ValueError("render_depth is implemented by the torch backend only (backend='torch')")
            c, a, m2, r, d, wmax, wsum = gsplat_backend.rasterize_gsplat(
                means, quats, scales, opacities, colors, viewmat, K, width, height, background, s.near_plane,
                s.far_plane, s.eps2d)
            return RenderOutput(c, a, None, m2, r, d, wmax, wsum)
    with torch.no_grad():
        if _use_numba(s.backend, means):
            _announce_compile("render")
            return _rasterize_numba(v, colors, background, render_depth)
        proj = project(v)
        tile_size = v.tiles(False)
        rows = build_rows(proj, width, height, tile_size)
        feats = colors
        if render_depth:
            dcol = proj.depths[:, None]
            feats = dcol if feats is None else torch.cat([feats.to(means.dtype), dcol], dim=1)
        comp = composite(rows, proj, width, height, tile_size, feats, s.alpha_max, per_pixel=True)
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
    min_weight: float = 0.0,
    **settings,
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
        settings: :class:`RasterSettings`; its backend "numba" (CPU), "torch" (CPU or
            CUDA) or "auto" (numba for CPU tensors, torch for CUDA tensors: one pass with
            rows = (tile, group), never a per-group loop).
        (others as :func:`rasterize`)
    Returns:
        :class:`GroupWeights` with max_weight [N], sum_weight [N].
    """
    v = _view(means, quats, scales, opacities, None, viewmat, K, width, height, settings)
    if group_ids.shape != opacities.shape:
        raise ValueError(f"group_ids has shape {tuple(group_ids.shape)}, expected {tuple(opacities.shape)}")
    with torch.no_grad():
        g = group_ids.long()
        g = torch.where(g < 0, g.max().clamp_min(0) + 1, g) if len(g) else g
        if _use_numba(v.s.backend, means):
            _announce_compile("isolated")
            return _isolated_numba(v, g, min_weight)
        proj = project(v)
        tile_size = v.tiles(False)
        rows = build_rows(proj, width, height, tile_size, group_ids=g)
        comp = composite(rows, proj, width, height, tile_size, None, v.s.alpha_max, per_pixel=False,
                         t_stop=min_weight)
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
    min_weight: float = 0.0,
    **settings,
) -> Tensor:
    """The blending weights of one view as a sparse matrix.

    Feature rendering is linear in the features: ``F = W @ f`` with
    ``W[p, i] = alpha_i(p) T_i(p)``. Precomputing ``W`` once per view at the training
    (mask) resolution lets per-Gaussian features be trained with plain sparse matmuls.
    To render at a lower resolution pass a scaled camera (``Camera.scaled``).

    Args:
        min_weight: keep only the weights >= it (0 keeps every nonzero weight).
        settings: :class:`RasterSettings`; its backend "numba" (CPU), "torch" (CPU or
            CUDA) or "auto".
        (others as :func:`rasterize`)
    Returns:
        Coalesced sparse COO tensor [H * W, N] (row-major pixel index ``y * W + x``).
    """
    v = _view(means, quats, scales, opacities, None, viewmat, K, width, height, settings)
    n = means.shape[0]
    with torch.no_grad():
        if _use_numba(v.s.backend, means):
            _announce_compile("pixel_weights")
            return _pixel_weights_numba(v, min_weight)
        proj = project(v)
        tile_size = v.tiles(False)
        rows = build_rows(proj, width, height, tile_size)
        comp = composite(rows, proj, width, height, tile_size, None, v.s.alpha_max, per_pixel=True,
                         collect_pixels=True)
        if comp.pix_index:
            idx = torch.stack([torch.cat(comp.pix_index), torch.cat(comp.pix_gid)])
            val = torch.cat(comp.pix_w)
        else:
            idx = torch.zeros(2, 0, dtype=torch.long, device=means.device)
            val = means.new_zeros(0)
        if min_weight > 0:
            keep = val >= min_weight
            idx, val = idx[:, keep], val[keep]
        return torch.sparse_coo_tensor(idx, val, (width * height, n), check_invariants=False).coalesce()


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


# What each kernel takes to compile on first use (seconds, the 2-core development machine:
# benchmarks/results/compile.json); the inputs of the one-line notice below.
_COMPILE_S = {"_project_rows": 1.6, "_fix_runs": 0.3, "_records_rows": 0.4, "_bin_count": 0.2, "_bin_fill": 0.2,
              "composite": 8.5, "_per_gaussian_rows": 0.2, "sum_pairs": 0.3, "isolated": 13.2, "pixel_pairs": 6.9,
              "sort_pixel_pairs": 0.6}
_PREPARE = ("_project_rows", "_fix_runs", "_records_rows", "_bin_count", "_bin_fill")
_KERNEL_SETS = {
    "render": (_PREPARE + ("composite", "_per_gaussian_rows", "sum_pairs"), "the CPU renderer"),
    "isolated": (_PREPARE + ("isolated", "_per_gaussian_rows", "sum_pairs"), "the CPU renderer's isolated-groups pass"),
    "pixel_weights": (_PREPARE + ("pixel_pairs", "sort_pixel_pairs"), "the CPU renderer's pixel weights"),
}
_PAIRS_PER_PIXEL = [32.0]  # the pixel weights' buffer size: the last view's triplets a pixel, x 1.25


def _announce_compile(kind: str) -> None:
    """One line before a compile the user waits for (:func:`~gaussdet.utils.jit.announce_compile`),
    once per kernel set and process."""
    names, what = _KERNEL_SETS[kind]
    announce_compile(what, {n: getattr(_numba, n) for n in names}, _COMPILE_S)


_SCRATCH = threading.local()


def _scratch(name: str, shape: tuple, dtype) -> np.ndarray:
    """A per-thread working array reused from view to view (contents undefined). A fresh
    one costs its page faults every view: ~30 ms a LeRF-size view, 5-6 % of it. Only the
    kernels' internal arrays come from here, never a result; :func:`release_scratch`
    frees them (~250 MB a thread after a 1M-Gaussian view)."""
    bufs = _SCRATCH.__dict__.setdefault("bufs", {})
    size = int(np.prod(shape))
    buf = bufs.get(name)
    if buf is None or buf.size < size or buf.dtype != np.dtype(dtype):
        buf = np.empty(size + size // 4, dtype)  # room for the next, slightly larger view
        bufs[name] = buf
    return buf[:size].reshape(shape)


def release_scratch() -> None:
    """Free this thread's reused kernel working arrays."""
    _SCRATCH.__dict__.pop("bufs", None)


def _numba_prepare(v: View, feats, with_depth, want_proj=True):
    """Project with the compiled kernel, order the visible Gaussians by depth, build their
    records and bin them into ts-pixel tiles (and, with ``want_proj``, the projected means,
    radii and depths as tensors: [N]-size copies the pixel weights do not use)."""
    means, width, height, ts = v.means, v.width, v.height, v.tiles(True)
    if not 1 <= ts <= _numba.MAX_TILE:
        raise ValueError(f"the numba backend's tiles are 1 to {_numba.MAX_TILE} pixels wide, got tile_size={ts}")
    dt = means.dtype
    arr = lambda t: np.ascontiguousarray(t.detach().to(dt).numpy())  # noqa: E731
    f64 = lambda t: np.ascontiguousarray(t.detach().to(torch.float64).numpy())  # noqa: E731
    n = means.shape[0]
    prj, depths, radii, tiles, ok = _numba.project(
        arr(means), arr(v.quats), arr(v.scales), arr(v.opacities), f64(v.viewmat), f64(v.K), int(width), int(height),
        float(v.s.eps2d), float(v.s.near_plane), float(v.s.far_plane), ts, _scratch("prj", (n, _numba.REC), np.float64),
        _scratch("tiles", (n, 4), np.int32))
    tw, th = (width + ts - 1) // ts, (height + ts - 1) // ts
    order = _numba.depth_order(depths, ok)
    v = len(order)
    rec = _scratch("rec", (v, _numba.REC + feats.shape[1] + int(with_depth)), np.float64)
    rtiles = _scratch("rtiles", (v, 4), np.int32)
    n_pairs = _numba.records(prj, tiles, order, feats, depths, with_depth, rec, rtiles)
    ids = _scratch("ids", (n_pairs,), np.int32)
    start = _numba.bin_tiles(rtiles, tw, tw * th, numba.get_num_threads(), ids)
    proj = None
    if want_proj:
        proj = (torch.from_numpy(np.ascontiguousarray(prj[:, :2])).to(dt), torch.from_numpy(radii),
                torch.from_numpy(depths).to(dt))
    return rec, order, start, ids, tw, th, proj


def _work_buffers(v: int, m: int):
    """The kernels' per-thread max weights [threads, V] and per-pair sums [M] (scratch)."""
    return (_scratch("wmax", (numba.get_num_threads(), v), np.float64), _scratch("pair_sum", (m,), np.float64))


def _per_gaussian(order, wmax, ids, pairs, n, dt):
    """Per-record max (over threads) and pair sums, scattered back to all N Gaussians."""
    npdt = torch.empty(0, dtype=dt).numpy().dtype
    out_max, out_sum = np.zeros(n, npdt), np.zeros(n, npdt)
    _numba.per_gaussian(order, wmax, ids, pairs, out_max, out_sum)
    return torch.from_numpy(out_max), torch.from_numpy(out_sum)


def _rasterize_numba(v: View, colors, background, render_depth) -> RenderOutput:
    means, width, height, ts = v.means, v.width, v.height, v.tiles(True)
    dt = means.dtype
    npdt = torch.empty(0, dtype=dt).numpy().dtype
    n = means.shape[0]
    # float64 features whatever the colours' dtype: one compiled signature of records()
    feats = np.zeros((n, 0)) if colors is None else np.ascontiguousarray(colors.detach().numpy(), dtype=np.float64)
    rec, order, start, ids, tw, th, (m2, radii, depths) = _numba_prepare(v, feats, render_depth)
    D = rec.shape[1] - _numba.REC
    bg = np.zeros(D)
    if colors is not None and background is not None:
        bg[:colors.shape[1]] = background.detach().double().cpu().numpy()
    img = np.empty((height, width, D), npdt)
    img[...] = bg.astype(npdt)
    alphas = np.zeros((height, width), npdt)
    wmax, pairs = _work_buffers(len(order), len(ids))
    _numba.composite(start, ids, _numba.tile_order(tw * th), rec, D, width, height, tw, ts, float(v.s.alpha_max),
                     numba.get_num_threads(), bg, img, alphas, wmax, pairs)
    img_t = torch.from_numpy(img)
    out_c = out_d = None
    if render_depth:
        out_d = img_t[..., -1]
        img_t = img_t[..., :-1]
    if colors is not None:
        out_c = img_t
    wmax_t, wsum_t = _per_gaussian(order, wmax, ids, pairs, n, dt)
    return RenderOutput(out_c, torch.from_numpy(alphas), out_d, m2, radii, depths, wmax_t, wsum_t)


def _isolated_numba(v: View, g: Tensor, t_stop) -> GroupWeights:
    means, width, height, ts = v.means, v.width, v.height, v.tiles(True)
    dt = means.dtype
    n = means.shape[0]
    rec, order, start, ids, tw, th, (m2, radii, depths) = _numba_prepare(v, np.zeros((n, 0)), False)
    ng = int(g.max()) + 1 if len(g) else 1
    groups = np.ascontiguousarray(g.numpy()[order], dtype=np.int32)  # by record
    wmax, pairs = _work_buffers(len(order), len(ids))
    _numba.isolated(start, ids, _numba.tile_order(tw * th), rec, groups, ng, width, height, tw, ts, float(v.s.alpha_max),
                    float(t_stop), numba.get_num_threads(), wmax, pairs)
    wmax_t, wsum_t = _per_gaussian(order, wmax, ids, pairs, n, dt)
    return GroupWeights(wmax_t, wsum_t, m2, radii, depths)


def _pixel_weights_numba(v: View, min_weight) -> Tensor:
    means, width, height, ts = v.means, v.width, v.height, v.tiles(True)
    n = means.shape[0]
    rec, order, start, ids, tw, th, _ = _numba_prepare(v, np.zeros((n, 0)), False, want_proj=False)
    perm = _numba.tile_order(tw * th)
    args = (start, ids, perm, rec, width, height, tw, ts, float(v.s.alpha_max), float(min_weight))
    threads = numba.get_num_threads()
    # One pass into per-thread buffers sized from the last view's triplets a pixel (a
    # second pass only when a thread's share outgrows them: the first counted it exactly)
    cap = int(_PAIRS_PER_PIXEL[0] * width * height / threads) + 4096
    used = np.zeros(threads, np.int64)
    for _ in range(2):
        bufs = (_scratch("pp_pix", (threads, cap), np.int32), _scratch("pp_rec", (threads, cap), np.int32),
                _scratch("pp_w", (threads, cap), np.float64))
        _numba.pixel_pairs(*args, *bufs, used)
        if used.max() <= cap:
            break
        cap = int(used.max())
    total = int(used.sum())
    if total:  # an empty view (a camera facing away) says nothing about the next one's size
        _PAIRS_PER_PIXEL[0] = 1.25 * used.max() * threads / max(width * height, 1)
    idx, val = np.empty((2, total), np.int64), np.empty(total)
    _numba.sort_pixel_pairs(*bufs, used, order, width * height, idx[0], idx[1], val)
    return torch.sparse_coo_tensor(torch.from_numpy(idx), torch.from_numpy(val).to(means.dtype), (width * height, n),
                                   is_coalesced=True, check_invariants=False)
