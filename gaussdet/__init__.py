"""GaussDet: open-vocabulary and referring segmentation of 3D Gaussian Splatting
scenes by lifting 2D detections onto 3D instance groups (VASD).

The Python API::

    import gaussdet
    scene = gaussdet.open_scene("output/garden")
    run = gaussdet.Pipeline(scene, gaussdet.RunConfig(labels=["vase", "table"], ...), out="out/garden")
    run.run()
    sel = run.query("the pot on the left")   # a Selection: .gaussians [N] bool, .scores [N], .save_ply, .render
"""

__version__ = "0.1.0"

from gaussdet.config import DetectorConfig, MaskConfig, RunConfig  # noqa: E402
from gaussdet.errors import ConfigError, GaussDetError  # noqa: E402
from gaussdet.grouping.build import GroupingConfig  # noqa: E402
from gaussdet.grouping.cluster import ClusterConfig  # noqa: E402
from gaussdet.grouping.features import FeatureConfig  # noqa: E402
from gaussdet.grouping.groups import Groups  # noqa: E402
from gaussdet.io.cameras import Camera  # noqa: E402
from gaussdet.io.detections import Detections, read_coco  # noqa: E402
from gaussdet.io.gaussians import GaussianModel, read_ply  # noqa: E402
from gaussdet.io.scene import Scene, SceneConfig, open_scene  # noqa: E402
from gaussdet.pipeline import Pipeline, RunResult, Selection  # noqa: E402
from gaussdet.query.score import QueryConfig  # noqa: E402
from gaussdet.store import RunStore  # noqa: E402
from gaussdet.vasd.stats import VASDConfig  # noqa: E402

__all__ = [
    "Camera", "ClusterConfig", "ConfigError", "DetectorConfig", "Detections", "FeatureConfig", "GaussDetError",
    "GaussianModel", "Groups", "GroupingConfig", "MaskConfig", "Pipeline", "QueryConfig", "RunConfig", "RunResult",
    "RunStore", "Scene", "SceneConfig", "Selection", "VASDConfig", "__version__", "open_scene", "read_coco", "read_ply",
]
