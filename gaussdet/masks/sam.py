"""SAM automatic masks in LangSplat's layout (levels default/s/m/l), LaGa's settings.

LangSplat's fork of SAM's automatic generator keeps, for every grid point, the three
multimask outputs as levels s, m, l (and all of them as ``default``). We do the same
with the official ``segment-anything`` package: a 32x32 point grid through
``SamPredictor`` with ``multimask_output=True``; masks are kept when predicted IoU
>= 0.7 and stability score >= 0.85 (offset 1.0), de-duplicated per level by box NMS
(0.7), then LaGa's extra per-level mask NMS (``masks_update``: IoU 0.8, score
= stability x predicted IoU >= 0.7, containment: intersection < 50% of one and >= 85%
of the other; if a filter would drop everything the top 3 are kept), and masks under
100 px are removed. Difference from LangSplat: no extra crop layer (crop_n_layers=1
there). Images taller than 1080 px are downscaled to 1080 p first, as LangSplat does.

Weights: ``--checkpoint sam_vit_h_4b8939.pth`` (ViT-H, as the papers use); the
package is the optional extra ``gaussdet[sam]``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from PIL import Image

from gaussdet.boxes import nms
from gaussdet.errors import GaussDetError
from gaussdet.masks.langsplat import write_mask_files
from gaussdet.utils.torch_pair import pair_problem

SETTINGS = dict(points_per_side=32, pred_iou_thresh=0.7, box_nms_thresh=0.7, stability_score_thresh=0.85,
                min_mask_region_area=100)
UPDATE = dict(iou_thr=0.8, score_thr=0.7, inner_thr=0.5)


def stability_score(logits: np.ndarray, threshold: float = 0.0, offset: float = 1.0) -> np.ndarray:
    """SAM's stability: IoU of the masks thresholded at +offset and -offset."""
    hi = (logits > threshold + offset).sum((-1, -2))
    lo = (logits > threshold - offset).sum((-1, -2))
    return hi / np.maximum(lo, 1)


def mask_boxes(masks: np.ndarray) -> np.ndarray:
    """[M, H, W] bool -> [M, 4] xyxy with inclusive max (SAM's ``batched_mask_to_box``
    convention, so both give the same NMS); [0, 0, 0, 0] for an empty mask."""
    out = np.zeros((len(masks), 4))
    if len(masks) == 0:
        return out
    rows, cols = masks.any(2), masks.any(1)  # [M, H], [M, W]
    nonempty = rows.any(1)
    h, w = masks.shape[1:]
    out[:, 0] = np.where(nonempty, cols.argmax(1), 0)
    out[:, 1] = np.where(nonempty, rows.argmax(1), 0)
    out[:, 2] = np.where(nonempty, w - 1 - cols[:, ::-1].argmax(1), 0)
    out[:, 3] = np.where(nonempty, h - 1 - rows[:, ::-1].argmax(1), 0)
    return out


def box_nms(masks: np.ndarray, scores: np.ndarray, thr: float, boxes=mask_boxes) -> np.ndarray:
    return nms(boxes(masks), scores, thr) if len(masks) else np.zeros(0, np.int64)


def masks_update(masks: np.ndarray, scores: np.ndarray, iou_thr=0.8, score_thr=0.7, inner_thr=0.5) -> np.ndarray:
    """LaGa / LangSplat ``masks_update`` for one level: indices of the kept masks.

    Drop masks scoring below ``score_thr``; among overlapping pairs (IoU > iou_thr) keep
    the higher score; drop the lower-scoring of a containment pair (intersection below
    ``inner_thr`` of one mask and at least 0.85 of the other). Keep the top 3 if
    everything would go."""
    n = len(masks)
    if n == 0:
        return np.zeros(0, np.int64)
    order = np.argsort(-scores, kind="stable")
    flat = masks[order].reshape(n, -1).astype(np.float32)
    area = flat.sum(1)
    inter = flat @ flat.T
    union = area[:, None] + area[None, :] - inter
    iou = inter / np.maximum(union, 1)
    ratio = inter / np.maximum(area[:, None], 1)  # [i, j]: fraction of mask i covered by j
    # mask i goes when a higher-scoring mask j (j < i) overlaps it or forms a containment pair
    drop = (iou > iou_thr) | ((ratio >= 0.85) & (ratio.T < inner_thr)) | ((ratio.T >= 0.85) & (ratio < inner_thr))
    keep = ~np.tril(drop, k=-1).any(1)
    keep &= scores[order] >= score_thr
    if not keep.any():
        keep[: min(3, n)] = True
    return np.sort(order[keep])


