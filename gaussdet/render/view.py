"""Rendering the io types: a :class:`GaussianModel` seen from a :class:`Camera`."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from gaussdet.io.cameras import Camera
from gaussdet.io.gaussians import GaussianModel
from gaussdet.render._project import sh_to_color
from gaussdet.render.rasterize import RenderOutput, pixel_weights, rasterize


# The renderer's near plane (INRIA's and gsplat's 0.01) in scene units; a scene less than
# NEAR_SHARE^-1 units across gets that share of its size instead, so a scene a few
# millimetres across is not culled whole (the views stage frames it that close).
NEAR_PLANE = 0.01
NEAR_SHARE = 0.01


@dataclass
class SceneTensors:
    """Activated Gaussian parameters as tensors, converted once for many views, and the
    scene's near plane (:func:`scene_near_plane`), which every render of it uses."""

    means: Tensor
    quats: Tensor
    scales: Tensor
    opacities: Tensor
    sh: Tensor
    near_plane: float = NEAR_PLANE

    def __len__(self) -> int:
        return self.means.shape[0]


def scene_tensors(g: GaussianModel, device: str | torch.device = "cpu", dtype: torch.dtype = torch.float32) -> SceneTensors:
    f = lambda a: torch.as_tensor(np.ascontiguousarray(a), dtype=dtype, device=device)  # noqa: E731
    return SceneTensors(f(g.means), f(g.quats), f(g.scales), f(g.opacities), f(g.sh), scene_near_plane(g.means))


def scene_near_plane(means: np.ndarray) -> float:
    """The near plane of a scene whose centres are ``means`` [N, 3]: :data:`NEAR_PLANE`, or
    :data:`NEAR_SHARE` of the scene's size (the diagonal of its 1-99 percentile box, so a
    few strays do not decide) when that is smaller."""
    m = np.asarray(means, np.float64)
    m = m[np.isfinite(m).all(1)]
    if len(m) == 0:
        return NEAR_PLANE
    size = float(np.linalg.norm(np.percentile(m, 99, axis=0) - np.percentile(m, 1, axis=0)))
    return min(NEAR_PLANE, NEAR_SHARE * size) if size > 0 else NEAR_PLANE


def camera_tensors(cam: Camera, dtype=torch.float32, device="cpu") -> tuple[Tensor, Tensor]:
    return (torch.as_tensor(cam.viewmat, dtype=dtype, device=device), torch.as_tensor(cam.K, dtype=dtype, device=device))


def render_view(
    scene: SceneTensors | GaussianModel,
    cam: Camera,
    *,
    features: Tensor | None = None,
    background: tuple[float, ...] | None = None,
    render_depth: bool = False,
    **kwargs,
) -> RenderOutput:
    """Render ``cam``: RGB from SH (view-dependent, INRIA convention) unless ``features``
    [N, D] are given. ``kwargs`` go to :func:`gaussdet.render.rasterize`."""
    st = scene if isinstance(scene, SceneTensors) else scene_tensors(scene)
    vm, K = camera_tensors(cam, st.means.dtype, st.means.device)
    if features is None:
        campos = torch.linalg.inv(vm)[:3, 3]
        colors = sh_to_color(st.sh, st.means, campos)
    else:
        colors = features
    bg = None if background is None else torch.tensor(background, dtype=st.means.dtype, device=st.means.device)
    kwargs.setdefault("near_plane", st.near_plane)
    return rasterize(
        st.means, st.quats, st.scales, st.opacities, colors, vm, K, cam.width, cam.height,
        background=bg, render_depth=render_depth, **kwargs,
    )


def to_uint8(img: Tensor) -> np.ndarray:
    return (img.clamp(0, 1) * 255.0 + 0.5).to(torch.uint8).cpu().numpy()


def render_label_map(
    scene: SceneTensors,
    cam: Camera,
    labels: Tensor,
    num_labels: int,
    min_alpha: float = 0.5,
    **kwargs,
) -> tuple[Tensor, Tensor]:
    """Per-pixel label with the largest summed blending weight (full-scene render,
    occlusion included); -1 where the labelled Gaussians' total alpha < ``min_alpha``.

    Args:
        labels: [N] int label per Gaussian, -1 = unlabelled (contributes to no label).
    Returns:
        label map [H, W] int64 and its weight [H, W].
    """
    vm, K = camera_tensors(cam, scene.means.dtype, scene.means.device)
    kwargs.setdefault("near_plane", scene.near_plane)
    lab = labels.long()
    if num_labels <= 64:
        # Few labels: composite one-hot features (cheap, D = num_labels channels).
        onehot = torch.zeros(len(lab), num_labels, dtype=scene.means.dtype, device=scene.means.device)
        keep = lab >= 0
        onehot[keep.nonzero()[:, 0], lab[keep]] = 1.0
        acc = rasterize(scene.means, scene.quats, scene.scales, scene.opacities, onehot, vm, K,
                        cam.width, cam.height, **kwargs).colors
    else:

        Wm = pixel_weights(scene.means, scene.quats, scene.scales, scene.opacities, vm, K, cam.width, cam.height, **kwargs)
        pix, gid = Wm.indices()
        w = Wm.values()
        lg = lab[gid]
        keep = lg >= 0
        acc = torch.zeros(cam.width * cam.height * num_labels, dtype=w.dtype)
        acc.index_add_(0, pix[keep] * num_labels + lg[keep], w[keep])
        acc = acc.reshape(cam.height, cam.width, num_labels)
    best_w, best = acc.max(-1)
    total = acc.sum(-1)
    best = torch.where(total >= min_alpha, best, torch.full_like(best, -1))
    return best, best_w
