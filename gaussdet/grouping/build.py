"""Building instance groups (``gaussdet group``): masks -> instance features -> instance
groups (paper, supplementary A).

Resumable: the trained features are checkpointed (``features_cache``, with the key of
what they were trained from) before clustering, so an interrupted run only redoes the
clustering, and a checkpoint from other inputs is never reused.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from gaussdet.errors import READ_ERRORS, ConfigError, GaussDetError
from gaussdet.grouping.cluster import ClusterConfig, group_gaussians, kmeans_groups
from gaussdet.grouping.features import FeatureConfig, prepare_targets, train_instance_features
from gaussdet.grouping.weights import view_weights
from gaussdet.grouping.groups import Groups
from gaussdet.io.gaussians import GaussianModel, rgb_to_sh, write_ply
from gaussdet.masks import load_masks
from gaussdet.render.view import scene_tensors
from gaussdet.utils.atomic import save_npz
from gaussdet.utils.colors import group_colors

GROUPING_METHODS = ("hdbscan", "kmeans")
FEATURE_VIEWS = ("all", "model")


@dataclass(frozen=True)
class GroupingConfig:
    """How instance groups are made.

    method: ``hdbscan`` (LaGa, the paper) or ``kmeans`` (OpenGaussian-style, ``k``
    clusters); mask_side: longest side of the training mask resolution; features:
    instance-feature training (``single_level`` for one 32-d level); cluster: HDBSCAN
    parameters and which Gaussian feature meets the centres; given: a groups file
    (.npz/.npy) or a LaGa / OpenGaussian model folder to use instead of grouping here;
    feature_views: under a model-view budget, which cameras a Gaussian's rendered
    feature is back-projected from (``"all"``: every camera of the scene, the renderer's
    work and no model call; ``"model"``: only the views with masks). Masks, feature
    training and the clustered prototypes are the model views' either way.
    """

    method: str = "hdbscan"
    k: int = 64
    mask_side: int = 120
    features: FeatureConfig = field(default_factory=lambda: FeatureConfig(iterations=400))
    cluster: ClusterConfig = field(default_factory=ClusterConfig)
    given: str | None = None
    feature_views: str = "all"

    def __post_init__(self):
        if self.method not in GROUPING_METHODS:
            raise ConfigError(f"unknown grouping method '{self.method}' (hdbscan or kmeans)")
        if self.k < 1:
            raise ConfigError(f"k-means needs k >= 1, got {self.k}")
        if self.mask_side < 8:
            raise ConfigError(f"mask_side must be >= 8 pixels, got {self.mask_side}")
        if self.feature_views not in FEATURE_VIEWS:
            raise ConfigError(f"feature_views must be 'all' or 'model', got '{self.feature_views}'")

    @property
    def file_tag(self) -> str:
        """What tells this rule's groups file from the default rule's ("" for it)."""
        n = self.cluster.vote_candidates
        if self.method != "hdbscan" or n == ClusterConfig().vote_candidates:
            return ""
        return "_nearest" if n == 1 else f"_candidates{n}"


def build_groups(scene, mask_dir, cfg: GroupingConfig = GroupingConfig(), features_cache: tuple[Path, str] | None = None,
                 progress: bool = True, extra_cameras=()) -> tuple[Groups, dict]:
    """Instance groups of ``scene`` from the ``_s.npy`` masks in ``mask_dir``.

    Args:
        features_cache: (path, key): trained features are saved there with ``key`` and
            reused only when the key matches.
        extra_cameras: cameras without masks (the views a model-view budget left out):
            each Gaussian's back-projected feature also reads its renders there. With a
            quarter of the views this is what the assignment lacked most: on the
            cluttered preset (seed 0) objects' best-match IoU at s / m / l went from
            0.50 / 0.65 / 0.58 to 0.54 / 0.70 / 0.62, the same masks clustered.
    Returns:
        (groups, timings in seconds per step).
    """
    fcfg = cfg.features
    if len(scene.cameras) < 2:
        raise GaussDetError(f"grouping needs at least 2 views; the scene has {len(scene.cameras)}")
    timings = {}
    t = time.perf_counter()
    ms = load_masks(mask_dir, scene.cameras, max_side=cfg.mask_side)
    cams = [c.scaled(ms.width / c.width) for c in scene.cameras]
    st = scene_tensors(scene.gaussians)
    extra = [c.scaled(ms.width / c.width) for c in extra_cameras] if cfg.method == "hdbscan" else []
    weights = view_weights(st, cams + extra, fcfg.min_weight, progress=progress)
    timings["view_weights_s"] = time.perf_counter() - t
    t = time.perf_counter()
    train_t, levels = prepare_targets(ms, scene.cameras, fcfg)
    features = _cached_features(features_cache, len(st))
    stats = {"resumed": True}
    if features is None:  # trained on the views with masks only
        features, stats = train_instance_features(st, weights[:len(cams)], train_t, levels, fcfg, progress=progress)
        if features_cache is not None:
            save_npz(features_cache[0], features=features.numpy(), key=np.array(features_cache[1]))
    timings["features_s"] = time.perf_counter() - t
    t = time.perf_counter()
    if cfg.method == "hdbscan":
        group_t, _ = prepare_targets(ms, scene.cameras, fcfg, dedup=False)  # the masked views come first
        groups = group_gaussians(features, weights, group_t, levels, fcfg.single_level, cfg.cluster, progress)
    else:
        groups = kmeans_groups(features.numpy(), scene.gaussians.means, cfg.k, single_level=fcfg.single_level)
    timings["clustering_s"] = time.perf_counter() - t
    groups.meta.update({"masks": str(mask_dir), "mask_resolution": [ms.width, ms.height],
                        "iterations": fcfg.iterations, "train_stats": stats, "feature_views": len(weights)})
    return groups, timings


def _cached_features(cache: tuple[Path, str] | None, n: int) -> torch.Tensor | None:
    """The checkpointed features when they were trained from the same inputs, else None."""
    if cache is None or not Path(cache[0]).is_file():
        return None
    try:
        z = np.load(cache[0])
        if str(z["key"]) != cache[1] or z["features"].shape != (n, 32):
            return None
        return torch.as_tensor(z["features"])
    except READ_ERRORS:
        return None  # a damaged checkpoint is retrained


def write_group_ply(path, gaussians, ids: np.ndarray) -> None:
    """The scene with every Gaussian coloured by its group (SH degree 0), for any viewer."""
    g = GaussianModel(gaussians.means, gaussians.log_scales, gaussians.quats_raw, gaussians.opacity_logits,
                      rgb_to_sh(group_colors(ids))[:, None, :].astype(np.float32))
    write_ply(path, g)
