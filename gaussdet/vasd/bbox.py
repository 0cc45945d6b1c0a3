"""The boxes of the "GaussDet + bbox" baseline (paper, supplementary D): each instance
group's rendered mask in a view, boxed.

A group's rendered mask is what its render looks like in the view, the way the run renders a
selection into a 2D mask: the group's indicator composited with the whole scene (so what
hides it hides it), kept where it reaches ``min_alpha`` (0.5). Its box is matched to the
detection of highest IoU, a match needing IoU > :data:`MATCH_IOU` (0.5, the usual rule for
calling two boxes the same object; the paper names no threshold, and any overlap,
``label_assignment="bbox-overlap"``, lets a group take the label of every box it touches:
with one box per sentence, each neighbour of the target takes the sentence).

The union of the group's valid Gaussians' 3-sigma extents (the view statistics' ``boxes``,
``label_assignment="bbox-footprint"``, any overlap) is another reading, kept to measure the
difference: a group's few stray or faint Gaussians stretch that box well past the object,
while they cover too few pixels, too faintly, to enter the rendered mask.
"""

from __future__ import annotations

import numpy as np
import torch
from tqdm import tqdm

from gaussdet.render.rasterize import rasterize
from gaussdet.render.view import camera_tensors

CHANNELS = 32  # groups rendered per pass: [H, W, 32] floats a view
MATCH_IOU = 0.5


def rendered_boxes(st, cameras, group_ids: np.ndarray, min_alpha: float = 0.5, progress: bool = False) -> np.ndarray:
    """Boxes of each group's rendered mask in each camera.

    Args:
        st: the scene's :class:`~gaussdet.render.view.SceneTensors`.
        cameras: V cameras.
        group_ids: [N] group per Gaussian (-1: none), G groups.
        min_alpha: the rendered indicator's threshold.
    Returns:
        [V, G, 4] float32 pixel boxes (x1, y1, x2, y2), NaN where the group has no pixel.
    """
    ids = torch.as_tensor(np.asarray(group_ids), dtype=torch.long, device=st.means.device)
    G = int(ids.max()) + 1 if len(ids) else 0
    out = np.full((len(cameras), G, 4), np.nan, np.float32)
    for v, cam in enumerate(tqdm(cameras, desc="bbox baseline: rendered masks", unit="view", disable=not progress)):
        vm, K = camera_tensors(cam, st.means.dtype, st.means.device)
        for g0 in range(0, G, CHANNELS):
            g1 = min(G, g0 + CHANNELS)
            keep = (ids >= g0) & (ids < g1)
            feat = torch.zeros(len(ids), g1 - g0, dtype=st.means.dtype, device=st.means.device)
            feat[keep.nonzero()[:, 0], ids[keep] - g0] = 1.0
            acc = rasterize(st.means, st.quats, st.scales, st.opacities, feat, vm, K, cam.width, cam.height,
                            near_plane=st.near_plane).colors
            out[v, g0:g1] = _mask_boxes((acc >= min_alpha).cpu().numpy())
    return out


def _mask_boxes(masks: np.ndarray) -> np.ndarray:
    """[H, W, D] bool -> [D, 4] boxes (x1, y1, x2 + 1, y2 + 1), NaN for an empty mask."""
    rows, cols = masks.any(1), masks.any(0)  # [H, D], [W, D]
    H, W = rows.shape[0], cols.shape[0]
    has = rows.any(0)
    y1, y2 = rows.argmax(0), H - rows[::-1].argmax(0)
    x1, x2 = cols.argmax(0), W - cols[::-1].argmax(0)
    b = np.stack([x1, y1, x2, y2], 1).astype(np.float32)
    b[~has] = np.nan
    return b
