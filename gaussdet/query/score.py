"""From a query's VASD column to a per-Gaussian selection (paper, supplementary B).

1. Group score: the group's VASD value for the query class, ``score_norm="max"``
   (divided by the group's largest class value, background included, as Open-YOLO 3D
   normalises by the maximum; our default, chosen by measurement: see
   benchmarks/vasd.py) or ``"sum"`` (the distribution normalised to sum 1).
2. Gaussian score: its group's score, averaged over grouping levels.
3. Scores below ``threshold`` (0.5) are set to 0; the map is min-max normalised over all
   Gaussians, so the weakest kept group is not zeroed.
4. A 3D bilateral filter over the 16 nearest neighbours (position, score):
   w_ij = exp(-|x_i - x_j|^2 / 2 s_s^2) exp(-(s_i - s_j)^2 / 2 s_r^2), normalised;
   s_s defaults to ``sigma_spatial_scale`` times the scene's median 16-NN distance.
5. The selection is the filtered map >= ``select_threshold``.
6. Beyond the paper: a sentence that names one object (or n: "the two mugs") keeps that
   many objects of the selection, its connected parts (Gaussians within twice the
   scene's 16-NN distance of each other) with the largest score sums
   (``count_objects``; :mod:`gaussdet.query.targets` reads the count).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from gaussdet.errors import ConfigError
from gaussdet.query.knn import NeighborIndex
from gaussdet.utils.params import Real, validate


@dataclass(frozen=True)
class QueryConfig:
    threshold: float = 0.5
    score_norm: str = "max"
    bilateral: bool = True
    sigma_spatial_scale: float = 1.0
    sigma_spatial: float | None = None
    sigma_range: float = 0.5
    select_threshold: float = 0.5
    topk: int | None = None  # a single K instead of the ensemble (ablation)
    # A referring sentence's groups weighted by its head category's label score (beyond
    # the paper): "off", "gate" (groups scoring >= prior_threshold for the category only)
    # or "soft" (multiplied by that score). Off by default: where the detector misreads a
    # category from most views, as real ones do, the gate shuts out the sentence's own
    # object (the calibrated preset, docs/benchmarks.md).
    referring_prior: str = "off"
    prior_threshold: float = 0.5
    # A view-dependent sentence ("the leftmost mug") answered in each output view from the
    # view_neighbors views nearest it (beyond the paper; 0 = off, one 3D answer for all).
    view_neighbors: int = 12
    # ... with each near view's votes carried to the output view by the rank of the group
    # it names among the head category's (query/viewpoint.py; beyond the paper). Off by
    # default: it ranks the groups the label VASD gives the category, which errors that
    # persist across views get wrong, and on the calibrated preset it does not pay.
    view_transfer: bool = False
    # "Not here" (beyond the paper): a text is answered with nothing when no group, at any
    # level, scores presence_threshold (its label share over its largest share, background
    # included): some group must hold the text as its dominant label. The paper's rule is
    # the selection threshold alone (0.5). Chosen on the simulated benchmark
    # (docs/benchmarks.md).
    presence_threshold: float = 0.95
    # A sentence naming one object (or n) selects at most that many: the connected parts of
    # the selection with the largest score sums (beyond the paper; "all the mugs" and
    # plurals select every part). Off by default: with the prior and the view transfer off,
    # removing it raised the cluttered preset's Ref-LeRF past the worst-case rule on one seed.
    count_objects: bool = False

    _constraints = {"threshold": Real(0, 1), "select_threshold": Real(0, 1), "prior_threshold": Real(0, 1),
                    "presence_threshold": Real(0, 1),
                    "sigma_range": Real(0, closed="neither"), "sigma_spatial_scale": Real(0, closed="neither")}

    def __post_init__(self):
        validate(self, self._constraints)
        if self.score_norm not in ("max", "sum"):
            raise ConfigError(f"score_norm must be 'max' or 'sum', got '{self.score_norm}'")
        if self.referring_prior not in ("off", "gate", "soft"):
            raise ConfigError(f"referring_prior must be off, gate or soft, got '{self.referring_prior}'")
        if self.view_neighbors < 0:
            raise ConfigError(f"view_neighbors must be >= 0, got {self.view_neighbors}")

    def paper(self) -> "QueryConfig":
        """The paper's choices: referring expressions without a prior, one 3D answer each."""
        return replace(self, referring_prior="off", view_neighbors=0, view_transfer=False,
                       presence_threshold=self.threshold, count_objects=False)


@dataclass
class QueryResult:
    query: str
    scores: np.ndarray  # [N] final (filtered) score in [0, 1]
    selected: np.ndarray  # [N] bool
    group_scores: dict  # level -> [G] score before thresholding
    reason: str | None = None  # why nothing is selected (None when something is)
    best: float = 0.0  # the best group's score at any level: the evidence for "here"

    @property
    def empty(self) -> bool:
        return not bool(self.selected.any())


def group_score(dist: np.ndarray, col: int, norm: str) -> np.ndarray:
    """[G, 1 + C] distribution, class column -> [G] score in [0, 1]."""
    v = dist[:, col]
    if norm == "sum":
        return v.copy()
    mx = dist.max(1)
    return np.divide(v, mx, out=np.zeros_like(v), where=mx > 0)


