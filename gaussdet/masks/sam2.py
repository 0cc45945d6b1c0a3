"""SAM 2 automatic masks (transformers' ``Sam2Model``) in LangSplat's layout, LaGa's filters.

The generator of :mod:`gaussdet.masks.sam` with SAM 2 in SAM's place: SAM's 32x32 point
grid, each point's three multimask outputs as levels s, m, l, a mask kept when its
predicted IoU >= 0.7 and its stability >= 0.85 (offset 1.0) and it covers >= 100 px,
then box NMS (0.7) and LaGa's per-level rules: the same functions and settings. Where
SAM 2 differs, its own processor decides: the image is resized to 1024x1024 (SAM pads
to a square instead), masks are upscaled from 256x256 straight to the image's size.

Weights: ``--mask-source sam2 --checkpoint facebook/sam2.1-hiera-large`` (a hub name, the
default, or a local folder saved by ``save_pretrained``); transformers and torchvision
(SAM 2's image processor) are the optional extra ``gaussdet[sam2]``.
"""

from __future__ import annotations

import importlib.metadata
import importlib.util
from pathlib import Path

import numpy as np
import torch
from PIL import Image

from gaussdet.errors import GaussDetError
from gaussdet.masks._upscale_kernels import composite_taps, mask_bitmaps, mask_stats
from gaussdet.masks.langsplat import write_mask_files
from gaussdet.masks.sam import SETTINGS, dedupe_levels, first_filters, stability_from_counts, stability_score
from gaussdet.utils.hf import hf_model

DEFAULT_MODEL = "facebook/sam2.1-hiera-large"
SIZES = ("tiny", "small", "base-plus", "large")  # the released SAM 2 / 2.1 Hiera sizes


def check_sam2(model: str | None) -> None:
    """What SAM 2 needs, checked before any work: its packages, and a model that can be
    found (a folder that exists, or a hub name)."""
    for module in ("transformers", "torchvision"):
        if importlib.util.find_spec(module) is None:
            raise GaussDetError(f"SAM 2 masks need {module}: pip install 'gaussdet[sam2]'")
    version = importlib.metadata.version("transformers")
    if int(version.split(".")[0]) < 5:  # Sam2Model came with transformers 5
        raise GaussDetError(f"SAM 2 masks need transformers >= 5 (installed: {version}): pip install 'gaussdet[sam2]'")
    name = model or DEFAULT_MODEL
    looks_local = name.startswith((".", "/", "~")) or name.count("/") != 1
    if looks_local and not Path(name).expanduser().is_dir():
        raise GaussDetError("SAM 2 model folder not found (give a folder saved by save_pretrained, or a hub name "
                            "such as facebook/sam2.1-hiera-large)", name)


def sam2_size(model: str | None) -> str | None:
    """The Hiera size a model name says (``facebook/sam2.1-hiera-large`` -> ``large``)."""
    name = (model or DEFAULT_MODEL).lower().replace("_", "-").replace("b+", "base-plus")
    return next((s for s in sorted(SIZES, key=len, reverse=True) if name.endswith(s) or f"-{s}-" in name), None)


def write_sam2_masks(scene, out_dir, model: str | None = None, device: str | None = None,
                     progress: bool = True) -> Path:
    """Segment every image into ``OUT/<name>_s.npy`` (one file per image, atomic, resumable)."""
    return write_mask_files(scene, out_dir, sam2_segmenter(model, device), "SAM 2 masks", progress)


