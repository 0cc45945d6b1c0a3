"""Axis-aligned box geometry shared by detectors, SAM masks, VASD and the synthetic checks:
IoU and greedy non-maximum suppression: plain, class-wise and across labels."""

from __future__ import annotations

import numpy as np


def box_iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """[A, 4] x [B, 4] xyxy -> [A, B] IoU."""
    x1 = np.maximum(a[:, None, 0], b[None, :, 0])
    y1 = np.maximum(a[:, None, 1], b[None, :, 1])
    x2 = np.minimum(a[:, None, 2], b[None, :, 2])
    y2 = np.minimum(a[:, None, 3], b[None, :, 3])
    inter = np.clip(x2 - x1, 0, None) * np.clip(y2 - y1, 0, None)
    area = lambda z: (z[:, 2] - z[:, 0]) * (z[:, 3] - z[:, 1])  # noqa: E731
    return inter / np.maximum(area(a)[:, None] + area(b)[None, :] - inter, 1e-9)


def nms(boxes: np.ndarray, scores: np.ndarray, iou: float) -> np.ndarray:
    """Greedy NMS; returns kept indices sorted by descending score."""
    order = np.argsort(-scores, kind="stable")
    keep = []
    while len(order):
        i = order[0]
        keep.append(i)
        if len(order) == 1:
            break
        ov = box_iou(boxes[i][None].astype(np.float64), boxes[order[1:]].astype(np.float64))[0]
        order = order[1:][ov <= iou]
    return np.asarray(keep, np.int64)


def classwise_nms(boxes, labels, scores, iou):
    keep = []
    for c in np.unique(labels):
        idx = np.nonzero(labels == c)[0]
        keep.extend(idx[nms(boxes[idx], scores[idx], iou)].tolist())
    return np.sort(np.asarray(keep, np.int64))


def cross_label_nms(boxes: np.ndarray, labels: np.ndarray, scores: np.ndarray, iou: float) -> np.ndarray:
    """Indices (ascending) of the boxes that no higher-scoring box of another label overlaps
    by more than ``iou``; all of them when any score is missing (NaN).
    boxes: [K, 4] xyxy; labels: [K]; scores: [K]."""
    k = len(boxes)
    if k < 2 or not np.isfinite(scores).all():
        return np.arange(k)
    order = np.argsort(-scores, kind="stable")
    b = boxes[order].astype(np.float64)
    ov = box_iou(b, b)
    rival = (ov > iou) & (labels[order][:, None] != labels[order][None, :])
    keep = np.ones(k, bool)
    for i in range(k):  # greedy: only a kept box suppresses
        if keep[i]:
            keep[i + 1 :] &= ~rival[i, i + 1 :]
    return np.sort(order[keep])
