"""Self-checks of a synthetic scene: ground truth vs labels, detector vs ground truth."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from gaussdet.boxes import box_iou
from gaussdet.synth.sources import _bbox, instance_mask, load_gt
from gaussdet.utils.atomic import save_png
from gaussdet.utils.names import query_filename


def write_gt_predictions(scene_dir: str | Path, out: str | Path) -> Path:
    """The rendered ground-truth instance masks as LeRF-OVS predictions (category unions)."""
    scene_dir, out = Path(scene_dir), Path(out)
    gt = load_gt(scene_dir)
    for f in gt["eval_frames"]:
        m = instance_mask(scene_dir, f)
        for cat in gt["object_categories"]:
            ids = [o["instance"] for o in gt["objects"] if o["category"] == cat]
            save_png(out / f / f"{query_filename(cat)}.png", (np.isin(m, ids) * 255).astype(np.uint8))
    return out


def detection_precision_recall(scene_dir, det, min_pixels: int = 40, iou_thr: float = 0.5) -> dict:
    """Boxes vs visible ground-truth boxes: a detection is correct if it overlaps an
    unmatched GT box of its prompt's category with IoU >= ``iou_thr``."""
    scene_dir = Path(scene_dir)
    gt = load_gt(scene_dir)
    tp = fp = fn = 0
    for name, d in det.images.items():
        m = instance_mask(scene_dir, name)
        gts = [(o["category"], _bbox(m == o["instance"])) for o in gt["objects"]
               if (m == o["instance"]).sum() >= min_pixels and o["category"] in det.prompts]
        used = set()
        for b, lab in zip(d.boxes, d.labels):
            cat = det.prompts[int(lab)]
            best, bj = 0.0, -1
            for j, (c, gb) in enumerate(gts):
                if c == cat and j not in used:
                    v = float(box_iou(b[None].astype(np.float64), gb[None])[0, 0])
                    if v > best:
                        best, bj = v, j
            if best >= iou_thr:
                tp += 1
                used.add(bj)
            else:
                fp += 1
        fn += len(gts) - len(used)
    return {"precision": tp / max(tp + fp, 1), "recall": tp / max(tp + fn, 1), "true_positives": tp,
            "false_positives": fp, "missed": fn}
