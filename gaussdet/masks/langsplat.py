"""Reading and writing LangSplat ``_s.npy`` mask maps."""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from gaussdet.errors import READ_ERRORS, GaussDetError
from gaussdet.utils.atomic import save_npy

LEVELS = ("default", "s", "m", "l")


@dataclass
class MaskSet:
    """Per-view mask maps at a common (mask) resolution.

    maps: {camera name: int32 [4, h, w] *local* ids per layer (0..k-1), -1 = none}.
    """

    maps: dict[str, np.ndarray]
    width: int
    height: int
    source: Path

    def level(self, name: str) -> int:
        return LEVELS.index(name)


def write_mask_file(path: str | os.PathLike, layers: list[list[np.ndarray]], shape: tuple[int, int]) -> None:
    """Write boolean masks per layer (default, s, m, l) as a ``_s.npy`` file with global ids.
    Within a layer, later masks overwrite earlier ones (LangSplat's ``seg_map[mask] = i``)."""

    seg = np.full((4, *shape), -1.0, np.float32)
    offset = 0
    for li, masks in enumerate(layers):
        for i, m in enumerate(masks):
            seg[li][m] = offset + i
        offset += len(masks)
    save_npy(path, seg)


def write_mask_files(scene, out_dir: str | os.PathLike, segment, desc: str, progress: bool = True) -> Path:
    """``OUT/<camera>_s.npy`` for every camera of ``scene``: ``segment(image)`` returns
    (layers, (h, w)) for :func:`write_mask_file`. Files already there are kept, so an
    interrupted run resumes where it stopped; each file is written atomically."""

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    for cam in tqdm(scene.cameras, desc=desc, unit="image", disable=not progress):
        path = out_dir / f"{cam.name}_s.npy"
        if path.is_file():
            continue
        layers, shape = segment(scene.load_image(cam))
        write_mask_file(path, layers, shape)
    return out_dir


def load_masks(folder: str | os.PathLike, cameras, max_side: int | None = 160) -> MaskSet:
    """Load ``<camera>_s.npy`` for every camera, nearest-resized to a common mask resolution.

    ``max_side`` caps the mask resolution's longest side (the camera aspect is kept);
    None keeps the files' resolution. Raises a one-line error for missing files, wrong
    array layouts or an aspect ratio that does not match the cameras.
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise GaussDetError("mask folder not found", folder)
    if not cameras:
        raise GaussDetError("the scene has no cameras to match masks to", folder)
    ref = cameras[0]
    missing = [c.name for c in cameras if not (folder / f"{c.name}_s.npy").is_file()]
    if len(missing) == len(cameras):
        raise GaussDetError(f"no mask files match the camera names (expected e.g. {cameras[0].name}_s.npy)", folder)
    if missing:
        raise GaussDetError(f"{len(missing)} cameras have no mask file (first: {missing[0]}_s.npy)", folder)
    maps = {}
    w = h = None
    for c in cameras:
        p = folder / f"{c.name}_s.npy"
        try:
            a = np.load(p)
        except READ_ERRORS as e:
            raise GaussDetError(f"unreadable mask file ({e})", p) from None
        if a.dtype.kind not in "iuf":
            raise GaussDetError(f"mask array has dtype {a.dtype}; expected integer or float ids", p)
        if a.ndim != 3 or a.shape[0] != 4:
            raise GaussDetError(f"mask array has shape {a.shape}; expected [4, H, W] (default, s, m, l)", p)
        fh, fw = a.shape[1:]
        if abs(fw / fh - c.width / c.height) > 0.02:
            raise GaussDetError(f"mask resolution {fw}x{fh} does not match camera {c.width}x{c.height}", p)
        if w is None:
            s = 1.0 if max_side is None else min(1.0, max_side / max(ref.width, ref.height))
            w, h = max(1, round(ref.width * s)), max(1, round(ref.height * s))
        if (fw, fh) != (w, h):
            yi = np.minimum((np.arange(h) + 0.5) * fh / h, fh - 1).astype(int)
            xi = np.minimum((np.arange(w) + 0.5) * fw / w, fw - 1).astype(int)
            a = a[:, yi][:, :, xi]
        loc = np.full(a.shape, -1, np.int32)
        for li in range(4):
            ids = a[li]
            valid = ids >= 0
            if valid.any():
                u, inv = np.unique(ids[valid].astype(np.int64), return_inverse=True)
                loc[li][valid] = inv
        maps[c.name] = loc
    return MaskSet(maps, w, h, folder)
