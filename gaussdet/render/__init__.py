"""Rendering: an exact CPU/torch rasterizer with per-Gaussian contributions.

``rasterize`` (RGB / features / alpha / depth + per-Gaussian max and accumulated
weight), ``isolated_group_weights`` (the same weights with each instance group rendered
alone, all groups in one pass), ``pixel_weights`` (the sparse pixel-by-Gaussian weight
matrix for feature training) and ``render_view`` (a :class:`GaussianModel` and a
:class:`Camera` in, an image out). Their shared keyword options (near and far planes,
2D dilation, alpha clamp, tile size, backend) are one :class:`RasterSettings`.
"""

from gaussdet.render._project import RasterSettings
from gaussdet.render.rasterize import (
    GroupWeights,
    RenderOutput,
    isolated_group_weights,
    pixel_weights,
    rasterize,
)
from gaussdet.render.view import SceneTensors, render_view, scene_tensors

__all__ = [
    "GroupWeights", "RasterSettings", "RenderOutput", "SceneTensors", "isolated_group_weights", "pixel_weights",
    "rasterize", "render_view", "scene_tensors",
]
