"""View-Aggregated Semantic Label Distributions (paper, sections 4.3-4.4).

``compute_levels_view_stats`` renders every view once (occlusion-aware significance, the
default: one full-scene pass serves every grouping level) or once per level in
isolated-groups mode (the paper's: all groups in one pass) and keeps, per view, the valid Gaussians (opacity > 0.1,
significance > 0.2, projected centre inside the image), their floored pixel
coordinates and significance, and the visibility score s_iv of every group.
``vasd_from_stats`` then samples label maps under those centres, weighted by
significance, over each group's top-K views: cheap enough to redo for any new prompt.
"""

from gaussdet.vasd.stats import (VASDConfig, ViewStats, compute_levels_view_stats, compute_view_stats, load_view_stats,
                                  save_view_stats)
from gaussdet.vasd.vasd import VASD, bbox_baseline, vasd_from_stats

__all__ = ["VASD", "VASDConfig", "ViewStats", "bbox_baseline", "compute_levels_view_stats", "compute_view_stats",
           "load_view_stats",
           "save_view_stats", "vasd_from_stats"]
