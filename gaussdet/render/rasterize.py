"""Public rendering functions (torch backend; CPU or CUDA tensors).

All functions render one camera. Tensors may be float32 or float64 (the output has the
input dtype); everything runs without autograd except where stated.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from gaussdet.render import gsplat_backend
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
    tile_size: int = 8,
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
        backend: "torch", "gsplat" (CUDA tensors, gsplat 1.5.3: alpha clamp 0.999) or
            "auto" (gsplat for CUDA tensors when it is installed, else torch).
    """
    _check(means, quats, scales, opacities, colors)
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
    tile_size: int = 8,
    min_weight: float = 0.0,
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
        (others as :func:`rasterize`)
    Returns:
        :class:`GroupWeights` with max_weight [N], sum_weight [N].
    """
    _check(means, quats, scales, opacities, None)
    if group_ids.shape != opacities.shape:
        raise ValueError(f"group_ids has shape {tuple(group_ids.shape)}, expected {tuple(opacities.shape)}")
    with torch.no_grad():
        proj = _project(means, quats, scales, opacities, viewmat, K, width, height, eps2d, near_plane, far_plane)
        g = group_ids.long()
        g = torch.where(g < 0, g.max().clamp_min(0) + 1, g) if len(g) else g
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
    tile_size: int = 8,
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