def score_query(query: str, levels: dict[str, np.ndarray], dists: dict[str, np.ndarray], col: int,
                index: NeighborIndex | None, cfg: QueryConfig = QueryConfig(),
                prior: dict[str, np.ndarray] | None = None, presence: bool = True,
                objects: int | None = None) -> QueryResult:
    """Args:
        levels: level -> [N] group ids; dists: level -> [G, 1 + C] VASD; col: the query's
        column (1 + prompt index); index: the neighbour graph (None skips the filter);
        prior: level -> [G] weights in [0, 1] multiplying the group scores (None: none);
        presence: apply ``cfg.presence_threshold`` ("not here" below it), else the
        selection threshold alone; objects: keep at most this many connected parts of the
        selection, those with the largest score sums (None: all; needs ``index``).
    """
    n = len(next(iter(levels.values())))
    s = np.zeros(n, np.float64)
    gs = {}
    for lv, ids in levels.items():
        g = group_score(dists[lv], col, cfg.score_norm)
        if prior is not None:
            g = g * prior[lv]
        gs[lv] = g
        s += np.where(ids >= 0, g[np.maximum(ids, 0)], 0.0)
    s /= len(levels)
    # Presence is judged per group and level, not on the level average: an object that is one
    # group at levels s and m but part of a larger one at l is still some group's dominant label.
    best = max((float(g.max()) for lv, g in gs.items() if len(g) and (levels[lv] >= 0).any()), default=0.0)
    s[s < cfg.threshold] = 0.0
    lo, hi = (s.min(), s.max()) if n else (0.0, 0.0)
    need = max(cfg.threshold, cfg.presence_threshold) if presence else cfg.threshold
    if hi <= 0 or best < need:  # nothing here answers it: an empty answer, and why
        why = (f"best group {best:.2f} < {need:g}" if best < need else
               f"no Gaussian's score, averaged over levels, reaches {cfg.threshold:g}")
        return QueryResult(query, np.zeros(n, np.float32), np.zeros(n, bool), gs,
                           f"nothing in this scene supports it; {why}", best)
    s = (s - lo) / (hi - lo) if hi > lo else np.ones_like(s)
    if cfg.bilateral and index is not None:
        sigma_s = cfg.sigma_spatial if cfg.sigma_spatial is not None else cfg.sigma_spatial_scale * index.median_nn
        s = bilateral_filter(s, index, sigma_s, cfg.sigma_range)
    sel = s >= cfg.select_threshold
    if objects is not None and index is not None:
        sel = largest_objects(sel, s, index, objects)
    reason = None if sel.any() else f"no Gaussian reaches the selection threshold {cfg.select_threshold:g}"
    return QueryResult(query, s.astype(np.float32), sel, gs, reason, best)


def category_prior(dist: np.ndarray, col: int, cfg: QueryConfig) -> np.ndarray:
    """[G] weights of a referring sentence's groups from its head category's column of the
    label space's VASD (``cfg.referring_prior``: gate or soft)."""
    g = group_score(dist, col, cfg.score_norm)
    if cfg.referring_prior == "gate":
        return (g >= cfg.prior_threshold).astype(np.float64)
    return g


def largest_objects(sel: np.ndarray, s: np.ndarray, index: NeighborIndex, n: int) -> np.ndarray:
    """[N] bool: the ``n`` connected parts of ``sel`` ([N] bool) with the largest sums of
    ``s`` ([N] score). Two selected Gaussians are connected when one is among the other's
    16 nearest neighbours within twice the scene's 16-NN distance: an object's Gaussians
    touch, separate objects do not (touching objects stay one part, so nothing of a
    target is cut off)."""
    rows = np.nonzero(sel)[0]
    if len(rows) == 0:
        return sel
    at = np.full(len(sel), -1, np.int64)
    at[rows] = np.arange(len(rows))
    nb = at[index.idx[rows]]  # [S, k] neighbour's place among the selected, -1 outside
    near = (nb >= 0) & (index.dist2[rows] <= (2.0 * index.median_nn) ** 2)
    i = np.repeat(np.arange(len(rows)), nb.shape[1])[near.ravel()]
    graph = coo_matrix((np.ones(len(i), np.int8), (i, nb[near])), shape=(len(rows), len(rows)))
    count, part = connected_components(graph, directed=False)
    if count <= n:
        return sel
    mass = np.bincount(part, weights=s[rows], minlength=count)
    keep = np.argsort(-mass, kind="stable")[:n]
    out = np.zeros_like(sel)
    out[rows[np.isin(part, keep)]] = True
    return out


def bilateral_filter(s: np.ndarray, index: NeighborIndex, sigma_s: float, sigma_r: float) -> np.ndarray:
    """Filter only the rows that have a non-zero neighbour; all others stay 0."""
    rows = index.rows_touching(np.nonzero(s > 0)[0])
    out = np.zeros_like(s)
    if len(rows) == 0:
        return out
    nb = index.idx[rows]
    sn = s[nb]
    w = np.exp(-index.dist2[rows] / (2 * sigma_s * sigma_s) - (sn - s[rows, None]) ** 2 / (2 * sigma_r * sigma_r))
    out[rows] = (w * sn).sum(1) / w.sum(1)
    return out
