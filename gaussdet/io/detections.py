"""2D detections and their exchange format, COCO-style detection JSON.

``images [{id, file_name, width, height}]``, ``categories [{id, name}]`` whose names are
the prompts (class labels or referring sentences), ``annotations [{id, image_id,
category_id, bbox [x, y, w, h] in original pixels, score, segmentation}]``. ``info``
says which detector made the file (and ``simulated: true`` for the synthetic
benchmark's). ``segmentation`` (optional, an instance mask from a detector such as
SAM 3) is read in any COCO spelling and written as compressed RLE (:mod:`gaussdet.io.rle`).
"""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from gaussdet.errors import GaussDetError
from gaussdet.io.rle import MaskError, compressed, decode
from gaussdet.utils.atomic import write_json


@dataclass
class ImageDetections:
    """Detections of one image. boxes [K, 4] xyxy pixels; labels [K] prompt index;
    scores [K] (NaN where the detector gives none, e.g. Qwen2.5-VL); masks: None (a box
    detector), else K instance masks as compressed COCO RLE at width x height (None for
    a detection without one)."""

    boxes: np.ndarray
    labels: np.ndarray
    scores: np.ndarray
    width: int
    height: int
    masks: list | None = None

    @classmethod
    def empty(cls, width: int, height: int) -> "ImageDetections":
        return cls(np.zeros((0, 4), np.float32), np.zeros(0, np.int64), np.zeros(0, np.float32), width, height)

    def __len__(self) -> int:
        return len(self.labels)

    def take(self, index) -> "ImageDetections":
        """The detections at ``index`` (indices or a bool [K] array), masks included."""
        index = np.flatnonzero(index) if np.asarray(index).dtype == bool else np.asarray(index, np.int64)
        masks = None if self.masks is None else [self.masks[i] for i in index]
        return ImageDetections(self.boxes[index].reshape(-1, 4), self.labels[index], self.scores[index], self.width,
                               self.height, masks)

    def relabelled(self, labels: np.ndarray) -> "ImageDetections":
        return ImageDetections(self.boxes, np.asarray(labels, np.int64), self.scores, self.width, self.height,
                               self.masks)

    def mask(self, i: int) -> np.ndarray | None:
        """Detection i's mask, bool [height, width], or None."""
        if self.masks is None or self.masks[i] is None:
            return None
        return decode(self.masks[i], self.height, self.width)

    @staticmethod
    def concat(parts: list["ImageDetections"], width: int, height: int) -> "ImageDetections":
        """One image's detections from several calls (prompt groups), in order."""
        if not parts:
            return ImageDetections.empty(width, height)
        masks = None
        if any(q.masks is not None for q in parts):
            masks = [m for q in parts for m in (q.masks if q.masks is not None else [None] * len(q))]
        return ImageDetections(np.concatenate([q.boxes for q in parts]).reshape(-1, 4).astype(np.float32),
                               np.concatenate([q.labels for q in parts]).astype(np.int64),
                               np.concatenate([q.scores for q in parts]).astype(np.float32), width, height, masks)


@dataclass
class Detections:
    """Detections for a set of images with one prompt list."""

    prompts: list[str]
    images: dict[str, ImageDetections] = field(default_factory=dict)  # image stem -> detections
    info: dict = field(default_factory=dict)

    def prompt_index(self, prompt: str) -> int:
        try:
            return self.prompts.index(prompt)
        except ValueError:
            raise GaussDetError(f"prompt '{prompt}' is not in the detections (have: {', '.join(self.prompts[:8])})") from None

    def subset(self, prompts: list[str]) -> "Detections":
        """Only the given prompts, re-indexed in that order."""
        idx = {self.prompt_index(p): i for i, p in enumerate(prompts)}
        out = Detections(list(prompts), {}, dict(self.info))
        for k, d in self.images.items():
            kept = d.take(np.array([int(l) in idx for l in d.labels], bool))
            out.images[k] = kept.relabelled(np.array([idx[int(l)] for l in kept.labels], np.int64))
        return out

    def merge(self, other: "Detections") -> "Detections":
        """Union of two sets over the union of prompts (other's prompts appended)."""
        prompts = list(self.prompts) + [p for p in other.prompts if p not in self.prompts]
        out = Detections(prompts, {}, dict(self.info))
        for src in (self, other):
            remap = np.array([prompts.index(p) for p in src.prompts], np.int64)
            for k, d in src.images.items():
                cur = out.images.get(k, ImageDetections.empty(d.width, d.height))
                out.images[k] = ImageDetections.concat([cur, d.relabelled(remap[d.labels] if len(d) else d.labels)],
                                                       d.width, d.height)
        return out


