"""Shared evaluation helpers: prediction file names and robust mask reading."""

from __future__ import annotations

import hashlib
import re
from pathlib import Path

import numpy as np

_UNSAFE = re.compile(r"[/\\\x00-\x1f:*?\"<>|]")


def query_filename(query: str, max_len: int = 120) -> str:
    """The file stem used for a query or sentence: ``PRED/<frame>/<stem>.png``.

    The text itself, with path separators and characters that are illegal on common
    file systems replaced by ``_``; long sentences are cut and get a short hash so two
    long sentences never collide.
    """
    stem = _UNSAFE.sub("_", query.strip())
    if len(stem) > max_len:
        h = hashlib.sha1(query.encode("utf-8")).hexdigest()[:8]
        stem = f"{stem[: max_len - 9]}-{h}"
    return stem or "_"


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
    from PIL import Image, UnidentifiedImageError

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
