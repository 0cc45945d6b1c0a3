"""Ref-LeRF evaluation (ReferSplat's annotations).

Annotations: ``SCENE_DIR/json/<frame>.json`` (also ``json/test_json/``) with
``object [{category, segmentation: "<mask file>", sentence: [...]}]`` and masks in
``SCENE_DIR/gt_mask/`` (falling back to ``mask/``); any non-zero pixel is foreground.
Predictions: ``PRED/<frame>/<sentence>.png``. IoU per (frame, sentence) over all
sentences; pairs whose ground truth is empty are skipped; the scene score is the mean.
The ReferSplat-compatible variant scores only the last sentence of each
(frame, category), since ReferSplat's renderer names files by category and later
sentences overwrite earlier ones.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
from PIL import Image

from gaussdet.errors import GaussDetError
from gaussdet.eval.common import iou, query_filename, read_pred_mask


def load_ref_annotations(scene_dir: str | os.PathLike, frames: list[str] | None = None) -> list[dict]:
    """[{frame, category, sentence, mask (bool [h, w])}] in file order."""

    scene_dir = Path(scene_dir)
    jdir = scene_dir / "json"
    files = sorted(jdir.glob("*.json")) + sorted((jdir / "test_json").glob("*.json"))
    if not files:
        raise GaussDetError("no Ref-LeRF annotations (json/*.json) found", scene_dir)
    mdir = scene_dir / "gt_mask" if (scene_dir / "gt_mask").is_dir() else scene_dir / "mask"
    out = []
    for f in files:
        if frames is not None and f.stem not in frames:
            continue
        try:
            objs = json.loads(f.read_text(encoding="utf-8-sig"))["object"]
        except (json.JSONDecodeError, KeyError, TypeError) as e:
            raise GaussDetError(f"not a Ref-LeRF annotation file ({type(e).__name__}: {e})", f) from None
        for o in objs:
            seg = str(o.get("segmentation", ""))
            mp = mdir / seg
            if not mp.is_file():
                cands = sorted(mdir.glob(f"{o['category']}*.png"))  # ReferSplat keys masks by prefix
                if not cands:
                    raise GaussDetError(f"mask '{seg}' of '{o['category']}' not found", mdir)
                mp = cands[0]
            mask = np.asarray(Image.open(mp).convert("L")) > 0
            for s in o.get("sentence", []):
                out.append({"frame": f.stem, "category": str(o["category"]), "sentence": str(s), "mask": mask})
    return out


def evaluate_ref_lerf(pred: str | os.PathLike, annotations: str | os.PathLike, frames: list[str] | None = None) -> dict:
    pred, annotations = Path(pred), Path(annotations)
    if not pred.is_dir():
        raise GaussDetError("prediction folder not found", pred)
    if not annotations.is_dir():
        raise GaussDetError("annotation folder not found", annotations)
    subs = [d for d in sorted(annotations.iterdir()) if (d / "json").is_dir()] if not (annotations / "json").is_dir() else []
    if subs:
        per = {d.name: evaluate_ref_lerf(pred / d.name, d, frames) for d in subs}
        return {"protocol": "ref-lerf", "miou": float(np.mean([r["miou"] for r in per.values()])),
                "miou_refersplat": float(np.mean([r["miou_refersplat"] for r in per.values()])),
                "scenes": per, "items": [dict(it, scene=s) for s, r in per.items() for it in r["items"]],
                "problems": [p for r in per.values() for p in r["problems"]]}
    ann = load_ref_annotations(annotations, frames)
    items, problems = [], []
    last: dict[tuple[str, str], int] = {}
    for a in ann:
        if not a["mask"].any():
            continue  # empty ground truth is skipped, as ReferSplat's test_miou
        p = read_pred_mask(pred / a["frame"] / f"{query_filename(a['sentence'])}.png", a["mask"].shape, problems)
        items.append({"frame": a["frame"], "category": a["category"], "sentence": a["sentence"],
                      "iou": iou(a["mask"], p) if p is not None else 0.0})
        last[(a["frame"], a["category"])] = len(items) - 1
    ious = np.array([it["iou"] for it in items])
    rs = np.array([items[i]["iou"] for i in last.values()])
    return {"protocol": "ref-lerf", "miou": float(ious.mean()) if len(ious) else 0.0,
            "miou_refersplat": float(rs.mean()) if len(rs) else 0.0, "num_sentences": len(items),
            "items": items, "problems": problems}