def to_coco(det: Detections) -> dict:
    images, anns = [], []
    for i, (name, d) in enumerate(sorted(det.images.items())):
        images.append({"id": i + 1, "file_name": name, "width": int(d.width), "height": int(d.height)})
        for j, (b, l, s) in enumerate(zip(d.boxes, d.labels, d.scores)):
            x1, y1, x2, y2 = (float(v) for v in b)
            a = {"id": len(anns) + 1, "image_id": i + 1, "category_id": int(l) + 1,
                 "bbox": [round(x1, 3), round(y1, 3), round(x2 - x1, 3), round(y2 - y1, 3)],
                 "area": round((x2 - x1) * (y2 - y1), 3), "iscrowd": 0}
            if np.isfinite(s):
                a["score"] = round(float(s), 5)
            if d.masks is not None and d.masks[j] is not None:
                a["segmentation"] = d.masks[j]
                a["area"] = int(d.mask(j).sum())  # COCO's area of a segmented instance: its mask's pixels
            anns.append(a)
    return {"info": det.info, "images": images,
            "categories": [{"id": i + 1, "name": p} for i, p in enumerate(det.prompts)], "annotations": anns}


def detections_key(det: Detections) -> str:
    """A content key of ``det`` that a write and a read back keep: the prompts and, per
    image, its size, boxes (to the file's 3 decimals), labels, scores (5) and masks; not
    ``info`` (which a read adds to) nor the area (which a read derives from rounded boxes)."""
    coco = to_coco(det)
    coco.pop("info")
    for a in coco["annotations"]:
        a.pop("area")
    return hashlib.sha1(json.dumps(coco, sort_keys=True).encode()).hexdigest()


def write_coco(path: str | os.PathLike, det: Detections) -> None:
    write_json(path, to_coco(det), indent=None)


def read_coco(path: str | os.PathLike) -> Detections:
    """Read COCO-style detections (categories named by the prompts).

    Boxes that cannot be used are dropped and counted by reason in ``info['dropped_on_load']``
    (``unknown image id``, ``unknown category``, ``malformed``, ``nan``, ``empty``
    (zero or negative size), ``outside image``, ``bad mask`` (a ``segmentation`` that is
    not a COCO mask of the image's size)); ``info['dropped_boxes']`` is the total. Masks
    are kept as compressed RLE.
    """

    path = Path(path)
    if not path.is_file():
        raise GaussDetError("detection file not found", path)
    try:
        d = json.loads(path.read_text(encoding="utf-8-sig"))
        cats = sorted(d["categories"], key=lambda c: c["id"])
        prompts = [str(c["name"]) for c in cats]
        cat_index = {c["id"]: i for i, c in enumerate(cats)}
        images = [(im["id"], Path(str(im["file_name"])).stem, int(im.get("width", 0) or 0), int(im.get("height", 0) or 0))
                  for im in d["images"]]
        anns = d.get("annotations", [])
        if not isinstance(anns, list):
            raise TypeError("'annotations' is not a list")
        info = dict(d.get("info", {}) or {})
    except (json.JSONDecodeError, UnicodeDecodeError, KeyError, TypeError, ValueError, AttributeError) as e:
        raise GaussDetError(f"not a COCO-style detection file ({type(e).__name__}: {e})", path) from None
    if len(set(prompts)) != len(prompts):
        raise GaussDetError("two categories have the same name", path)
    by_id = {}
    det = Detections(prompts, {}, info)
    for iid, stem, w, h in images:
        by_id[iid] = stem
        det.images[stem] = ImageDetections.empty(w, h)
    rows: dict[str, list] = {k: [] for k in det.images}
    dropped: dict[str, int] = {}

    def drop(reason):
        dropped[reason] = dropped.get(reason, 0) + 1

    for a in anns:
        try:
            x, y, w, h = (float(v) for v in a["bbox"])
            score = float(a.get("score", np.nan))
        except (KeyError, TypeError, ValueError, AttributeError):
            drop("malformed")
            continue
        if a.get("image_id") not in by_id:
            drop("unknown image id")
            continue
        if a.get("category_id") not in cat_index:
            drop("unknown category")
            continue
        stem = by_id[a["image_id"]]
        im = det.images[stem]
        if not all(np.isfinite([x, y, w, h])):
            drop("nan")
        elif w <= 0 or h <= 0:
            drop("empty")
        elif im.width > 0 and im.height > 0 and (x >= im.width or y >= im.height or x + w <= 0 or y + h <= 0):
            drop("outside image")
        else:
            mask = None
            if a.get("segmentation") is not None:
                seg = a["segmentation"]
                size = seg.get("size") if isinstance(seg, dict) else None
                mh, mw = (im.height, im.width) if im.width > 0 and im.height > 0 else (size or (0, 0))
                try:
                    mask = compressed(seg, int(mh), int(mw))
                except (MaskError, TypeError, ValueError):
                    drop("bad mask")
                    continue
                if im.width <= 0 or im.height <= 0:  # the image size from its first mask
                    det.images[stem] = im = ImageDetections.empty(int(mw), int(mh))
            rows[stem].append((x, y, x + w, y + h, cat_index[a["category_id"]], score, mask))
    for stem, r in rows.items():
        if r:
            arr = np.asarray([q[:6] for q in r], np.float64)
            im = det.images[stem]
            masks = [q[6] for q in r]
            det.images[stem] = ImageDetections(arr[:, :4].astype(np.float32), arr[:, 4].astype(np.int64),
                                               arr[:, 5].astype(np.float32), im.width, im.height,
                                               None if all(m is None for m in masks) else masks)
    det.info["dropped_on_load"] = dropped
    det.info["dropped_boxes"] = sum(dropped.values())
    return det
