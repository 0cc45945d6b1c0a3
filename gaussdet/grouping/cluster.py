"""From instance features to instance groups.

HDBSCAN (LaGa, paper supplementary A): per level, every mask of every training view gets
a prototype (normalised mean of its pixels' normalised rendered features); prototypes
are clustered with HDBSCAN (min_cluster_size 5, cluster_selection_epsilon 0.1/0.2/0.3
for s/m/l, otherwise defaults: min_samples = min_cluster_size, 'eom'); a cluster centre
is the normalised mean of its members; every Gaussian takes the centre of highest
cosine (hard argmax).

Which Gaussian feature meets the centres (``group_assignment``): ``"feature"`` is LaGa's, the
Gaussian's own (segment-normalised prefix) feature. Training only constrains weighted
*sums* of features, so a single Gaussian's feature can be far from what its pixels show;
``"rendered"`` (our default) uses the Gaussian's back-projected feature, the
blending-weighted mean over all views of the normalised rendered features of the pixels
it contributes to. On the synthetic small scene (300 iterations) the object-level
best-match IoU rose from 0.63 to 0.94 (benchmarks/grouping.py reports both).

Which centre a Gaussian takes (``vote_candidates``, beyond LaGa, #26): the rendered feature
field is smooth, so a Gaussian on the edge of an object (the table just around a toy
car's base) can land nearer the object's centre than its own. With 2 (our default) its
two nearest centres are candidates and the masks decide, as the paper's VASD reads labels
under projected centres: over the views with masks, each votes for the candidate whose
clustered mask lies under the Gaussian's projected centre, weighted by the Gaussian's
blending weight in that view (an occluded Gaussian, whose centre falls on the occluder's
mask, weighs little); the nearest wins ties and where neither gets a vote. 1 is the hard
argmax. Votes from the whole footprint instead of the centre moved objects' edge
Gaussians onto the table, a ring of lost pixels on the demo scene (README).

HDBSCAN comes from the ``hdbscan`` package, the implementation LaGa pins, and only from it:
scikit-learn 1.9's HDBSCAN crashed (TypeError in its epsilon search) on the cluttered
scenes' prototypes, and results must not depend on what else is installed.

k-means (OpenGaussian-style): k-means on [normalised level feature, w * normalised xyz].
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import hdbscan
import numpy as np
import torch
from sklearn.cluster import KMeans
from tqdm import tqdm

from gaussdet.errors import ConfigError, GaussDetError
from gaussdet.grouping.features import LEVEL_PREFIX, level_feature, segment_normalize
from gaussdet.grouping.groups import Groups

EPSILON = {"s": 0.1, "m": 0.2, "l": 0.3, "default": 0.1}


@dataclass(frozen=True)
class ClusterConfig:
    min_cluster_size: int = 5
    epsilon: tuple[tuple[str, float], ...] = tuple(EPSILON.items())
    group_assignment: str = "rendered"  # or "feature" (LaGa)
    vote_candidates: int = 2  # nearest centres the masks choose between (1 = hard argmax, LaGa)

    def __post_init__(self):
        if self.group_assignment not in ("rendered", "feature"):
            raise ConfigError(f"group_assignment must be 'rendered' or 'feature', got '{self.group_assignment}'")
        if self.min_cluster_size < 2:
            raise ConfigError(f"min_cluster_size must be >= 2, got {self.min_cluster_size}")
        if self.vote_candidates < 1:
            raise ConfigError(f"vote_candidates must be >= 1 (1 = the nearest centre), got {self.vote_candidates}")

    def paper(self) -> "ClusterConfig":
        """LaGa's rule: every Gaussian takes its nearest centre."""
        return replace(self, vote_candidates=1)