def levels_from_multimask(masks: np.ndarray, iou_preds: np.ndarray, logits: np.ndarray, stability=stability_score,
                          boxes=mask_boxes) -> list[list[np.ndarray]]:
    """[P, 3, H, W] multimask outputs of P grid points -> boolean masks per layer
    (default, s, m, l) after SAM's filters and LaGa's per-level NMS. ``stability`` and
    ``boxes``: the real SAM path passes segment-anything's own functions."""
    levels = []
    for k in range(3):
        m, iou, lg = masks[:, k], iou_preds[:, k], logits[:, k]
        stab = stability(lg)
        ok = (iou >= SETTINGS["pred_iou_thresh"]) & (stab >= SETTINGS["stability_score_thresh"])
        ok &= m.reshape(len(m), -1).sum(1) >= SETTINGS["min_mask_region_area"]
        m, iou, stab = m[ok], iou[ok], stab[ok]
        keep = box_nms(m, iou, SETTINGS["box_nms_thresh"], boxes)
        m, score = m[keep], (stab * iou)[keep]
        keep = masks_update(m, score, **UPDATE)
        levels.append([m[i] for i in keep])
    return [levels[0] + levels[1] + levels[2]] + levels


def sam_import_error(e: ImportError) -> str:
    """What to install, from what failed to import: segment-anything itself, or the
    torchvision it imports (which must be the build paired with the installed torch)."""
    name = (getattr(e, "name", None) or "").split(".")[0]
    if name == "torchvision" or "torchvision" in str(e):
        return pair_problem() or (f"SAM (segment-anything) needs torchvision, the build paired with torch "
                                  f"{torch.__version__}: see the README's install matrix ({e})")
    return f"SAM needs the segment-anything package: pip install 'gaussdet[sam]' ({e})"


def write_sam_masks(scene, out_dir, checkpoint: str | None = None, model_type: str = "vit_h", device: str | None = None,
                    progress: bool = True) -> Path:
    """Segment every image into ``OUT/<name>_s.npy`` (one file per image, atomic, resumable)."""

    return write_mask_files(scene, out_dir, sam_segmenter(checkpoint, model_type, device), "SAM masks", progress)


def sam_segmenter(checkpoint: str | None, model_type: str = "vit_h", device: str | None = None):
    """SAM loaded once: ``segment(image [H, W, 3] uint8) -> (layers, (h, w))`` for
    :func:`~gaussdet.masks.langsplat.write_mask_files`."""

    if not checkpoint:
        raise GaussDetError("SAM needs --checkpoint (e.g. sam_vit_h_4b8939.pth from the segment-anything release)")
    if not Path(checkpoint).is_file():
        raise GaussDetError("SAM checkpoint not found", checkpoint)
    try:  # optional extra
        from segment_anything import SamPredictor, sam_model_registry
        from segment_anything.utils.amg import batched_mask_to_box, build_point_grid, calculate_stability_score
    except (ImportError, RuntimeError) as e:  # RuntimeError: a torchvision built for another torch
        raise GaussDetError(sam_import_error(e)) from None
    dev = device or ("cuda" if torch.cuda.is_available() else "cpu")
    sam = sam_model_registry[model_type](checkpoint=checkpoint).to(dev)
    pred = SamPredictor(sam)

    def segment(img):
        if img.shape[0] > 1080:  # LangSplat: downscale to 1080p

            s = 1080 / img.shape[0]
            img = np.asarray(Image.fromarray(img).resize((round(img.shape[1] * s), 1080), Image.BILINEAR))
        h, w = img.shape[:2]
        pred.set_image(img)
        pts = build_point_grid(SETTINGS["points_per_side"]) * np.array([w, h])  # SAM's own grid
        all_iou, all_lg = [], []
        with torch.no_grad():
            for i in range(0, len(pts), 64):
                p = pred.transform.apply_coords(pts[i : i + 64], (h, w))
                pt = torch.as_tensor(p, dtype=torch.float32, device=dev)[:, None, :]
                lab = torch.ones(pt.shape[:2], dtype=torch.int64, device=dev)
                lg, iou, _ = pred.predict_torch(pt, lab, multimask_output=True, return_logits=True)
                all_lg.append(lg.cpu().numpy())
                all_iou.append(iou.cpu().numpy())
        lg = np.concatenate(all_lg)
        thr = pred.model.mask_threshold
        return levels_from_multimask(
            lg > thr, np.concatenate(all_iou), lg,
            stability=lambda x: calculate_stability_score(torch.from_numpy(x), thr, 1.0).numpy(),
            boxes=lambda m: batched_mask_to_box(torch.from_numpy(m)).numpy().astype(np.float64)), (h, w)

    return segment
