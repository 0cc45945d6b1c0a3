"""Discrete semantic label maps from detections (paper, section 4.2).

A view's map starts at -1 (background, kept for the SBR); boxes are sorted by the size
weight w = box height + box width, descending (stable: equal weights keep detection
order), and painted in that order, so smaller boxes end on top of larger ones (small
objects usually stand in front). Boxes are scaled to the map resolution and cast to
integer pixels by truncation with exclusive ends (``map[y1:y2, x1:x2] = label``), as
Open-YOLO 3D's ``construct_label_maps``; boxes are clipped to the map.

Beyond the paper, a detection that carries an instance mask (SAM 3, a COCO file with
``segmentation``) can paint its mask instead of its box (``masks=True``): the same
order, so a label falls on the object's own pixels, not on whatever else its box holds.
A mask is resampled to the map by nearest neighbour at pixel centres.

Also beyond the paper, and off by default (``nms_iou``): where boxes of different labels
overlap by more than an IoU, only the higher-scoring is painted, as a detector's
class-agnostic NMS keeps one label for one object. A detector asked for "candle" boxes
a bottle too, and painted smallest-on-top either box can win; the bottle's own box scores
higher. An image whose detections have no scores (Qwen2.5-VL) is painted as it is.
"""

from __future__ import annotations

import numpy as np
from PIL import Image, ImageDraw

from gaussdet.boxes import cross_label_nms
from gaussdet.io.detections import ImageDetections
from gaussdet.utils.colors import group_colors


def build_label_map(det: ImageDetections, width: int, height: int, masks: bool = False,
                    nms_iou: float | None = None) -> np.ndarray:
    """int32 [height, width] map of prompt indices, -1 = background.

    Args:
        det: boxes [K, 4] xyxy in the image's pixels (``det.width`` x ``det.height``),
            scores [K], and optionally K instance masks.
        width, height: resolution of the map (boxes are scaled from the image size).
        masks: paint a detection's mask where it has one (its box otherwise).
        nms_iou: drop a box when a higher-scoring box of another label overlaps it by more
            than this IoU (None: paint every box, the paper's).
    """
    lm = np.full((height, width), -1, np.int32)
    if len(det) == 0:
        return lm
    if nms_iou is not None:
        det = det.take(cross_label_nms(det.boxes, det.labels, det.scores, nms_iou))
    sx = width / det.width if det.width else 1.0
    sy = height / det.height if det.height else 1.0
    b = det.boxes.astype(np.float64) * [sx, sy, sx, sy]
    w = (b[:, 3] - b[:, 1]) + (b[:, 2] - b[:, 0])
    order = np.argsort(-w, kind="stable")
    x1 = np.clip(b[:, 0].astype(np.int64), 0, width)
    y1 = np.clip(b[:, 1].astype(np.int64), 0, height)
    x2 = np.clip(b[:, 2].astype(np.int64), 0, width)
    y2 = np.clip(b[:, 3].astype(np.int64), 0, height)
    use_masks = masks and det.masks is not None
    if use_masks:
        yi = np.minimum(((np.arange(height) + 0.5) * det.height / height).astype(np.int64), det.height - 1)
        xi = np.minimum(((np.arange(width) + 0.5) * det.width / width).astype(np.int64), det.width - 1)
    for i in order:
        m = det.mask(int(i)) if use_masks else None
        if m is None:
            lm[y1[i] : y2[i], x1[i] : x2[i]] = det.labels[i]
        else:
            lm[m[yi][:, xi]] = det.labels[i]
    return lm


def label_map_image(lm: np.ndarray, prompts: list[str], image: np.ndarray | None = None, alpha: float = 0.55) -> np.ndarray:
    """A coloured rendering of a label map (over the image if given), with a legend."""
    h, w = lm.shape
    pal = (group_colors(np.arange(max(len(prompts), 1)), seed=7) * 255).astype(np.uint8)
    col = np.zeros((h, w, 3), np.uint8)
    fg = lm >= 0
    col[fg] = pal[lm[fg]]
    if image is not None:
        base = np.asarray(Image.fromarray(image).resize((w, h)), np.float32)
        out = base.copy()
        out[fg] = (1 - alpha) * base[fg] + alpha * col[fg]
        col = out.astype(np.uint8)
    im = Image.fromarray(col)
    d = ImageDraw.Draw(im)
    present = sorted(set(np.unique(lm[fg]).tolist()))
    for j, k in enumerate(present[:12]):
        d.rectangle([2, 2 + 12 * j, 10, 10 + 12 * j], fill=tuple(int(x) for x in pal[k]))
        d.text((13, 12 * j), prompts[k][:28], fill=(255, 255, 255))
    return np.asarray(im)
