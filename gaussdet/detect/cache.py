"""Detect every image of a scene with a resumable cache.

One JSON file per (detector config, prompt, image) under ``CACHE/<key>/<image>.json``,
written atomically: an interrupted run recomputes nothing that finished, and the key
changes when the model, the prompt text or a threshold changes.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from tqdm import tqdm

from gaussdet.detect.base import Detector
from gaussdet.io.detections import Detections, ImageDetections
from gaussdet.utils.atomic import write_json


def _load(p: Path) -> ImageDetections | None:
    try:
        d = json.loads(p.read_text())
        return ImageDetections(np.asarray(d["boxes"], np.float32).reshape(-1, 4), np.asarray(d["labels"], np.int64),
                               np.asarray([np.nan if s is None else s for s in d["scores"]], np.float32),
                               int(d["width"]), int(d["height"]))
    except (OSError, ValueError, KeyError):
        return None  # a damaged cache entry is recomputed


def _save(p: Path, d: ImageDetections) -> None:
    write_json(p, {"boxes": d.boxes.tolist(), "labels": d.labels.tolist(),
                   "scores": [None if not np.isfinite(s) else float(s) for s in d.scores],
                   "width": d.width, "height": d.height}, indent=None)


def detect_scene(scene, detector: Detector, prompts: list[str], cache_dir: str | Path,
                 progress: bool = True) -> Detections:
    """Detections of ``prompts`` on every camera's image (cached)."""
    cache_dir = Path(cache_dir)
    out = Detections(list(prompts), {}, {"detector": detector.name, "config": detector.config,
                                          "simulated": detector.simulated})
    groups = [[p] for p in prompts] if detector.per_prompt else [list(prompts)]
    total = len(scene.cameras) * len(groups)
    bar = tqdm(total=total, desc=f"detect ({detector.name})", unit="img x prompt", disable=not progress)
    log: dict = {}
    for cam in scene.cameras:
        parts = []
        image = None
        for grp in groups:
            key = detector.cache_key("\x1f".join(grp))
            p = cache_dir / key / f"{cam.name}.json"
            d = _load(p) if p.is_file() else None
            if d is None:
                if image is None:
                    image = scene.load_image(cam)
                d = detector.detect(image, grp, cam.name)
                log["dropped_boxes"] = log.get("dropped_boxes", 0) + getattr(detector, "last_dropped", 0)
                _save(p, d)
            idx = np.array([prompts.index(g) for g in grp], np.int64)
            parts.append(ImageDetections(d.boxes, idx[d.labels] if len(d) else d.labels, d.scores, d.width, d.height))
            bar.update(1)
        out.images[cam.name] = ImageDetections(
            np.concatenate([q.boxes for q in parts]).reshape(-1, 4), np.concatenate([q.labels for q in parts]),
            np.concatenate([q.scores for q in parts]), cam.width, cam.height)
    bar.close()
    out.info["dropped_boxes"] = log.get("dropped_boxes", 0)
    return out
