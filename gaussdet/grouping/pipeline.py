"""``gaussdet group``: masks -> instance features -> instance groups -> ``groups.npz``.

Resumable: the trained features are saved (``features.npz``) before clustering, so an
interrupted run only redoes the clustering.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import torch

from gaussdet.errors import GaussDetError
from gaussdet.grouping.cluster import GroupConfig, group_gaussians, kmeans_groups
from gaussdet.grouping.features import FeatureConfig, prepare_targets, train_instance_features, view_weights
from gaussdet.grouping.groups import Groups, save_groups


def build_groups(scene, mask_dir, out_dir, feature_cfg: FeatureConfig = FeatureConfig(),
                 group_cfg: GroupConfig = GroupConfig(), mask_side: int = 120, method: str = "hdbscan",
                 k: int = 64, write_ply: bool = False, progress: bool = True) -> tuple[Groups, dict]:
    from gaussdet.masks import load_masks
    from gaussdet.render.view import scene_tensors
    from gaussdet.utils.atomic import save_npz

    out_dir = Path(out_dir)
    if len(scene.cameras) < 2:
        raise GaussDetError(f"grouping needs at least 2 views; the scene has {len(scene.cameras)}")
    timings = {}
    t = time.perf_counter()
    ms = load_masks(mask_dir, scene.cameras, max_side=mask_side)
    cams = [c.scaled(ms.width / c.width) for c in scene.cameras]
    st = scene_tensors(scene.gaussians)
    weights = view_weights(st, cams, feature_cfg.min_weight, progress=progress)
    timings["view_weights_s"] = time.perf_counter() - t
    feat_path = out_dir / "features.npz"
    t = time.perf_counter()
    train_t, levels = prepare_targets(ms, scene.cameras, feature_cfg)
    if feat_path.is_file():
        z = np.load(feat_path)
        if z["features"].shape != (len(st), 32):
            raise GaussDetError("cached features do not match the scene (delete it to retrain)", feat_path)
        features = torch.as_tensor(z["features"])
        stats = {"resumed": True}
    else:
        features, stats = train_instance_features(st, weights, train_t, levels, feature_cfg, progress=progress)
        save_npz(feat_path, features=features.numpy())
    timings["features_s"] = time.perf_counter() - t
    t = time.perf_counter()
    if method == "hdbscan":
        group_t, _ = prepare_targets(ms, scene.cameras, feature_cfg, dedup=False)
        groups = group_gaussians(features, weights, group_t, levels, feature_cfg.single_level, group_cfg, progress)
    elif method == "kmeans":
        groups = kmeans_groups(features.numpy(), scene.gaussians.means, k, single_level=feature_cfg.single_level)
    else:
        raise GaussDetError(f"unknown grouping method '{method}' (hdbscan or kmeans)")
    timings["clustering_s"] = time.perf_counter() - t
    groups.meta.update({"masks": str(mask_dir), "mask_resolution": [ms.width, ms.height],
                        "iterations": feature_cfg.iterations, "train_stats": stats})
    save_groups(out_dir / "groups.npz", groups)
    if write_ply:
        for lv, ids in groups.levels.items():
            write_group_ply(out_dir / f"groups_{lv}.ply", scene.gaussians, ids)
    return groups, timings


def group_colors(ids: np.ndarray, seed: int = 0) -> np.ndarray:
    """[N] group ids -> [N, 3] distinct colours in [0, 1] (grey for -1)."""
    rng = np.random.default_rng(seed)
    k = int(ids.max()) + 2 if len(ids) else 1
    pal = rng.uniform(0.15, 1.0, (k, 3))
    pal[-1] = 0.5
    return pal[np.where(ids >= 0, ids, k - 1)]


def write_group_ply(path, gaussians, ids: np.ndarray) -> None:
    """The scene with every Gaussian coloured by its group (SH degree 0), for any viewer."""
    from gaussdet.io.gaussians import GaussianModel, rgb_to_sh, write_ply

    g = GaussianModel(gaussians.means, gaussians.log_scales, gaussians.quats_raw, gaussians.opacity_logits,
                      rgb_to_sh(group_colors(ids))[:, None, :].astype(np.float32))
    write_ply(path, g)
