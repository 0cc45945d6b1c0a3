"""ScanNet open-vocabulary point segmentation (OpenGaussian's protocol, reused by LaGa).

Ground truth: ``<scene>_vh_clean_2.labels.ply`` vertex ``label`` (NYU40 id); ids in the
chosen class list map to 1..C in list order, all others to 0 (ignored). Points (Gaussians)
with sigmoid(opacity) < 0.1 in ``--opacity-from`` are ignored too. Predictions: an int
array per point with values 1..C in the same order (0 = no class). Per class c:
IoU = |gt=c & pred=c| / |gt=c | (pred=c & gt!=0)|, accuracy = |gt=c & pred=c| / |gt=c|;
mIoU and mAcc are means over the classes present in the ground truth.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
from plyfile import PlyData

from gaussdet.errors import GaussDetError
from gaussdet.io.gaussians import read_ply

# (NYU40 id, query text) in OpenGaussian's order; id 28's text is "showercurtain" (nyu40_dict).
SCANNET19 = [(1, "wall"), (2, "floor"), (3, "cabinet"), (4, "bed"), (5, "chair"), (6, "sofa"), (7, "table"),
             (8, "door"), (9, "window"), (10, "bookshelf"), (11, "picture"), (12, "counter"), (14, "desk"),
             (16, "curtain"), (24, "refrigerator"), (28, "showercurtain"), (33, "toilet"), (34, "sink"), (36, "bathtub")]
SCANNET15 = [c for c in SCANNET19 if c[0] in (1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 12, 14, 16, 33, 34)]
SCANNET10 = [c for c in SCANNET19 if c[0] in (1, 2, 4, 5, 6, 7, 8, 9, 10, 33)]
CLASS_LISTS = {"19": SCANNET19, "15": SCANNET15, "10": SCANNET10}


def class_list(spec: str) -> tuple[list[str], dict[int, int] | None]:
    """Names and the NYU40-id -> 1..C map for '19'/'15'/'10'; a text file (one name per
    line) gives names whose labels are already 1..C (map None)."""
    if spec in CLASS_LISTS:
        lst = CLASS_LISTS[spec]
        return [n for _, n in lst], {nyu: i + 1 for i, (nyu, _) in enumerate(lst)}
    p = Path(spec)
    if not p.is_file():
        raise GaussDetError(f"--classes must be 19, 15, 10 or a class-list file; '{spec}' is none of these")
    names = [ln.strip() for ln in p.read_text().splitlines() if ln.strip()]
    if not names:
        raise GaussDetError("class-list file is empty", p)
    return names, None


def read_labels_ply(path: str | os.PathLike) -> np.ndarray:
    path = Path(path)
    try:
        v = PlyData.read(str(path))["vertex"]
        return np.asarray(v["label"]).astype(np.int64)
    except (ValueError, KeyError, OSError, IndexError) as e:
        raise GaussDetError(f"not a labels PLY with a vertex 'label' property ({type(e).__name__})", path) from None


def evaluate_scannet(pred: str | os.PathLike, gt: str | os.PathLike, classes: str = "19",
                     opacity_from: str | os.PathLike | None = None) -> dict:
    names, remap = class_list(str(classes))
    C = len(names)
    raw = read_labels_ply(gt)
    if remap is not None:
        g = np.zeros_like(raw)
        for nyu, i in remap.items():
            g[raw == nyu] = i
    else:
        g = np.where((raw >= 1) & (raw <= C), raw, 0)
    pred = Path(pred)
    try:
        p = np.load(pred).astype(np.int64).reshape(-1)
    except (OSError, ValueError) as e:
        raise GaussDetError(f"cannot read predictions ({e})", pred) from None
    if p.shape[0] != g.shape[0]:
        raise GaussDetError(f"{p.shape[0]} predictions but the ground truth has {g.shape[0]} points", pred)
    if opacity_from is not None:

        op = read_ply(opacity_from).opacities
        if len(op) != len(g):
            raise GaussDetError(f"{len(op)} Gaussians but the ground truth has {len(g)} points", opacity_from)
        g = np.where(op < 0.1, 0, g)
    p = np.where(g == 0, 0, p)  # predictions on ignored points never count
    per = {}
    for c in range(1, C + 1):
        gc = g == c
        if not gc.any():
            continue
        inter = np.logical_and(gc, p == c).sum()
        union = np.logical_or(gc, p == c).sum()
        per[names[c - 1]] = {"iou": float(inter / union), "acc": float(inter / gc.sum()), "points": int(gc.sum())}
    valid = g != 0
    return {
        "protocol": f"scannet-{classes if remap is not None else 'custom'}",
        "miou": float(np.mean([v["iou"] for v in per.values()])) if per else 0.0,
        "macc": float(np.mean([v["acc"] for v in per.values()])) if per else 0.0,
        "overall_acc": float((p[valid] == g[valid]).mean()) if valid.any() else 0.0,
        "items": per,
    }
