"""gsplat's test asset (``assets/test_garden.npz``): points + cameras, no Gaussian shape.

:func:`load_gsplat_test_npz` turns it into Gaussians the way gsplat's
``load_test_data`` does (crop to [-2, 2]^3, ``scales = rand * 0.02``,
``quats = normalize(randn)``, ``opacities = rand``), but from a seeded generator so
the result is reproducible.
"""

from __future__ import annotations

import os

import numpy as np

from gaussdet.errors import GaussDetError
from gaussdet.io.cameras import Camera
from gaussdet.io.gaussians import GaussianModel


def load_gsplat_test_npz(path: str | os.PathLike, seed: int = 0, crop: float = 2.0) -> tuple[GaussianModel, list[Camera]]:
    try:
        d = np.load(path)
        pts, cols = d["means3d"].astype(np.float32), d["colors"].astype(np.float32) / 255.0
        viewmats, Ks = d["viewmats"].astype(np.float64), d["Ks"].astype(np.float64)
        w, h = int(d["width"]), int(d["height"])
    except (OSError, KeyError, ValueError) as e:
        raise GaussDetError(f"not a gsplat test npz ({e})", path) from None
    keep = (np.abs(pts) <= crop).all(1)
    pts, cols = pts[keep], cols[keep]
    rng = np.random.default_rng(seed)
    n = len(pts)
    scales = rng.random((n, 3), dtype=np.float32) * 0.02
    quats = rng.standard_normal((n, 4)).astype(np.float32)
    quats /= np.linalg.norm(quats, axis=1, keepdims=True)
    opac = rng.random(n, dtype=np.float32)
    g = GaussianModel.from_activated(pts, np.maximum(scales, 1e-7), quats, opac, rgb=cols)
    cams = [Camera(f"garden_{i}", viewmats[i], Ks[i], w, h) for i in range(len(viewmats))]
    return g, cams