def sam2_segmenter(model: str | None = None, device: str | None = None, settings: dict | None = None,
                   update: dict | None = None, model_obj=None, processor=None, batch: int = 16,
                   reference: bool = False):
    """``segment(image [H, W, 3] uint8) -> (layers, (h, w))`` for
    :func:`~gaussdet.masks.langsplat.write_mask_files`, SAM 2 loaded once (or given as
    ``model_obj`` / ``processor``). settings / update: the generator's thresholds (default
    :data:`~gaussdet.masks.sam.SETTINGS`, :data:`~gaussdet.masks.sam.UPDATE`). ``batch``:
    grid points decoded at once. ``reference``: every mask upscaled by the processor's
    ``post_process_masks`` and held at full resolution until box NMS (the same masks: the
    benchmark's and the tests' comparison)."""
    sam2, processor = hf_model("SAM 2", model or DEFAULT_MODEL, "Sam2Model", "Sam2Processor", model_obj, processor,
                               device, role="mask source", extra="sam2")
    st = dict(SETTINGS if settings is None else settings)
    dev = sam2.device

    def decoded(img, h, w):
        """(batch's low-res logits [B, 3, 256, 256] on the CPU, predicted IoU [B, 3]) per batch of grid points."""
        inputs = processor(images=Image.fromarray(img), return_tensors="pt")
        sizes = inputs["original_sizes"]
        embeddings = sam2.get_image_embeddings(inputs["pixel_values"].to(dev, sam2.dtype))
        points = _point_grid(st["points_per_side"]) * np.array([w, h])
        for start in range(0, len(points), batch):
            pts = points[start : start + batch]
            prompt = processor(original_sizes=sizes, input_points=[[[p.tolist()] for p in pts]],
                               input_labels=[[[1] for _ in pts]], return_tensors="pt")
            out = sam2(image_embeddings=embeddings, input_points=prompt["input_points"].to(dev),
                       input_labels=prompt["input_labels"].to(dev), multimask_output=True)
            yield out.pred_masks[0].float().cpu(), out.iou_scores[0].float().cpu().numpy(), sizes

    def reference_levels(img, h, w):
        kept = [([], [], []) for _ in range(3)]
        for low, iou, sizes in decoded(img, h, w):
            logits = processor.post_process_masks(low[None], sizes, binarize=False)[0].numpy()  # [B, 3, h, w]
            for k in range(3):  # level k: each point's k-th multimask output
                lg = logits[:, k]
                masks, stab = lg > 0.0, stability_score(lg, 0.0, 1.0)
                ok = first_filters(masks, iou[:, k], stab, st)
                for part, x in zip(kept[k], (masks, iou[:, k], stab)):
                    part.append(x[ok])
        empty = (np.zeros((0, h, w), bool), np.zeros(0, np.float32), np.zeros(0, np.float32))
        return [tuple(np.concatenate(p) if p else e for p, e in zip(lv, empty)) for lv in kept]

    def fast_levels(img, h, w):
        # A batch's masks whose predicted IoU passes are counted at the image's size without
        # being upscaled (post_process_masks: 256x256 straight to the image's size, one
        # bilinear pass; gaussdet.masks._upscale_kernels), and only the low-resolution logits
        # and box of one that passes are kept (a quarter of a megabyte, against 0.7 MB of bitmap
        # at 986x728): its bitmap is made if it survives box NMS.
        taps = None
        kept = [([], [], [], []) for _ in range(3)]  # low-res logits, IoU, stability, box per level
        for low, iou, _ in decoded(img, h, w):
            rows, levels = np.nonzero(iou >= st["pred_iou_thresh"])  # grid order within each level
            if not len(rows):
                continue
            if taps is None:  # one bilinear pass: the first of composite_taps is the identity
                taps = [composite_taps(n, n, n, out) for n, out in zip(low.shape[-2:], (h, w))]
            lows = np.ascontiguousarray(low[torch.as_tensor(rows), torch.as_tensor(levels)].numpy(), np.float32)
            counts, boxes = mask_stats(lows, *taps, 0.0)
            stab = stability_from_counts(counts[:, 0], counts[:, 1])
            ok = first_filters(None, iou[rows, levels], stab, st, area=counts[:, 2])
            for j in np.nonzero(ok)[0]:
                for part, x in zip(kept[levels[j]], (lows[j].copy(), iou[rows[j], levels[j]], stab[j], boxes[j])):
                    part.append(x)

        def take(lows):
            def masks(keep):
                return mask_bitmaps(np.stack([lows[i] for i in keep]), *taps, 0.0) if len(keep) else \
                    np.zeros((0, h, w), bool)
            return masks

        return [(take(lows), np.asarray(iou, np.float32), np.asarray(stab, np.float64),
                 np.asarray(box, np.float64).reshape(-1, 4)) for lows, iou, stab, box in kept]

    def segment(img):
        if img.shape[0] > 1080:  # LangSplat: downscale to 1080p
            s = 1080 / img.shape[0]
            img = np.asarray(Image.fromarray(img).resize((round(img.shape[1] * s), 1080), Image.BILINEAR))
        h, w = img.shape[:2]
        with torch.no_grad():
            kept = reference_levels(img, h, w) if reference else fast_levels(img, h, w)
            return dedupe_levels(kept, settings=st, update=update), (h, w)

    return segment


def _point_grid(n: int) -> np.ndarray:
    """SAM's grid: [n*n, 2] (x, y) in [0, 1], n points a side, half a step from the edges."""
    side = np.linspace(1 / (2 * n), 1 - 1 / (2 * n), n)
    return np.stack([np.tile(side[None, :], (n, 1)), np.tile(side[:, None], (1, n))], -1).reshape(-1, 2)
