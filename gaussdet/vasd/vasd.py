"""VASD from view statistics and label maps, plus the "GaussDet + bbox" baseline."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from gaussdet.boxes import box_iou
from gaussdet.errors import GaussDetError
from gaussdet.io.detections import Detections
from gaussdet.labelmap import build_label_map
from gaussdet.vasd.stats import VASDConfig, ViewStats


@dataclass
class VASD:
    """Distributions over [background] + prompts for every group of one level.

    per_k: [len(ks), G, 1 + C] normalised distributions (column 0 = background; all
    zero for a group that no valid Gaussian ever saw, or with only background votes
    when the SBR is off); ensemble: [G, 1 + C] their mean over K.
    """

    level: str
    prompts: list[str]
    ks: tuple[int, ...]
    per_k: np.ndarray
    ensemble: np.ndarray
    votes: np.ndarray  # [V, G, 1 + C] significance-weighted label counts per view

    def distribution(self, topk: int | None = None) -> np.ndarray:
        if topk is None:
            return self.ensemble
        if topk not in self.ks:
            raise GaussDetError(f"top-K {topk} was not computed (have {', '.join(map(str, self.ks))}; 0 = all views)")
        return self.per_k[self.ks.index(topk)]


def sample_votes(stats: ViewStats, det: Detections, masks: bool = False, nms_iou: float | None = None) -> np.ndarray:
    """[V, G, 1 + C]: per view and group, significance-weighted counts of the label-map
    values under the floored centres of its valid Gaussians (column 0 = background);
    masks: label maps paint instance masks where detections carry them; nms_iou: boxes of
    different labels overlapping by more than this paint the higher-scoring only
    (:func:`~gaussdet.labelmap.build_label_map`)."""
    C = len(det.prompts)
    G = stats.num_groups
    votes = np.zeros((len(stats.view_names), G, C + 1), np.float64)
    for v, name in enumerate(stats.view_names):
        d = det.images.get(name)
        if d is None:
            raise GaussDetError(f"no detections for view '{name}' (the detection file must cover every view)")
        w, h = stats.sizes[v]
        lm = build_label_map(d, w, h, masks, nms_iou)
        g = stats.group_ids[stats.gid[v]]
        lab = lm[stats.py[v], stats.px[v]] + 1
        votes[v] = np.bincount(g * (C + 1) + lab, weights=stats.sig[v], minlength=G * (C + 1)).reshape(G, C + 1)
    return votes


def aggregate(votes: np.ndarray, visibility: np.ndarray, ks: tuple[int, ...], sbr: bool = True) -> np.ndarray:
    """[len(ks), G, 1 + C]: per K, the normalised sum of votes over each group's top-K views
    (views ranked by s_iv, ties by view order)."""
    V, G, C1 = votes.shape
    order = np.argsort(-visibility, axis=0, kind="stable")  # [V, G] views by s_iv per group
    sorted_votes = np.take_along_axis(votes, order[:, :, None], axis=0)
    csum = np.cumsum(sorted_votes, axis=0)  # [V, G, C1]
    out = np.zeros((len(ks), G, C1))
    for i, k in enumerate(ks):
        kk = V if k == 0 else min(k, V)
        d = csum[kk - 1].copy()
        if not sbr:
            d[:, 0] = 0.0  # background votes discarded
        tot = d.sum(1, keepdims=True)
        out[i] = np.divide(d, tot, out=np.zeros_like(d), where=tot > 0)
    return out


def vasd_from_stats(stats: ViewStats, det: Detections, cfg: VASDConfig = VASDConfig()) -> VASD:
    votes = sample_votes(stats, det, cfg.masks, cfg.label_nms)
    per_k = aggregate(votes, stats.visibility, cfg.ks, cfg.sbr)
    return VASD(stats.level, list(det.prompts), tuple(cfg.ks), per_k, per_k.mean(0), votes)


def bbox_baseline(stats: ViewStats, det: Detections, boxes: np.ndarray | None = None, min_iou: float = 0.0) -> VASD:
    """"GaussDet + bbox" (paper, supplementary D): in every view where a group is visible,
    its box (``boxes`` [V, G, 4], NaN where it has none: the rendered mask's box,
    :func:`gaussdet.vasd.bbox.rendered_boxes`; None: the statistics' footprint boxes) is
    matched to the detection of highest IoU, whose label is the group's vote there (no vote
    where no detection overlaps it by more than ``min_iou``); the distribution is the vote
    histogram over views (majority vote). There is no background class: that is the baseline's weakness the
    paper measures."""

    C = len(det.prompts)
    V, G = stats.visibility.shape
    boxes = stats.boxes if boxes is None else boxes
    votes = np.zeros((V, G, C + 1))
    for v, name in enumerate(stats.view_names):
        d = det.images.get(name)
        seen = np.nonzero((stats.visibility[v] > 0) & np.isfinite(boxes[v]).all(1))[0]
        if d is None or len(d) == 0 or len(seen) == 0:
            continue
        iou = box_iou(boxes[v, seen].astype(np.float64), d.boxes.astype(np.float64))
        best = iou.argmax(1)
        ok = iou[np.arange(len(seen)), best] > min_iou
        votes[v, seen[ok], d.labels[best[ok]] + 1] = 1.0
    tot = votes.sum(0)
    s = tot.sum(1, keepdims=True)
    dist = np.divide(tot, s, out=np.zeros_like(tot), where=s > 0)
    return VASD(stats.level, list(det.prompts), (0,), dist[None], dist, votes)
