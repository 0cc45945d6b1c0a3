"""A weight-free mask source: Felzenszwalb superpixel segmentations at three scales.

Lower quality than SAM (segments follow colour, not objects), but it needs no model
weights, so the whole pipeline runs on any machine. Levels: s = fine segments,
m = medium, l = coarse; default = m.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from skimage.segmentation import felzenszwalb

from gaussdet.masks.langsplat import write_mask_files

SCALES = {"s": 60, "m": 200, "l": 700}


def classical_masks(image: np.ndarray, min_size: int = 40, scales: dict[str, int] = SCALES) -> list[list[np.ndarray]]:
    """[H, W, 3] uint8 -> boolean masks per layer (default, s, m, l)."""

    img = image.astype(np.float64) / 255.0
    layers = {}
    for lvl, sc in scales.items():
        seg = felzenszwalb(img, scale=sc, sigma=0.8, min_size=min_size)
        layers[lvl] = [seg == k for k in np.unique(seg) if (seg == k).sum() >= min_size]
    return [layers["m"], layers["s"], layers["m"], layers["l"]]


def write_classical_masks(scene, out_dir: str | Path, progress: bool = True) -> Path:
    """Segment every camera's image into ``OUT/<name>_s.npy`` (resumable, atomic files)."""

    return write_mask_files(scene, out_dir, lambda img: (classical_masks(img), img.shape[:2]), "classical masks",
                            progress)
