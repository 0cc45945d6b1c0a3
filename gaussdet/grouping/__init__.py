"""Instance grouping: contrastive per-Gaussian instance features from 2D masks, then
HDBSCAN instance groups (LaGa's recipe), k-means groups (OpenGaussian-style), and
importers of groupings made by LaGa or OpenGaussian. Output: ``groups.npz``."""

from gaussdet.grouping.cluster import ClusterConfig, group_gaussians, kmeans_groups
from gaussdet.grouping.features import FeatureConfig, train_instance_features
from gaussdet.grouping.groups import Groups, load_groups, save_groups

__all__ = [
    "FeatureConfig", "ClusterConfig", "Groups", "group_gaussians", "kmeans_groups", "load_groups",
    "save_groups", "train_instance_features",
]
