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

The image is embedded by :mod:`gaussdet.masks.sam_encoder` (segment-anything's ViT with
its attention fused), the grid decoded by :mod:`gaussdet.masks.sam_decoder` (the same
arithmetic as segment-anything's ``MaskDecoder``, reordered: 3-4x less work on a CPU);
masks failing the predicted-IoU filter are never upscaled; the others are scored at the
image's size (stability, area, box) without being upscaled, by the compiled kernels of
:mod:`gaussdet.masks._upscale_kernels` on a CPU (one at a time through torch elsewhere),
keeping only the low-resolution logits of those that pass until box NMS has chosen (a
full-resolution bitmap is made for the survivors alone).
``reference=True`` runs the same generator through ``SamPredictor.set_image`` and
``predict_torch``; both keep the same masks.

Weights: ``--checkpoint sam_vit_h_4b8939.pth`` (ViT-H, as the papers use); the
package is the optional extra ``gaussdet[sam]``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from PIL import Image

from gaussdet.boxes import nms
from gaussdet.errors import GaussDetError
from gaussdet.masks import _upscale_kernels
from gaussdet.masks.langsplat import write_mask_files
from gaussdet.masks.sam_decoder import grid_masks, low_res_read
from gaussdet.masks.sam_encoder import set_image
from gaussdet.utils.torch_pair import pair_problem

SETTINGS = dict(points_per_side=32, pred_iou_thresh=0.7, box_nms_thresh=0.7, stability_score_thresh=0.85,
                min_mask_region_area=100)
UPDATE = dict(iou_thr=0.8, score_thr=0.7, inner_thr=0.5)
# False: on a CPU too, every mask is upscaled through torch to be scored (the path other
# devices take; benchmarks/sam.py times both in one run)
CPU_KERNELS = True


def stability_score(logits: np.ndarray, threshold: float = 0.0, offset: float = 1.0) -> np.ndarray:
    """SAM's stability: IoU of the masks thresholded at +offset and -offset."""
    hi = (logits > threshold + offset).sum((-1, -2))
    return stability_from_counts(hi, (logits > threshold - offset).sum((-1, -2)))


def stability_from_counts(hi: np.ndarray, lo: np.ndarray) -> np.ndarray:
    """Stability from the pixel counts above +offset (hi) and -offset (lo): hi / lo (0 for
    an empty mask)."""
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
    kept = []
    for k in range(3):
        m, iou, stab = masks[:, k], iou_preds[:, k], stability(logits[:, k])
        ok = first_filters(m, iou, stab)
        kept.append((m[ok], iou[ok], stab[ok]))
    return dedupe_levels(kept, boxes)


def first_filters(masks: np.ndarray | None, iou: np.ndarray, stab: np.ndarray, settings: dict | None = None,
                  area: np.ndarray | None = None) -> np.ndarray:
    """SAM's per-mask filters (predicted IoU, stability, area): [M] bool. Each mask is
    judged alone, so a batch at a time gives what all at once gives. ``area`` [M]: the
    masks' pixel counts, when the masks themselves are not at hand."""
    st = SETTINGS if settings is None else settings
    ok = (iou >= st["pred_iou_thresh"]) & (stab >= st["stability_score_thresh"])
    if area is None:
        area = masks.reshape(len(masks), -1).sum(1)
    return ok & (area >= st["min_mask_region_area"])


def dedupe_levels(kept, boxes=mask_boxes, settings: dict | None = None, update: dict | None = None):
    """Per level s, m, l, in grid order, either (masks [M, H, W], iou [M], stability [M])
    or (take, iou [M], stability [M], boxes [M, 4]) with ``take(indices) -> [n, H, W]``
    bool, for masks held elsewhere until they survive box NMS -> layers (default, s, m,
    l): box NMS, then LaGa's ``masks_update`` per level."""
    st = SETTINGS if settings is None else settings
    levels = []
    for entry in kept:
        if len(entry) == 4:
            take, iou, stab, box = entry
        else:
            m, iou, stab = entry
            box = boxes(m) if len(m) else np.zeros((0, 4))
            take = m.__getitem__
        keep = nms(box, iou, st["box_nms_thresh"]) if len(iou) else np.zeros(0, np.int64)
        m, score = take(keep), (stab * iou)[keep]
        keep = masks_update(m, score, **(UPDATE if update is None else update))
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
        from segment_anything import sam_model_registry
    except (ImportError, RuntimeError) as e:  # RuntimeError: a torchvision built for another torch
        raise GaussDetError(sam_import_error(e)) from None
    dev = device or ("cuda" if torch.cuda.is_available() else "cpu")
    return grid_segmenter(sam_model_registry[model_type](checkpoint=checkpoint).to(dev))


def grid_segmenter(sam, settings: dict | None = None, update: dict | None = None, reference: bool = False):
    """``segment(image)`` for a loaded ``segment_anything`` ``Sam`` (on its device).

    settings / update: the generator's thresholds (default :data:`SETTINGS`, :data:`UPDATE`;
    tests lower them so that many masks survive). reference: segment-anything's own path
    (``SamPredictor.set_image`` and ``predict_torch``, several times slower) instead of
    :func:`~gaussdet.masks.sam_encoder.set_image`, :func:`~gaussdet.masks.sam_decoder.grid_masks`
    and the per-mask scoring below; both give the same masks.
    """
    try:
        from segment_anything import SamPredictor
        from segment_anything.utils.amg import batched_mask_to_box, build_point_grid, calculate_stability_score
    except (ImportError, RuntimeError) as e:
        raise GaussDetError(sam_import_error(e)) from None
    st = dict(SETTINGS if settings is None else settings)
    pred = SamPredictor(sam)
    dev, thr = sam.device, sam.mask_threshold

    def boxes(m):
        return batched_mask_to_box(torch.from_numpy(m)).numpy().astype(np.float64)

    def reference_levels(coords, h, w):
        kept = [([], [], []) for _ in range(3)]
        for i in range(0, len(coords), 64):
            pt = coords[i : i + 64, None, :]
            lg, iou, _ = pred.predict_torch(pt, torch.ones(pt.shape[:2], dtype=torch.int64, device=dev),
                                            multimask_output=True, return_logits=True)
            lg, iou = lg.flatten(0, 1), iou.flatten()
            index = np.arange(i * 3, i * 3 + len(lg))
            stab = calculate_stability_score(lg, thr, 1.0).cpu().numpy()
            masks, iou = (lg > thr).cpu().numpy(), iou.cpu().numpy()
            ok = first_filters(masks, iou, stab, st)
            for k in range(3):  # index = prompt * 3 + level
                sel = ok & (index % 3 == k)
                for part, x in zip(kept[k], (masks, iou, stab)):
                    part.append(x[sel])
        empty = (np.zeros((0, h, w), bool), np.zeros(0, np.float32), np.zeros(0, np.float32))
        return [tuple(np.concatenate(p) if p else e for p, e in zip(lv, empty)) for lv in kept]

    def fast_levels(coords, h, w):
        # Only the low-resolution logits of a mask that passes are kept (a quarter of a
        # megabyte, against 2.9 MB of full-resolution floats); its full-resolution bitmap is
        # made again if it survives box NMS. On a CPU a mask is counted at full resolution
        # without being upscaled (gaussdet.masks._upscale_kernels); elsewhere it is upscaled
        # one at a time, its logits staying in cache.
        score, bitmaps = _full_resolution(sam.image_encoder.img_size, sam.prompt_encoder.mask_input_size,
                                          pred.input_size, (h, w), thr, dev)
        kept = [([], [], [], []) for _ in range(3)]  # low-res logits, IoU, stability, box per level
        for index, low, iou in grid_masks(sam, pred.features, coords, min_iou=st["pred_iou_thresh"],
                                          input_size=pred.input_size):
            stab, area, box = score(low)
            index, iou = index.cpu().numpy(), iou.cpu().numpy()
            ok = first_filters(None, iou, stab, st, area=area)
            for j in np.nonzero(ok)[0]:  # index = prompt * 3 + level
                for part, x in zip(kept[index[j] % 3], (low[j], iou[j], stab[j], box[j])):
                    part.append(x)

        def take(lows):
            def masks(keep):
                return bitmaps([lows[i] for i in keep]) if len(keep) else np.zeros((0, h, w), bool)
            return masks

        return [(take(lows), np.asarray(iou, np.float32), np.asarray(stab, np.float32),
                 np.asarray(box, np.float64).reshape(-1, 4)) for lows, iou, stab, box in kept]

    def segment(img):
        if img.shape[0] > 1080:  # LangSplat: downscale to 1080p
            s = 1080 / img.shape[0]
            img = np.asarray(Image.fromarray(img).resize((round(img.shape[1] * s), 1080), Image.BILINEAR))
        h, w = img.shape[:2]
        with torch.no_grad():
            pred.set_image(img) if reference else set_image(pred, img)
            pts = build_point_grid(st["points_per_side"]) * np.array([w, h])  # SAM's own grid
            coords = torch.as_tensor(pred.transform.apply_coords(pts, (h, w)), dtype=torch.float32, device=dev)
            kept = reference_levels(coords, h, w) if reference else fast_levels(coords, h, w)
            return dedupe_levels(kept, boxes, st, update), (h, w)

    return segment


def _full_resolution(img_size: int, low_size: tuple[int, int], input_size: tuple[int, int],
                     original_size: tuple[int, int], thr: float, device):
    """What the generator needs of a mask at the image's size, from its low-res logits.

    low_size: the decoder's low-res mask size (``prompt_encoder.mask_input_size``, 256x256).
    Returns ``score(low [M, 256, 256]) -> (stability [M], area [M], box [M, 4] xyxy)``
    and ``bitmaps(list of [256, 256]) -> [m, H, W] bool``, both as numpy arrays, with
    ``Sam.postprocess_masks``'s upscaling and SAM's ``calculate_stability_score`` (offset
    1.0) and ``batched_mask_to_box`` conventions. On a CPU the compiled kernels count
    without upscaling; on another device every mask is upscaled by :func:`_upscaler`."""
    from segment_anything.utils.amg import batched_mask_to_box, calculate_stability_score

    if torch.device(device).type == "cpu" and CPU_KERNELS:
        k = _upscale_kernels
        taps = [k.composite_taps(n, img_size, crop, out) for n, crop, out in zip(low_size, input_size, original_size)]

        def score(low):
            counts, boxes = k.mask_stats(np.ascontiguousarray(low.numpy(), np.float32), *taps, thr)
            # calculate_stability_score: intersections / unions, in float32
            stab = (torch.from_numpy(counts[:, 0]).float() / torch.from_numpy(counts[:, 1]).float()).numpy()
            return stab, counts[:, 2], boxes

        def bitmaps(lows):
            return k.mask_bitmaps(np.ascontiguousarray(torch.stack(lows).numpy(), np.float32), *taps, thr)

        return score, bitmaps

    up = _upscaler(img_size, input_size, original_size)

    def score(low):
        stats = []
        for lg in low:
            full = up(lg)
            m = full > thr
            stats.append((calculate_stability_score(full, thr, 1.0), m.sum(), batched_mask_to_box(m)))
        return tuple(torch.stack(x).cpu().numpy() for x in zip(*stats))

    def bitmaps(lows):
        return np.stack([(up(x) > thr).cpu().numpy() for x in lows])

    return score, bitmaps


def _upscaler(img_size: int, input_size: tuple[int, int], original_size: tuple[int, int]):
    """``Sam.postprocess_masks`` for one mask: [256, 256] low-res logits -> [H, W].

    The first bilinear pass reads only the low-res rows and columns that the crop to
    ``input_size`` keeps (plus one, the interpolation's neighbour): the same source
    coordinates, taps and weights, so the same numbers, without upscaling the padding."""
    ih, iw = input_size

    def up(low):
        n = low.shape[-1]
        f = img_size // n
        r, c = low_res_read(n, img_size, input_size)
        x = F.interpolate(low[None, None, :r, :c], (r * f, c * f), mode="bilinear", align_corners=False)
        return F.interpolate(x[..., :ih, :iw], original_size, mode="bilinear", align_corners=False)[0, 0]

    return up
