"""Group repair from the label votes (beyond the paper).

A merged instance group (two touching objects, an object with a piece of the table) can
only be all right or all wrong. Its Gaussians' own votes tell the parts apart: summed
over the views in which a Gaussian is valid, the label map under its centre votes mostly
for its own object (or for the background). A group whose voting Gaussians fall into
several dominant labels, each held by enough of them, is split by label, keeping a part
beside the largest only when it is spatially solid (:class:`RepairConfig`'s coherence
guard: detector noise bends votes in scattered patches, two merged objects are two solid
regions); Gaussians that never voted for any kept label join the part of their nearest
voting neighbour. The
parts' view statistics come from the same valid Gaussians, centres and significances
(no new renders), so their VASD is computed from the same votes.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
from scipy.spatial import cKDTree

from gaussdet.errors import ConfigError
from gaussdet.io.detections import Detections
from gaussdet.labelmap import build_label_map


@dataclass(frozen=True)
class RepairConfig:
    """min_fraction: a part holds at least this share of its group's voting Gaussians;
    min_size: and at least this many Gaussians.

    Two guards against splitting on detector noise (#26; 0 turns one off):
    min_coherence (on, 0.6): a part other than the largest is kept only when at least this
    share of its Gaussians have most of their 8 nearest voting neighbours in the group on
    the same label (two merged objects are two solid regions; votes bent by noise are
    scattered);
    min_share (off): a voting Gaussian counts for a part only when its dominant label holds
    at least this share of its own votes (a Gaussian torn between labels is not evidence);
    max_cross (off: 1): where the largest part and another both hold object labels, the
    other is kept only when at most this share of its Gaussians' votes go to the largest
    part's label (an object misread from some views carries both labels on the same
    Gaussians; two merged objects barely vote for each other). A part against background
    is never judged by it: that is the split of an object from the table it touches;
    max_misread (off: 1): every part beside the largest judged view by view, both ways: of
    the views in which most of its Gaussians vote its label, the share in which most of the
    largest part's Gaussians vote that label too, and of the views in which most of the
    largest part's Gaussians vote the largest part's label, the share in which most of its
    own vote it too. A detector that misreads or misses an object from some viewpoints
    does so for all of it there (both shares near 1: the part is the object seen from those
    viewpoints, background included, a miss); two merged objects get a label each in the
    same view (both near 0). The part is kept only when the larger share is at most this.
    One way alone misses a part that votes the largest part's label in most of the views
    where the largest part holds it, and holds its own label only in views where the
    largest part does not vote it."""

    min_fraction: float = 0.2
    min_size: int = 20
    min_share: float = 0.0
    min_coherence: float = 0.6
    max_cross: float = 1.0
    max_misread: float = 1.0

    def __post_init__(self):
        if not 0 < self.min_fraction <= 0.5:
            raise ConfigError(f"repair min_fraction must be in (0, 0.5], got {self.min_fraction}")
        if self.min_size < 1:
            raise ConfigError(f"repair min_size must be >= 1, got {self.min_size}")
        for name in ("min_share", "min_coherence", "max_cross", "max_misread"):
            if not 0 <= getattr(self, name) <= 1:
                raise ConfigError(f"repair {name} must be in [0, 1], got {getattr(self, name)}")


def view_labels(stats, det: Detections, masks: bool = False, nms_iou: float | None = None) -> list[np.ndarray]:
    """Per view v: [len(stats.gid[v])] int64, the label under each valid Gaussian's centre
    (0 = background, c + 1 = prompt c); masks and nms_iou as in ``sample_votes``."""
    out = []
    for v, name in enumerate(stats.view_names):
        w, h = stats.sizes[v]
        out.append(build_label_map(det.images[name], w, h, masks, nms_iou)[stats.py[v], stats.px[v]].astype(np.int64)
                   + 1)
    return out


def gaussian_votes(stats, det: Detections, masks: bool = False, nms_iou: float | None = None,
                   labels: list[np.ndarray] | None = None) -> np.ndarray:
    """[N, 1 + C] per Gaussian: significance-weighted label-map votes summed over the
    views in which it is valid (column 0 = background); masks and nms_iou as in
    ``sample_votes``; labels: :func:`view_labels`, when already at hand."""
    C1 = len(det.prompts) + 1
    n = len(stats.group_ids)
    labels = view_labels(stats, det, masks, nms_iou) if labels is None else labels
    out = np.zeros(n * C1, np.float64)
    for v, lab in enumerate(labels):
        out += np.bincount(stats.gid[v].astype(np.int64) * C1 + lab, weights=stats.sig[v], minlength=n * C1)
    return out.reshape(n, C1)


def split_groups(group_ids: np.ndarray, votes: np.ndarray, means: np.ndarray,
                 cfg: RepairConfig = RepairConfig(), views: tuple | None = None) -> np.ndarray:
    """[N] new group ids (-1 kept): every group split into its well-supported dominant
    labels. Args: group_ids [N]; votes [N, 1 + C] (:func:`gaussian_votes`); means [N, 3];
    views: (gid, labels, sig), per view the valid Gaussians, :func:`view_labels` and their
    significance (``ViewStats.gid``, ``.sig``), needed by the misread guard."""
    ids = np.asarray(group_ids)
    out = np.full(len(ids), -1, np.int64)
    G = int(ids.max()) + 1 if (ids >= 0).any() else 0
    misread = None
    if cfg.max_misread < 1:
        if views is None:
            raise ConfigError("the repair's misread guard needs each view's labels (split_groups(views=...))")
        misread = misread_share(ids, votes, *views)
    order = np.argsort(ids, kind="stable")
    bounds = np.searchsorted(ids[order], np.arange(G + 1))
    nxt = 0
    for g in range(G):
        members = order[bounds[g] : bounds[g + 1]]
        if len(members) == 0:
            continue
        part = _parts(votes[members], means[members], cfg, None if misread is None else misread[g])
        out[members] = nxt + part
        nxt += int(part.max()) + 1
    return out


def _parts(h: np.ndarray, x: np.ndarray, cfg: RepairConfig, misread: np.ndarray | None = None) -> np.ndarray:
    """[M] part index (0..P-1) of one group's members; misread [1 + C]: the group's row of
    :func:`misread_share` (the misread guard on)."""
    m = len(h)
    voting = h.sum(1) > 0
    nv = int(voting.sum())
    if nv == 0:
        return np.zeros(m, np.int64)
    hv = h[voting]
    dom = hv.argmax(1)
    counted = np.ones(nv, bool)
    if cfg.min_share > 0:
        counted = hv.max(1) >= cfg.min_share * hv.sum(1)
    counts = np.bincount(dom[counted], minlength=h.shape[1])
    kept = np.nonzero(counts >= max(cfg.min_size, cfg.min_fraction * nv))[0]
    if len(kept) <= 1:
        return np.zeros(m, np.int64)
    kept = kept[np.argsort(-counts[kept], kind="stable")]  # the largest part keeps index 0
    if cfg.max_cross < 1 and kept[0] != 0:  # column 0 is background
        hc, dc = hv[counted], dom[counted]
        cross = {int(lab): hc[dc == lab, kept[0]].sum() / max(hc[dc == lab].sum(), 1e-12) for lab in kept[1:]}
        kept = np.array([lab for i, lab in enumerate(kept) if i == 0 or lab == 0 or cross[int(lab)] <= cfg.max_cross],
                        np.int64)
        if len(kept) <= 1:
            return np.zeros(m, np.int64)
    if misread is not None:  # every pair, background included (an object part missed from the views that see it)
        kept = np.array([lab for i, lab in enumerate(kept) if i == 0 or misread[lab] <= cfg.max_misread], np.int64)
        if len(kept) <= 1:
            return np.zeros(m, np.int64)
    if cfg.min_coherence > 0:
        coh = _coherence(x[voting][counted], dom[counted])
        kept = np.array([lab for i, lab in enumerate(kept) if i == 0 or coh.get(int(lab), 0.0) >= cfg.min_coherence],
                        np.int64)
        if len(kept) <= 1:
            return np.zeros(m, np.int64)
    hk = h[:, kept]
    decided = hk.sum(1) > 0
    part = np.full(m, -1, np.int64)
    part[decided] = hk[decided].argmax(1)
    if (~decided).any():
        _, nn = cKDTree(x[decided]).query(x[~decided])
        part[~decided] = part[decided][nn]
    return part


def misread_share(group_ids: np.ndarray, votes: np.ndarray, gid: list, labels: list, sig: list) -> np.ndarray:
    """[G, 1 + C] per group and label b, the larger of two shares (0 where no view counts):
    of the views in which most of the group's Gaussians whose dominant label is b vote b,
    the share in which most of the Gaussians of the group's largest part vote b too; and
    of the views in which most of the largest part's Gaussians vote its label a, the share
    in which most of part b's vote a too.

    A Gaussian's part is its dominant label (the argmax of its summed votes); the largest
    part's label is the group's most common one. Majorities are significance-weighted."""
    ids = np.asarray(group_ids)
    G = int(ids.max()) + 1 if (ids >= 0).any() else 0
    C1 = votes.shape[1]
    voting = (votes.sum(1) > 0) & (ids >= 0)
    dom = np.where(voting, votes.argmax(1), -1)
    count = np.bincount(ids[voting] * C1 + dom[voting], minlength=G * C1).reshape(G, C1)
    largest = count.argmax(1)  # [G]
    rows = np.arange(G)
    held, both = np.zeros((2, G, C1)), np.zeros((2, G, C1))  # [0]: in the part's views, [1]: in the largest's
    for gv, lab, w in zip(gid, labels, sig):
        g, d = ids[gv], dom[gv]
        ok = d >= 0
        g, d, lab, w = g[ok], d[ok], lab[ok], np.asarray(w, np.float64)[ok]
        key = g * C1 + d
        total = np.bincount(key, w, G * C1).reshape(G, C1)  # part (g, d) visible here
        own = np.bincount(key, w * (lab == d), G * C1).reshape(G, C1)  # ... voting its own label
        to_a = np.bincount(key, w * (lab == largest[g]), G * C1).reshape(G, C1)  # ... voting the largest's
        in_largest = d == largest[g]
        to = np.bincount(g[in_largest] * C1 + lab[in_largest], w[in_largest], G * C1).reshape(G, C1)
        big = total[rows, largest][:, None]  # [G, 1] the largest part's weight here
        holds = (own > 0.5 * total) & (total > 0) & (big > 0)
        big_holds = (own[rows, largest][:, None] > 0.5 * big) & (total > 0)
        held += holds, big_holds
        both += holds & (to > 0.5 * big), big_holds & (to_a > 0.5 * total)
    return (both / np.maximum(held, 1)).max(0)


def _coherence(x: np.ndarray, lab: np.ndarray, k: int = 8) -> dict[int, float]:
    """label -> share of its Gaussians whose k nearest neighbours (among x) mostly share it."""
    kk = min(k + 1, len(x))
    if kk < 2:
        return {int(v): 1.0 for v in np.unique(lab)}
    _, nn = cKDTree(x).query(x, kk)
    same = (lab[nn[:, 1:]] == lab[:, None]).mean(1) > 0.5
    return {int(v): float(same[lab == v].mean()) for v in np.unique(lab)}


def repaired_stats(stats, new_ids: np.ndarray):
    """The :class:`~gaussdet.vasd.stats.ViewStats` of the parts: the same valid Gaussians per view, visibility
    s_iv recounted per part. (Footprint boxes are not kept: the bbox baseline needs
    whole groups.)"""
    G = int(new_ids.max()) + 1
    sizes = np.bincount(new_ids[new_ids >= 0], minlength=G).astype(np.float64)
    vis = np.zeros((len(stats.view_names), G), np.float32)
    for v in range(len(stats.view_names)):
        vis[v] = np.bincount(new_ids[stats.gid[v]], minlength=G) / np.maximum(sizes, 1)
    return replace(stats, group_ids=new_ids.astype(np.int32), visibility=vis,
                   boxes=np.full((len(stats.view_names), G, 4), np.nan, np.float32),
                   meta={**stats.meta, "repaired": True, "groups_before": stats.num_groups})