def level_views(features: torch.Tensor, weights, targets, levels: list[str], single_level: bool,
                rendered: bool = True, progress: bool = False):
    """Every view rendered once for all levels: per level, the prototypes of its masks
    over all views (normalised mean of their pixels' normalised rendered features) and,
    when ``rendered``, each Gaussian's back-projected feature (the blending-weighted mean
    over views of the normalised rendered features of the pixels it blends into; a
    Gaussian seen nowhere keeps its own). A level reads a prefix of the same rendered
    features, so one render a view serves all.

    Args:
        features: [N, 32]; weights: one ViewWeights a view; targets: a view's
            {level: [h*w] mask id (-1 none)}, as many as views or fewer.
    Returns:
        ({level: ([M, d] prototypes, [M, 2] (view, mask id))}, {level: [N, d]} or None).
    """
    g = segment_normalize(features, single_level)
    dims = {lv: 32 if single_level else LEVEL_PREFIX[lv] for lv in levels}
    protos, index = {lv: [] for lv in levels}, {lv: [] for lv in levels}
    acc = {lv: torch.zeros(features.shape[0], dims[lv]) for lv in levels} if rendered else None
    for v, W in enumerate(tqdm(weights, desc="grouping: mask prototypes", unit="view", disable=not progress)):
        R = W.render(g)
        for lv in levels:
            F = torch.nn.functional.normalize(R[:, :dims[lv]], dim=-1)
            if rendered:
                W.backproject(F, acc[lv])
            if v >= len(targets):
                continue
            ids = torch.as_tensor(targets[v][lv])
            valid = ids >= 0
            if not bool(valid.any()):
                continue
            K = int(ids.max()) + 1
            sums = torch.zeros(K, dims[lv]).index_add_(0, ids[valid], F[valid])
            present = torch.bincount(ids[valid], minlength=K) > 0
            protos[lv].append(torch.nn.functional.normalize(sums[present], dim=-1))
            index[lv].append(np.stack([np.full(int(present.sum()), v), np.nonzero(present.numpy())[0]], 1))
    out = {}
    for lv in levels:
        if not protos[lv]:
            raise GaussDetError(f"no masks at level '{lv}' to cluster")
        out[lv] = (torch.cat(protos[lv]).numpy(), np.concatenate(index[lv]))
    if not rendered:
        return out, None
    back = {}
    for lv in levels:
        seen = acc[lv].norm(dim=-1) > 1e-8
        own = level_feature(features, lv, single_level)
        back[lv] = torch.where(seen[:, None], torch.nn.functional.normalize(acc[lv], dim=-1), own)
    return out, back


def hdbscan_labels(X: np.ndarray, min_cluster_size: int, epsilon: float) -> np.ndarray:
    """[M, d] prototypes -> [M] cluster labels (-1 = noise), with the ``hdbscan`` package."""
    return hdbscan.HDBSCAN(min_cluster_size=min_cluster_size, cluster_selection_epsilon=epsilon).fit_predict(X)


def group_gaussians(features: torch.Tensor, weights, targets, levels: list[str], single_level: bool,
                    cfg: ClusterConfig = ClusterConfig(), progress: bool = True) -> Groups:
    eps = dict(cfg.epsilon)
    out = Groups({}, meta={"method": "hdbscan", "assignment": cfg.group_assignment, "min_cluster_size": cfg.min_cluster_size,
                           "vote_candidates": cfg.vote_candidates, "epsilon": {lv: eps[lv] for lv in levels},
                           "single_level": single_level})
    out.features = features.numpy().astype(np.float32)
    views, back = level_views(features, weights, targets, levels, single_level, cfg.group_assignment == "rendered",
                              progress)
    for lv in tqdm(levels, desc="grouping: HDBSCAN", unit="level", disable=not progress):
        protos, index = views[lv]
        if len(protos) < cfg.min_cluster_size:
            raise GaussDetError(f"level '{lv}': only {len(protos)} masks over all views; "
                                f"HDBSCAN needs at least {cfg.min_cluster_size} (more views or masks needed)")
        labels = hdbscan_labels(protos.astype(np.float64), cfg.min_cluster_size, eps[lv])
        k = int(labels.max()) + 1
        if k == 0:
            raise GaussDetError(f"level '{lv}': HDBSCAN found no clusters among {len(protos)} masks")
        centers = np.stack([protos[labels == i].mean(0) for i in range(k)])
        centers /= np.linalg.norm(centers, axis=1, keepdims=True).clip(1e-12)
        if back is not None:
            gf = back.pop(lv).numpy()
        else:
            gf = level_feature(features, lv, single_level).numpy()
        name = "0" if single_level else lv
        cand = nearest_centres(gf, centers, min(cfg.vote_candidates, k))
        if cand.shape[1] > 1:
            votes = mask_votes(weights, targets, lv, index, labels, cand)
            pick = np.where(votes.max(1) > 0, votes.argmax(1), 0)  # ties and no votes: the nearer
            ids = cand[np.arange(len(cand)), pick]
        else:
            ids = cand[:, 0]
        out.levels[name] = ids.astype(np.int32)
        out.centers[name] = centers.astype(np.float32)
        out.mask_to_cluster[name] = np.concatenate([index, labels[:, None]], 1).astype(np.int32)
    return out


