"""Boxes refined to masks (beyond the paper): Grounded-SAM's recipe.

A detection box without a mask (a VLM's box for a sentence, a box detector's, a COCO file
of boxes) prompts a promptable segmenter with that box, and the mask it returns becomes
the detection's mask, so that ``--label-maps masks`` paints the object's pixels instead of
its box. Refiners: SAM 2 (``Sam2Model``) and SAM 3's tracker (``Sam3TrackerModel``), both
through transformers; and, on a synthetic scene, the simulated one
(:mod:`gaussdet.synth.refine`), a measuring instrument. A refiner's module is imported only
when it is built (as the detectors'). Results are kept per image (:func:`refine_scene`):
an interrupted run resumes, and the same boxes are never refined twice.
"""

from __future__ import annotations

import hashlib
import importlib
import json
from pathlib import Path

import numpy as np
import torch
from PIL import Image
from tqdm import tqdm

from gaussdet.detect.registry import REFINERS
from gaussdet.errors import ConfigError
from gaussdet.io.detections import Detections, ImageDetections
from gaussdet.io.rle import encode
from gaussdet.utils.atomic import write_json
from gaussdet.utils.hf import hf_model

__all__ = ["REFINERS", "BoxRefiner", "make_refiner", "refine_scene"]
_BUILT = {"sam2": ("gaussdet.detect.refine", "Sam2Refiner"), "sam3": ("gaussdet.detect.refine", "Sam3Refiner"),
          "simulated": ("gaussdet.synth.refine", "SimulatedRefiner")}


class BoxRefiner:
    """``masks(image, boxes, image_name) -> [K] compressed COCO RLE`` of the boxes' objects;
    ``name`` and ``config`` identify its behaviour (the cache key)."""

    name = ""
    simulated = False

    def __init__(self, config: dict):
        self.config = config

    def masks(self, image: np.ndarray, boxes: np.ndarray, image_name: str = "") -> list[dict]:
        """image: [H, W, 3] uint8 RGB; boxes: [K, 4] xyxy pixels."""
        raise NotImplementedError

    def key(self) -> str:
        blob = json.dumps({"refiner": self.name, "config": self.config}, sort_keys=True)
        return hashlib.sha1(blob.encode()).hexdigest()[:16]


def make_refiner(name: str, **options) -> BoxRefiner:
    if name not in _BUILT:
        raise ConfigError(f"unknown mask refiner '{name}' ({', '.join(r for r in REFINERS if r != 'off')})")
    module, cls = _BUILT[name]
    return getattr(importlib.import_module(module), cls)(**options)


class _TransformersRefiner(BoxRefiner):
    """A promptable segmenter of transformers prompted with boxes: one vision pass an image,
    one mask a box (``multimask_output=False``: the mask SAM picks for an unambiguous
    prompt), upscaled to the image by the processor, binarised at 0."""

    TITLE = MODEL_CLASS = PROCESSOR_CLASS = DEFAULT = ""

    def __init__(self, model: str | None = None, device: str | None = None, model_obj=None, processor=None, **_):
        name = model or self.DEFAULT
        super().__init__({"model": str(name)})
        self.model, self.processor = hf_model(self.TITLE, name, self.MODEL_CLASS, self.PROCESSOR_CLASS, model_obj,
                                              processor, device, role="mask refiner", extra="sam2")

    def masks(self, image, boxes, image_name=""):
        if len(boxes) == 0:
            return []
        dev = self.model.device
        inputs = self.processor(images=Image.fromarray(image), input_boxes=[np.asarray(boxes, float).tolist()],
                                return_tensors="pt")
        with torch.no_grad():
            out = self.model(pixel_values=inputs["pixel_values"].to(dev, self.model.dtype),
                             input_boxes=inputs["input_boxes"].to(dev), multimask_output=False)
        m = self.processor.post_process_masks(out.pred_masks.float().cpu(), inputs["original_sizes"])[0]
        return [encode(x) for x in m[:, 0].numpy().astype(bool)]


class Sam2Refiner(_TransformersRefiner):
    name, TITLE, MODEL_CLASS, PROCESSOR_CLASS, DEFAULT = "sam2", "SAM 2", "Sam2Model", "Sam2Processor", \
        "facebook/sam2.1-hiera-large"


class Sam3Refiner(_TransformersRefiner):
    """SAM 3's tracker (its SAM-2-style interactive segmenter on SAM 3's backbone)."""

    name, TITLE, MODEL_CLASS, PROCESSOR_CLASS, DEFAULT = "sam3", "SAM 3 tracker", "Sam3TrackerModel", \
        "Sam3TrackerProcessor", "facebook/sam3"


def refine_scene(scene, det: Detections, refiner: BoxRefiner, cache_dir: str | Path, progress: bool = True) -> Detections:
    """``det`` with a mask for every detection that has none, from ``refiner`` prompted
    with its box on its image (detections with a mask keep it). One file an image under
    ``cache_dir/<refiner key>/``, reused while that image's boxes are the same."""
    folder = Path(cache_dir) / refiner.key()
    out = Detections(list(det.prompts), {}, {**det.info, "refined_masks": {"refiner": refiner.name, **refiner.config}})
    cams = {c.name: c for c in scene.cameras}
    for name in tqdm(sorted(det.images), desc=f"masks from boxes ({refiner.name})", unit="image",
                     disable=not progress):
        d = det.images[name]
        todo = [i for i in range(len(d)) if d.masks is None or d.masks[i] is None]
        if not todo or name not in cams:  # (an image of a detection file that is not among the views: kept)
            out.images[name] = d
            continue
        boxes = d.boxes[todo].astype(np.float64)
        path = folder / f"{name}.json"
        masks = _cached(path, boxes)
        if masks is None:
            image = scene.load_image(cams[name]) if not refiner.simulated else np.zeros((d.height, d.width, 3),
                                                                                      np.uint8)
            masks = refiner.masks(image, boxes, name)
            write_json(path, {"boxes": boxes.round(3).tolist(), "masks": masks}, indent=None)
        full = list(d.masks) if d.masks is not None else [None] * len(d)
        for i, m in zip(todo, masks):
            full[i] = m
        out.images[name] = ImageDetections(d.boxes, d.labels, d.scores, d.width, d.height, full)
    return out


def _cached(path: Path, boxes: np.ndarray) -> list | None:
    """The masks kept at ``path`` when they were made for these boxes."""
    if not path.is_file():
        return None
    try:
        entry = json.loads(path.read_text())
    except (OSError, ValueError):
        return None  # damaged: made again
    if np.asarray(entry.get("boxes"), np.float64).shape != boxes.shape or not np.allclose(
            entry["boxes"], boxes.round(3), atol=1e-3) or len(entry.get("masks", ())) != len(boxes):
        return None
    return entry["masks"]
