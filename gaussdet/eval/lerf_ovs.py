"""LeRF-OVS evaluation (LangSplat release format, as LangSplat/LaGa/OpenGaussian score it).

Ground truth: ``LABEL_DIR/frame_XXXXX.json`` with ``info {width, height}`` and
``objects [{category, segmentation [[x, y], ...], bbox [x1, y1, x2, y2]}]``. Each
polygon is cast to int32 (truncation) and filled with ``cv2.fillPoly``; objects that
share a category are unioned into one mask per (frame, category).

Predictions: binary masks ``PRED/<frame>/<query>.png`` (query = the category text,
see :func:`query_filename`). IoU per (frame, category); scene mIoU is the mean over
all pairs; a missing prediction counts as IoU 0. Also Acc@0.25 and Acc@0.5 (fraction
of pairs with IoU above the threshold) and, when score maps ``SCORES/<frame>/<query>.npy``
are given, localization accuracy (the arg-max pixel(s) fall in a GT box of the query).
Several scenes (sub-folders holding label files) are averaged as the papers do:
the mean of the scene means.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import cv2
import numpy as np

from gaussdet.errors import GaussDetError
from gaussdet.eval.common import iou, query_filename, read_pred_mask


def load_lerf_labels(label_dir: str | os.PathLike) -> dict[str, dict]:
    """{frame: {"shape": (h, w), "masks": {category: bool [h, w]}, "boxes": {category: [k, 4]}}}"""

    label_dir = Path(label_dir)
    files = sorted(label_dir.glob("frame_*.json")) or sorted(label_dir.glob("*.json"))
    if not files:
        raise GaussDetError("no LeRF-OVS label files (frame_*.json) found", label_dir)
    out = {}
    for f in files:
        try:
            d = json.loads(f.read_text(encoding="utf-8-sig"))
            h, w = int(d["info"]["height"]), int(d["info"]["width"])
            objects = d["objects"]
        except (json.JSONDecodeError, KeyError, TypeError, ValueError) as e:
            raise GaussDetError(f"not a LeRF-OVS label file ({type(e).__name__}: {e})", f) from None
        masks: dict[str, np.ndarray] = {}
        boxes: dict[str, list] = {}
        for o in objects:
            cat = str(o["category"])
            pts = np.asarray(o["segmentation"], np.int32)
            m = np.zeros((h, w), np.uint8)
            if pts.ndim == 2 and len(pts) >= 1:
                cv2.fillPoly(m, [pts], 1)
            masks[cat] = masks.get(cat, np.zeros((h, w), bool)) | m.astype(bool)
            if "bbox" in o:
                boxes.setdefault(cat, []).append([float(v) for v in o["bbox"]])
        out[f.stem] = {"shape": (h, w), "masks": masks, "boxes": {k: np.asarray(v) for k, v in boxes.items()}}
    return out


def _scene_dirs(label_dir: Path) -> list[Path] | None:
    if list(label_dir.glob("*.json")):
        return None
    subs = [d for d in sorted(label_dir.iterdir()) if d.is_dir() and list(d.glob("*.json"))]
    return subs or None


def evaluate_lerf_ovs(pred: str | os.PathLike, labels: str | os.PathLike, scores: str | os.PathLike | None = None) -> dict:
    pred, labels = Path(pred), Path(labels)
    if not labels.is_dir():
        raise GaussDetError("label folder not found", labels)
    if not pred.is_dir():
        raise GaussDetError("prediction folder not found", pred)
    scenes = _scene_dirs(labels)
    if scenes:
        per = {d.name: _evaluate_scene(pred / d.name, d, None if scores is None else Path(scores) / d.name) for d in scenes}
        return {
            "protocol": "lerf-ovs",
            "miou": float(np.mean([r["miou"] for r in per.values()])),
            "acc@0.25": float(np.mean([r["acc@0.25"] for r in per.values()])),
            "acc@0.5": float(np.mean([r["acc@0.5"] for r in per.values()])),
            "scenes": per,
            "items": [dict(it, scene=s) for s, r in per.items() for it in r["items"]],
            "problems": [p for r in per.values() for p in r["problems"]],
        }
    return _evaluate_scene(pred, labels, None if scores is None else Path(scores))


def _evaluate_scene(pred: Path, labels: Path, scores: Path | None) -> dict:
    gt = load_lerf_labels(labels)
    items, problems = [], []
    loc_hits = []
    for frame, g in gt.items():
        for cat, m in g["masks"].items():
            p = read_pred_mask(pred / frame / f"{query_filename(cat)}.png", g["shape"], problems)
            v = iou(m, p) if p is not None else 0.0
            item = {"frame": frame, "query": cat, "iou": v}
            if scores is not None:
                hit = _localized(scores / frame / f"{query_filename(cat)}.npy", g["boxes"].get(cat), g["shape"], problems)
                item["localized"] = hit
                loc_hits.append(hit)
            items.append(item)
    ious = np.array([it["iou"] for it in items])
    res = {
        "protocol": "lerf-ovs",
        "miou": float(ious.mean()) if len(ious) else 0.0,
        "acc@0.25": float((ious > 0.25).mean()) if len(ious) else 0.0,
        "acc@0.5": float((ious > 0.5).mean()) if len(ious) else 0.0,
        "num_pairs": len(items),
        "items": items,
        "problems": problems,
    }
    if scores is not None:
        res["localization_accuracy"] = float(np.mean(loc_hits)) if loc_hits else 0.0
    return res


def _localized(path: Path, boxes, shape, problems) -> bool:
    if boxes is None or not path.is_file():
        if not path.is_file():
            problems.append(f"{path}: missing score map (not localized)")
        return False
    try:
        s = np.load(path)
    except (OSError, ValueError) as e:
        problems.append(f"{path}: unreadable score map ({e})")
        return False
    if s.shape != tuple(shape):
        problems.append(f"{path}: score map shape {s.shape} != {shape}")
        return False
    ys, xs = np.nonzero(s == s.max())  # ties kept, as LangSplat
    for x1, y1, x2, y2 in boxes:
        if ((xs >= x1) & (xs <= x2) & (ys >= y1) & (ys <= y2)).any():
            return True
    return False
