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

# The package face is lazy: ``import gaussdet`` (and the command line, which imports it)
# loads no torch, scikit-learn or numba until a public name is first used.
_PUBLIC = {
    "DetectorConfig": "gaussdet.config", "MaskConfig": "gaussdet.config", "RunConfig": "gaussdet.config",
    "ConfigError": "gaussdet.errors", "GaussDetError": "gaussdet.errors",
    "GroupingConfig": "gaussdet.grouping.build", "ClusterConfig": "gaussdet.grouping.cluster",
    "FeatureConfig": "gaussdet.grouping.features", "Groups": "gaussdet.grouping.groups",
    "Camera": "gaussdet.io.cameras", "Detections": "gaussdet.io.detections", "read_coco": "gaussdet.io.detections",
    "GaussianModel": "gaussdet.io.gaussians", "read_ply": "gaussdet.io.gaussians",
    "read_gaussians": "gaussdet.io.splats", "write_gaussians": "gaussdet.io.splats",
    "Scene": "gaussdet.io.scene", "SceneConfig": "gaussdet.io.scene", "open_scene": "gaussdet.io.scene",
    "Pipeline": "gaussdet.pipeline", "RunResult": "gaussdet.pipeline", "Selection": "gaussdet.pipeline",
    "QueryConfig": "gaussdet.query.score", "RunStore": "gaussdet.store", "VASDConfig": "gaussdet.vasd.stats",
    "GenerateConfig": "gaussdet.views", "ViewsConfig": "gaussdet.views", "generate_views": "gaussdet.views",
}

__all__ = sorted([*_PUBLIC, "__version__"])


def __getattr__(name: str):
    mod = _PUBLIC.get(name)
    if mod is None:
        raise AttributeError(f"module 'gaussdet' has no attribute '{name}'")
    import importlib

    value = getattr(importlib.import_module(mod), name)
    globals()[name] = value  # resolved once
    return value


def __dir__():
    return __all__
