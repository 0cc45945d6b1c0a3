"""The grouping artifact, ``groups.npz``.

Keys: ``level_<name>`` int32 [N] group id per Gaussian for each level (``level_s``,
``level_m``, ``level_l``, or ``level_0`` for a single level; -1 = no group);
``centers_<name>`` [G, d] cluster centres (when the grouping has them);
``features`` [N, 32] float32 instance features (optional);
``masks_<name>`` int32 [M, 3] mask-to-cluster mapping (view index, local mask id,
cluster, -1 = HDBSCAN noise); ``meta`` a JSON string (method, parameters, source).
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from gaussdet.errors import READ_ERRORS, GaussDetError
from gaussdet.utils.atomic import save_npz


@dataclass
class Groups:
    levels: dict[str, np.ndarray]  # level name -> [N] int32
    centers: dict[str, np.ndarray] = field(default_factory=dict)
    features: np.ndarray | None = None
    mask_to_cluster: dict[str, np.ndarray] = field(default_factory=dict)
    meta: dict = field(default_factory=dict)

    @property
    def num_gaussians(self) -> int:
        return len(next(iter(self.levels.values())))

    def num_groups(self, level: str) -> int:
        g = self.levels[level]
        return int(g.max()) + 1 if (g >= 0).any() else 0


def save_groups(path: str | os.PathLike, groups: Groups) -> None:
    arrays = {f"level_{k}": v.astype(np.int32) for k, v in groups.levels.items()}
    arrays.update({f"centers_{k}": v.astype(np.float32) for k, v in groups.centers.items()})
    arrays.update({f"masks_{k}": v.astype(np.int32) for k, v in groups.mask_to_cluster.items()})
    if groups.features is not None:
        arrays["features"] = groups.features.astype(np.float32)
    arrays["meta"] = np.array(json.dumps(groups.meta))
    save_npz(path, **arrays)


def load_groups(path: str | os.PathLike, num_gaussians: int | None = None) -> Groups:
    path = Path(path)
    if not path.is_file():
        raise GaussDetError("groups file not found", path)
    if path.suffix == ".npy":  # a plain array of group ids
        try:
            ids = np.load(path)
        except READ_ERRORS as e:
            raise GaussDetError(f"unreadable group ids ({e})", path) from None
        if ids.ndim != 1 or not np.issubdtype(ids.dtype, np.integer):
            raise GaussDetError(f"group ids must be a 1-D integer array, got {ids.dtype} {ids.shape}", path)
        g = Groups({"0": ids.astype(np.int32)}, meta={"method": "imported-npy", "source": str(path)})
    else:
        try:
            z = np.load(path, allow_pickle=False)
            levels = {k[6:]: z[k].astype(np.int32) for k in z.files if k.startswith("level_")}
            centers = {k[8:]: z[k] for k in z.files if k.startswith("centers_")}
            masks = {k[6:]: z[k] for k in z.files if k.startswith("masks_")}
            feats = z["features"] if "features" in z.files else None
            meta = json.loads(str(z["meta"])) if "meta" in z.files else {}
        except READ_ERRORS as e:
            raise GaussDetError(f"not a groups.npz file ({e})", path) from None
        if not levels:
            raise GaussDetError("groups file has no level_* arrays", path)
        g = Groups(levels, centers, feats, masks, meta)
    if num_gaussians is not None and g.num_gaussians != num_gaussians:
        raise GaussDetError(f"groups cover {g.num_gaussians} Gaussians but the scene has {num_gaussians}", path)
    return g
