"""Import an existing ``language_features/`` folder (LangSplat, LaGa, OpenGaussian)."""

from __future__ import annotations

import shutil
from pathlib import Path

from gaussdet.errors import GaussDetError


def import_language_features(src: str | Path, out: str | Path, cameras) -> int:
    """Copy the ``<stem>_s.npy`` files of the scene's cameras as they are (the ``_f.npy``
    CLIP features are not needed: semantics come from detections)."""
    src, out = Path(src), Path(out)
    if not src.is_dir():
        raise GaussDetError("mask folder not found", src)
    out.mkdir(parents=True, exist_ok=True)
    n = 0
    for c in cameras:
        f = src / f"{c.name}_s.npy"
        if not f.is_file():
            raise GaussDetError(f"no mask file for camera '{c.name}' ({f.name})", src)
        if not (out / f.name).exists():
            shutil.copyfile(f, out / f.name)
        n += 1
    return n
