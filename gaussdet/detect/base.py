"""The detector interface (a leaf: it imports no backend).

A backend subclasses :class:`Detector` and implements ``detect``; ``detect_many`` (many
images of one prompt group) defaults to a loop and is overridden where a backend can
batch or keep requests in flight. Both return the boxes dropped while cleaning, by
reason, next to the detections: nothing is passed back through attributes.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np

from gaussdet.io.detections import ImageDetections


class Detected(NamedTuple):
    """One image's detections and the boxes dropped while cleaning them, by reason."""

    detections: ImageDetections
    dropped: dict[str, int]


@dataclass
class Detector:
    """A detector: ``name``, a ``config`` dict that identifies its behaviour (model,
    thresholds...) for the cache key, and ``detect``.

    ``per_prompt``: cache granularity, one prompt per call (Qwen does one class at a
    time) or all prompts in one call (class confusion possible)."""

    name: str
    config: dict = field(default_factory=dict)
    simulated: bool = False
    per_prompt: bool = True

    def detect(self, image: np.ndarray, prompts: list[str], image_name: str = "") -> Detected:
        """image: [H, W, 3] uint8 RGB; prompts: the classes or sentences."""
        raise NotImplementedError

    def check_prompts(self, prompts: list[str]) -> None:
        """Refuse, before any work, prompts this detector cannot answer (default: any text goes)."""

    def detect_many(self, items: list[tuple[np.ndarray, str]], prompts: list[str]) -> list[Detected]:
        """items: (image [H, W, 3] uint8, image name) pairs; one result per item."""
        return [self.detect(img, prompts, name) for img, name in items]

    def cache_key(self, prompt: str) -> str:
        blob = json.dumps({"detector": self.name, "config": self.config, "prompt": prompt}, sort_keys=True)
        return hashlib.sha1(blob.encode()).hexdigest()[:16]


def clean_boxes(boxes, labels, scores, w: int, h: int, masks: list | None = None) -> Detected:
    """Drop bad boxes and clip the rest to the image.

    Args:
        boxes: [K, 4] xyxy pixels; labels: [K] prompt index; scores: [K] or None;
        masks: None, or K compressed COCO RLE masks at w x h (kept with their boxes).
    Returns:
        :class:`Detected` with the kept boxes (float32) and the dropped ones counted by
        reason: ``nan`` (a non-finite coordinate), ``empty`` (zero or negative size),
        ``outside`` (no overlap with the image).
    """
    b = np.asarray(boxes, np.float64).reshape(-1, 4)
    lab = np.asarray(labels, np.int64).reshape(-1)
    sc = np.asarray(scores, np.float64).reshape(-1) if scores is not None else np.full(len(b), np.nan)
    finite = np.isfinite(b).all(1)
    b = np.where(finite[:, None], b, 0)
    nonempty = finite & (b[:, 2] > b[:, 0]) & (b[:, 3] > b[:, 1])
    inside = nonempty & (b[:, 2] > 0) & (b[:, 3] > 0) & (b[:, 0] < w) & (b[:, 1] < h)
    b = b[inside].copy()
    b[:, [0, 2]] = np.clip(b[:, [0, 2]], 0, w)
    b[:, [1, 3]] = np.clip(b[:, [1, 3]], 0, h)
    keep = (b[:, 2] - b[:, 0] > 0) & (b[:, 3] - b[:, 1] > 0)
    dropped = {"nan": int((~finite).sum()), "empty": int((finite & ~nonempty).sum()),
               "outside": int((nonempty & ~inside).sum() + (~keep).sum())}
    kept = np.flatnonzero(inside)[keep]
    det = ImageDetections(b[keep].astype(np.float32), lab[inside][keep], sc[inside][keep].astype(np.float32), w, h,
                          None if masks is None else [masks[i] for i in kept])
    return Detected(det, {k: v for k, v in dropped.items() if v})


def add_dropped(total: dict[str, int], more: dict[str, int]) -> dict[str, int]:
    """Sum of two by-reason counts (``total`` updated in place and returned)."""
    for k, v in more.items():
        total[k] = total.get(k, 0) + int(v)
    return total


def dropped_reasons(dropped: dict[str, int]) -> str:
    """'3 nan, 9 outside' for a by-reason count of dropped boxes."""
    return ", ".join(f"{v} {k}" for k, v in sorted(dropped.items()))


def request_bound_line(detector: Detector, n_images: int, prompts: list[str]) -> str | None:
    """The worst-case time of a detector with bounded requests (an endpoint), else None."""
    if not hasattr(detector, "time_bound"):
        return None
    n = n_images * (len(prompts) if detector.per_prompt else 1)
    return (f"{n} requests, {detector.concurrency} in flight: at most {detector.request_bound():.0f} s each "
            f"({detector.retries + 1} tries of {detector.timeout:g} s), {detector.time_bound(n):.0f} s in all")
