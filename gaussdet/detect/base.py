"""The detector interface and registry."""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field

import numpy as np

from gaussdet.errors import GaussDetError
from gaussdet.io.detections import ImageDetections


@dataclass
class Detector:
    """A detector: ``name``, a ``config`` dict that identifies its behaviour (model,
    thresholds...) for the cache key, and ``detect``."""

    name: str
    config: dict = field(default_factory=dict)
    simulated: bool = False

    def detect(self, image: np.ndarray, prompts: list[str], image_name: str = "") -> ImageDetections:
        raise NotImplementedError

    def cache_key(self, prompt: str) -> str:
        blob = json.dumps({"detector": self.name, "config": self.config, "prompt": prompt}, sort_keys=True)
        return hashlib.sha1(blob.encode()).hexdigest()[:16]

    per_prompt: bool = True  # cache granularity: one prompt per call (Qwen does one class at a time)


def _clean_boxes(boxes, labels, scores, w, h, log: dict) -> ImageDetections:
    """Drop bad boxes (NaN, negative or zero size, outside the image), clip the rest."""
    b = np.asarray(boxes, np.float64).reshape(-1, 4)
    lab = np.asarray(labels, np.int64).reshape(-1)
    sc = np.asarray(scores, np.float64).reshape(-1) if scores is not None else np.full(len(b), np.nan)
    ok = np.isfinite(b).all(1)
    b = np.where(ok[:, None], b, 0)
    ok &= (b[:, 2] > b[:, 0]) & (b[:, 3] > b[:, 1])
    ok &= (b[:, 2] > 0) & (b[:, 3] > 0) & (b[:, 0] < w) & (b[:, 1] < h)
    log["dropped_boxes"] = log.get("dropped_boxes", 0) + int((~ok).sum())
    b = b[ok]
    b[:, [0, 2]] = np.clip(b[:, [0, 2]], 0, w)
    b[:, [1, 3]] = np.clip(b[:, [1, 3]], 0, h)
    keep = (b[:, 2] - b[:, 0] > 0) & (b[:, 3] - b[:, 1] > 0)
    log["dropped_boxes"] += int((~keep).sum())
    return ImageDetections(b[keep].astype(np.float32), lab[ok][keep], sc[ok][keep].astype(np.float32), w, h)


def load_pretrained(title: str, model: str, load):
    """Run ``load()`` (the transformers ``from_pretrained`` calls of one backend) and turn
    a missing package or an unreadable model into one line that names the model."""
    try:
        import transformers  # noqa: F401
    except ImportError:
        raise GaussDetError(f"the {title} detector needs transformers: pip install 'gaussdet[detectors]'") from None
    try:
        return load()
    except (OSError, ValueError) as e:
        raise GaussDetError(f"cannot load {title} from '{model}' ({type(e).__name__}: {e})") from None


_REGISTRY = {}


def register(name):
    def deco(fn):
        _REGISTRY[name] = fn
        return fn
    return deco


def available_detectors() -> list[str]:
    from gaussdet.detect import backends  # noqa: F401  (registers)

    return sorted(_REGISTRY)


def make_detector(name: str, **kwargs) -> Detector:
    from gaussdet.detect import backends  # noqa: F401  (registers)

    if name not in _REGISTRY:
        raise GaussDetError(f"unknown detector '{name}' (available: {', '.join(sorted(_REGISTRY))})")
    return _REGISTRY[name](**kwargs)
