"""``gaussdet info``: a summary of what a scene holds."""

from __future__ import annotations

import numpy as np

from gaussdet.io.scene import Scene
from gaussdet.io.splats import FORMATS, spz


def _keeps(scene: Scene) -> str | None:
    """What the scene's splat file keeps, in words (an SPZ's by its version)."""
    fmt = scene.meta.get("gaussians_format")
    if fmt == "spz" and scene.ply_path is not None:
        return spz.describe(spz.version(scene.ply_path))
    return FORMATS[fmt].keeps if fmt in FORMATS else None


def scene_info(scene: Scene) -> dict:
    g = scene.gaussians
    res = sorted({(c.width, c.height) for c in scene.cameras})
    n_img = None
    if scene.images_dir is not None and scene.cameras:
        n_img = 0
        for c in scene.cameras:
            try:
                scene.image_path(c)
                n_img += 1
            except Exception:
                pass
    return {
        "path": str(scene.root) if scene.root else None,
        "ply": str(scene.ply_path) if scene.ply_path else None,
        "format": scene.meta.get("gaussians_format"),
        "format_keeps": _keeps(scene),
        "num_gaussians": len(g),
        "sh_degree": g.sh_degree,
        "has_normals": g.normals is not None,
        "extra_properties": sorted(g.extra),
        "bounds_min": np.round(g.means.min(0), 4).tolist(),
        "bounds_max": np.round(g.means.max(0), 4).tolist(),
        "mean_opacity": round(float(g.opacities.mean()), 4),
        "num_cameras": len(scene.cameras),
        "camera_source": scene.meta.get("camera_source"),
        "resolutions": [f"{w}x{h}" for w, h in res],
        "images_dir": str(scene.images_dir) if scene.images_dir else None,
        "num_images_found": n_img,
    }