def nearest_centres(gf: np.ndarray, centers: np.ndarray, n: int, chunk: int = 1 << 14) -> np.ndarray:
    """[N, n] indices of each row's ``n`` centres of highest cosine, nearest first (ties:
    the lower index, as argmax). gf: [N, d]; centers: [K, d], both normalised. In row
    chunks, so no [N, K] matrix is held at LeRF scale."""
    out = np.empty((len(gf), n), np.int64)
    for i in range(0, len(gf), chunk):
        sim = gf[i : i + chunk] @ centers.T
        out[i : i + chunk] = np.argmax(sim, 1)[:, None] if n == 1 else np.argsort(-sim, 1, kind="stable")[:, :n]
    return out


def mask_votes(weights, targets, level: str, index: np.ndarray, labels: np.ndarray, cand: np.ndarray) -> np.ndarray:
    """[N, k] votes of each Gaussian for each of its candidate centres over the views with
    masks: its blending weight in each view whose mask under its projected centre is
    clustered into that candidate (:meth:`ViewWeights.vote`).

    Args: weights: one ViewWeights a view; targets: a view's {level: [h*w] mask id};
        index: [M, 2] (view, mask id) of the level's masks; labels: [M] their cluster (-1
        noise); cand: [N, k] candidate centres per Gaussian.
    """
    votes = np.zeros(cand.shape, np.float64)
    order = np.argsort(index[:, 0], kind="stable")
    bounds = np.searchsorted(index[order, 0], np.arange(len(targets) + 1))
    for v in range(min(len(weights), len(targets))):
        rows = order[bounds[v] : bounds[v + 1]]
        if len(rows) == 0:
            continue
        ids = np.asarray(targets[v][level])
        lut = np.full(int(ids.max()) + 1, -1, np.int64)
        lut[index[rows, 1]] = labels[rows]
        weights[v].vote(np.where(ids >= 0, lut[np.maximum(ids, 0)], -1), cand, votes)
    return votes


def kmeans_groups(features: np.ndarray, means: np.ndarray, k: int, pos_weight: float = 0.5, level: str = "m",
                  single_level: bool = False, seed: int = 0) -> Groups:
    """OpenGaussian-style grouping: k-means on [level feature, pos_weight * xyz / scene extent]."""

    if k < 1:
        raise GaussDetError("k-means needs k >= 1")
    f = level_feature(torch.as_tensor(features), level, single_level).numpy()
    xyz = (means - means.mean(0)) / max(float(np.ptp(means, axis=0).max()), 1e-9)
    X = np.concatenate([f, pos_weight * xyz], 1).astype(np.float64)
    km = KMeans(n_clusters=min(k, len(X)), n_init=3, random_state=seed).fit(X)
    name = "0" if single_level else level
    return Groups({name: km.labels_.astype(np.int32)}, {name: km.cluster_centers_.astype(np.float32)},
                  features.astype(np.float32), meta={"method": "kmeans", "k": k, "pos_weight": pos_weight,
                                                     "level": level})
