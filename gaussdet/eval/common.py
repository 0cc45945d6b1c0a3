"""Shared evaluation helpers: robust mask reading (file names: :mod:`gaussdet.utils.names`)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from PIL import Image, UnidentifiedImageError

from gaussdet.utils.names import query_filename  # noqa: F401  (re-exported for evaluators)


def iou(a: np.ndarray, b: np.ndarray) -> float:
    union = np.logical_or(a, b).sum()
    return float(np.logical_and(a, b).sum() / union) if union else 0.0


def read_pred_mask(path: Path, shape: tuple[int, int], problems: list[str]) -> np.ndarray | None:
    """A predicted binary mask, or None (counted as IoU 0) with the reason in ``problems``.

    Documented rules: a missing or unreadable file, or one whose size differs from the
    ground truth, counts as an empty prediction (IoU 0) and is listed; a grey-level
    (non-binary) image is binarised at 128 (at > 0 for images whose maximum is 1) and
    listed as a warning.
    """

    if not path.is_file():
        problems.append(f"{path}: missing (IoU 0)")
        return None
    try:
        with Image.open(path) as im:
            a = np.asarray(im.convert("L") if im.mode not in ("L", "1", "I;16", "I") else im)
    except (UnidentifiedImageError, OSError, ValueError) as e:
        problems.append(f"{path}: unreadable ({type(e).__name__}) (IoU 0)")
        return None
    if a.ndim == 3:
        a = a[..., 0]
    if a.shape != tuple(shape):
        problems.append(f"{path}: size {a.shape[1]}x{a.shape[0]} but ground truth is {shape[1]}x{shape[0]} (IoU 0)")
        return None
    if a.dtype == bool:
        return a
    mx = a.max()
    if mx <= 1:
        return a > 0
    vals = np.unique(a)
    if not np.isin(vals, [0, mx]).all():
        problems.append(f"{path}: not binary ({len(vals)} grey levels), thresholded at 128")
    return a >= 128 if mx > 1 else a > 0
