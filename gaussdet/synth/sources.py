"""Simulated 2D sources for the synthetic benchmark: measuring instruments, not models.

* :func:`simulated_detections`: an open-vocabulary detector made from the visible
  ground-truth masks, with box jitter, misses, false positives, class confusion,
  duplicates and scores; with ``masks=True`` a mask detector like SAM 3 (each detection
  an instance mask with eroded or spilled edges and leaks into a touching object, its
  box the mask's box; the same misses, confusions and false detections).
* :func:`simulated_referring`: a referring detector that boxes the right instance with
  probability ``p_correct``, else a same-category distractor, else nothing.
* :mod:`gaussdet.synth.errors`: with ``errors``, the detectors' misses, look-alike boxes
  and misread sentences persist across views, as a real model's do.
* :func:`simulated_masks`: SAM-like masks in the LangSplat ``_s.npy`` layout (levels
  default/s/m/l, global ids, -1 = none) with over- and under-segmentation.

They need a scene written by ``gaussdet synth`` (its ``gt/`` folder) and say so
otherwise. They work at any camera (generated or budgeted views included): the
ground-truth instance ids are rendered there, or read from ``gt/instance_masks/`` for the
scene's own cameras. Every file they write is marked ``simulated``.
"""

from __future__ import annotations

import functools
import json
import os
import zlib
from dataclasses import asdict, dataclass
from pathlib import Path

import cv2
import numpy as np
import torch
from PIL import Image
from tqdm import tqdm

from gaussdet.errors import GaussDetError
from gaussdet.io.cameras import Camera, read_inria_cameras
from gaussdet.io.detections import Detections, ImageDetections
from gaussdet.io.gaussians import read_ply
from gaussdet.io.rle import encode
from gaussdet.io.scene import find_ply
from gaussdet.render.view import render_label_map, scene_tensors
from gaussdet.synth import errors as E
from gaussdet.synth.errors import CorrelatedErrors
from gaussdet.synth.referring import referent
from gaussdet.synth.vocab import lookalikes
from gaussdet.utils.atomic import save_npy, write_json


@dataclass(frozen=True)
class DetectorNoise:
    jitter: float = 0.06  # std of each box edge, as a fraction of the box size
    miss_rate: float = 0.12
    false_positives: float = 0.4  # expected wrong boxes per image
    confusion: float = 0.06  # probability a true box gets another prompt
    duplicates: float = 0.05
    min_pixels: int = 40  # objects with fewer visible pixels are not detected


@dataclass(frozen=True)
class AbsentNoise:
    """How the simulated detectors answer a prompt about something the scene does not hold
    (a real detector still returns boxes: on look-alikes, and at random).

    Chosen, not calibrated to a model: a detector at its usual threshold answers an absent
    category with a false box in about a third of the images, and a VLM asked for "the purple
    mug" among red ones boxes a red one in a good share of the views."""

    category_boxes: float = 0.3  # expected false boxes per image for an absent category
    lookalike: float = 0.7  # of those, the share on an object of a look-alike category (else random)
    sentence: float = 0.4  # share of the views where an absent sentence gets a box on its most similar object


@dataclass(frozen=True)
class MaskDetectorNoise:
    """The instance masks of the simulated mask detector (beside :class:`DetectorNoise`)."""

    edge: float = 0.06  # std of the edge's shift (eroded < 0 < spilled), as a fraction of sqrt(mask area)
    spill: float = 0.08  # probability a mask also takes in a touching object (two instances merged)


@dataclass(frozen=True)
class MaskNoise:
    """The simulated SAM masks' errors (a scene's preset may record its own in gt/scene.json,
    ``mask_noise``).

    ``consistent`` False (the presets before #39): each view splits its objects' s-level
    masks along a random line and over- / under-segments at random, so the errors cancel
    over views and groups come out whole objects. True: as SAM does, the same object is cut
    into the same parts from every view (a plane fixed on the object, through its Gaussians),
    and ``over_segment`` / ``under_segment`` are the shares of objects split at m, or merged
    with their nearest neighbour at m, in every view that shows them."""

    over_segment: float = 0.1  # an object's m-level mask split in two (a view's chance, or a share of objects)
    under_segment: float = 0.1  # two neighbouring objects merged at the m level (the same)
    drop: float = 0.05  # a mask missing
    boundary: int = 1  # pixels of random erosion / dilation
    min_pixels: int = 30
    consistent: bool = False
    # metres: the table, floor and walls cut into cells this size at s and m, the same cells
    # from every view, as SAM breaks large surfaces into pieces (0: each surface whole at m)
    surface_cell: float = 0.0


def load_gt(scene_dir: str | os.PathLike) -> dict:
    scene_dir = Path(scene_dir)
    p = scene_dir / "gt" / "scene.json"
    if not p.is_file():
        raise GaussDetError("the simulated sources need a synthetic scene made by 'gaussdet synth' (no gt/scene.json)",
                            scene_dir)
    return _read_cached(p)


def _json_file(path: Path):
    return json.loads(path.read_text())


def _read_cached(path: Path, parse=_json_file):
    """``parse(path)``, redone only when the file changed: the detectors ask once per image."""
    st = path.stat()
    return _parsed_at(str(path.resolve()), st.st_mtime_ns, st.st_size, parse)


@functools.lru_cache(maxsize=8)
def _parsed_at(path: str, mtime_ns: int, size: int, parse):
    return parse(Path(path))


def recorded(cls, gt: dict, key: str, scene_dir: str | os.PathLike, over: dict | None = None):
    """``cls`` built from the parameters gt/scene.json records under ``key`` (then ``over``);
    a one-line error naming the file when they do not fit it."""
    try:
        return cls(**{**gt.get(key, {}), **(over or {})})
    except TypeError as e:
        raise GaussDetError(f"'{key}' does not fit {cls.__name__} ({e})", Path(scene_dir) / "gt" / "scene.json") \
            from None


def mask_inputs(scene_dir: str | os.PathLike) -> dict:
    """What :func:`simulated_masks` reads of gt/scene.json (its objects and ``mask_noise``),
    beside gt/gaussians.npz: a run's masks and groups are kept while only the detectors'
    noise changes."""
    gt = load_gt(scene_dir)
    return {"objects": gt["objects"], "mask_noise": gt.get("mask_noise", {})}


def instance_mask(scene_dir: Path, frame: str) -> np.ndarray:
    return np.asarray(Image.open(scene_dir / "gt" / "instance_masks" / f"{frame}.png")).astype(np.int64) - 1


def scene_cameras(scene_dir: str | os.PathLike) -> list[Camera]:
    """The synthetic scene's own cameras (none when its cameras.json was removed)."""
    p = Path(scene_dir) / "cameras.json"
    return list(_read_cached(p, read_inria_cameras)) if p.is_file() else []


def gt_instance_mask(scene_dir: str | os.PathLike, cam: Camera) -> np.ndarray:
    """[H, W] int64 visible object instance at ``cam`` (-1 = none): the written mask for
    one of the scene's own cameras, else rendered from the ground truth (any camera)."""
    scene_dir = Path(scene_dir)
    own = {c.name: c for c in scene_cameras(scene_dir)}.get(cam.name)
    png = scene_dir / "gt" / "instance_masks" / f"{cam.name}.png"
    if own is not None and png.is_file() and _same_camera(own, cam):
        return instance_mask(scene_dir, cam.name)
    return _rendered_mask(str(scene_dir.resolve()), cam.name, cam.width, cam.height,
                          np.ascontiguousarray(cam.viewmat, np.float64).tobytes(),
                          np.ascontiguousarray(cam.K, np.float64).tobytes()).astype(np.int64)


def _same_camera(a: Camera, b: Camera) -> bool:
    return (a.width, a.height) == (b.width, b.height) and np.allclose(a.viewmat, b.viewmat, atol=1e-6) \
        and np.allclose(a.K, b.K, atol=1e-6)


@functools.lru_cache(maxsize=256)  # the detectors ask once per image and prompt
def _rendered_mask(scene_dir: str, name: str, w: int, h: int, viewmat: bytes, K: bytes) -> np.ndarray:
    st, inst, n_obj = _gt_tensors(scene_dir)
    cam = Camera(name, np.frombuffer(viewmat).reshape(4, 4).copy(), np.frombuffer(K).reshape(3, 3).copy(), w, h)
    with torch.no_grad():
        lab, _ = render_label_map(st, cam, inst, max(n_obj, 1))
    return lab.numpy().astype(np.int16)


@functools.lru_cache(maxsize=2)
def _gt_tensors(scene_dir: str):
    d = Path(scene_dir)
    gt = load_gt(d)
    ids = np.load(d / "gt" / "gaussians.npz")["instance_ids"]
    g = read_ply(find_ply(d))
    if len(ids) != len(g):
        raise GaussDetError(f"gt/gaussians.npz has {len(ids)} Gaussians, the scene's PLY {len(g)}", d)
    return scene_tensors(g), torch.as_tensor(ids.astype(np.int64)), len(gt["objects"])


def _cameras(scene_dir: Path, cameras: list[Camera] | None, frames: list[str] | None) -> list[Camera]:
    cams = scene_cameras(scene_dir) if cameras is None else list(cameras)
    if frames is not None:
        keep = set(frames)
        cams = [c for c in cams if c.name in keep]
    return cams


def _bbox(mask: np.ndarray) -> np.ndarray | None:
    ys, xs = np.nonzero(mask)
    if len(xs) == 0:
        return None
    return np.array([xs.min(), ys.min(), xs.max() + 1, ys.max() + 1], np.float64)


def _jitter(rng, box, s, w, h):
    bw, bh = box[2] - box[0], box[3] - box[1]
    j = rng.normal(0, s, 4) * [bw, bh, bw, bh]
    b = box + j
    b[[0, 2]] = np.clip(np.sort(b[[0, 2]]), 0, w)
    b[[1, 3]] = np.clip(np.sort(b[[1, 3]]), 0, h)
    return b


def simulated_detections(scene_dir: str | os.PathLike, prompts: list[str], noise: DetectorNoise = DetectorNoise(),
                         seed: int = 0, frames: list[str] | None = None, cameras: list[Camera] | None = None,
                         masks: MaskDetectorNoise | None = None, errors: CorrelatedErrors | None = None) -> Detections:
    """Boxes for ``prompts`` (object categories) in every view (``cameras``, default the
    scene's own; ``frames``: only these names), from the ground truth. ``masks``: also an
    instance mask per detection, with this noise (the box is then the mask's box); the
    detections themselves (misses, confusions, false ones, scores) are the box detector's.
    ``errors``: misses, confusions and look-alike boxes that persist across views
    (:mod:`gaussdet.synth.errors`); None draws each afresh in every view."""
    scene_dir = Path(scene_dir)
    gt = load_gt(scene_dir)
    objs = gt["objects"]
    det = Detections(list(prompts), {}, {"detector": "simulated", "simulated": True, "noise": asdict(noise), "seed": seed})
    if masks is not None:
        det.info.update(detector="simulated-masks", mask_noise=asdict(masks))
    if errors is not None:
        det.info["errors"] = asdict(errors)
    pidx = {p: i for i, p in enumerate(prompts)}
    for cam in _cameras(scene_dir, cameras, frames):
        name = cam.name
        rng = np.random.default_rng([seed, zlib.crc32(name.encode()), zlib.crc32("\x1f".join(prompts).encode())])
        w, h = cam.width, cam.height
        m = gt_instance_mask(scene_dir, cam)
        rows = []
        boxes_here, shown = [], []  # every visible object's box and instance
        for o in objs:
            vis = m == o["instance"]
            px = int(vis.sum())
            if px < noise.min_pixels:
                continue
            box = _bbox(vis)
            boxes_here.append(box)
            shown.append(o["instance"])
            if errors is not None:
                rows += _lookalike_rows(errors, seed, cam, o, box, prompts, w, h, rng, noise.jitter)
                if o["category"] not in pidx or _missed(errors, noise, seed, cam, o, px):
                    continue
                lab = _confused(errors, noise, seed, cam, o, prompts, pidx[o["category"]])
            else:
                if o["category"] not in pidx or rng.random() < noise.miss_rate:
                    continue
                lab = pidx[o["category"]]
                if len(prompts) > 1 and rng.random() < noise.confusion:
                    lab = int(rng.choice([i for i in range(len(prompts)) if i != lab]))
            rows.append((_jitter(rng, box, noise.jitter, w, h), lab, rng.uniform(0.45, 0.98), o["instance"], 1.0))
            if rng.random() < noise.duplicates:
                rows.append((_jitter(rng, box, noise.jitter * 2.5, w, h), lab, rng.uniform(0.2, 0.6), o["instance"],
                             2.5))
        for _ in range(rng.poisson(noise.false_positives)):
            thing = None
            if boxes_here and rng.random() < 0.6:  # a wrong label on some real thing
                k = int(rng.integers(len(boxes_here)))
                box, thing = _jitter(rng, boxes_here[k], noise.jitter * 2, w, h), shown[k]
            else:  # a box on the background
                box = _random_box(rng, w, h)
            rows.append((box, int(rng.integers(len(prompts))), rng.uniform(0.1, 0.5), thing, 2.0))
        mask_list = None
        if masks is not None:  # a stream of its own: the detections above are the box detector's
            mrng = np.random.default_rng([seed, zlib.crc32(name.encode()), zlib.crc32("\x1f".join(prompts).encode()), 1])
            made = [_noisy_mask(mrng, m, thing, box, masks, scale) for box, _, _, thing, scale in rows]
            rows = [(_bbox(mk) if mk.any() else r[0], *r[1:]) for r, mk in zip(rows, made)]
            keep = [_sized(r[0]) for r in rows]
            mask_list = [encode(mk) for mk, k in zip(made, keep) if k]
            rows = [r for r, k in zip(rows, keep) if k]
        else:
            rows = [r for r in rows if _sized(r[0])]
        det.images[name] = _detections(rows, w, h, mask_list)
    return det


def _missed(errors: CorrelatedErrors, noise: DetectorNoise, seed: int, cam: Camera, o: dict, pixels: int) -> bool:
    """A miss that persists: the same object, small or hidden, from similar viewpoints."""
    x = E.miss_logit(errors, noise.miss_rate, seed, cam, o, pixels)
    return E.happens(errors, x, seed, cam.name, "miss", o["instance"])


def _confused(errors: CorrelatedErrors, noise: DetectorNoise, seed: int, cam: Camera, o: dict, prompts: list[str],
              lab: int) -> int:
    """The label of ``o``'s box when several prompts are asked at once: sometimes, for the
    same objects from similar viewpoints, the look-alike category this object passes for."""
    if len(prompts) < 2:
        return lab
    alike = [i for i, p in enumerate(prompts) if p in lookalikes(o["category"])]
    x = E.logit(noise.confusion) + errors.lookalike_spread * E.persistent(seed, "confuse", o["instance"])
    x += E.view_term(errors, seed, ("confuse", o["instance"]), E.direction(cam, o["position"]))
    if not E.happens(errors, x, seed, cam.name, "confuse", o["instance"]):
        return lab
    pool = alike or [i for i in range(len(prompts)) if i != lab]
    return pool[int(E.persistent_share(seed, "confuser", o["instance"]) * len(pool))]


def _lookalike_rows(errors: CorrelatedErrors, seed: int, cam: Camera, o: dict, box, prompts: list[str], w: int,
                    h: int, rng, jitter: float) -> list:
    """Boxes on ``o`` for the prompts of categories it looks like (an orange for "apple"):
    the same objects, from similar viewpoints, for the same prompts."""
    rows = []
    for i, p in enumerate(prompts):
        if p != o["category"] and o["category"] in lookalikes(p):
            x = E.lookalike_logit(errors, seed, cam, o, p)
            if E.happens(errors, x, seed, cam.name, "lookalike", o["instance"], p):
                rows.append((_jitter(rng, box, jitter * 1.5, w, h), i, rng.uniform(0.25, 0.7), o["instance"], 1.5))
    return rows


def _random_box(rng, w: int, h: int) -> np.ndarray:
    """A false box at a random place, 5-30% of the image on each side."""
    bw, bh = rng.uniform(0.05, 0.3) * w, rng.uniform(0.05, 0.3) * h
    x, y = rng.uniform(0, w - bw), rng.uniform(0, h - bh)
    return np.array([x, y, x + bw, y + bh])


def _sized(box) -> bool:
    """A box at least a pixel wide and high (a detector reports no smaller one)."""
    return box[2] - box[0] >= 1 and box[3] - box[1] >= 1


def _detections(rows, w: int, h: int, masks: list | None = None) -> ImageDetections:
    """One image's detections from rows of (box, label, score, ...)."""
    return ImageDetections(np.array([r[0] for r in rows], np.float32).reshape(-1, 4),
                           np.array([r[1] for r in rows], np.int64), np.array([r[2] for r in rows], np.float32), w, h,
                           masks)


def _noisy_mask(rng, inst: np.ndarray, thing: int | None, box: np.ndarray, noise: MaskDetectorNoise,
                scale: float) -> np.ndarray:
    """A detector's mask of instance ``thing`` (visible pixels of ``inst``), or, for a
    detection on the background, an ellipse in its box; the edge shifted by a signed
    offset (``scale`` x the edge noise, for duplicates and false detections), sometimes
    with a touching object taken in."""
    h, w = inst.shape
    if thing is None:
        yy, xx = np.mgrid[:h, :w]
        cx, cy = (box[0] + box[2]) / 2, (box[1] + box[3]) / 2
        rx, ry = max((box[2] - box[0]) / 2, 1), max((box[3] - box[1]) / 2, 1)
        return ((xx + 0.5 - cx) / rx) ** 2 + ((yy + 0.5 - cy) / ry) ** 2 <= 1
    vis = inst == thing
    if rng.random() < noise.spill:
        ring = cv2.dilate(vis.astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool) & ~vis
        near = [int(i) for i in np.unique(inst[ring]) if i >= 0 and i != thing]
        if near:
            vis = vis | (inst == near[int(rng.integers(len(near)))])
    r = int(round(rng.normal(0, noise.edge * scale) * np.sqrt(vis.sum())))
    if r:
        k = np.ones((2 * abs(r) + 1, 2 * abs(r) + 1), np.uint8)
        op = cv2.dilate if r > 0 else cv2.erode
        shifted = op(vis.astype(np.uint8), k).astype(bool)
        vis = shifted if shifted.any() else vis  # an erosion that empties a small mask keeps the mask
    return vis


def simulated_absent(scene_dir: str | os.PathLike, prompts: list[str], similar: dict[str, list[int]],
                     kinds: dict[str, str], noise: AbsentNoise = AbsentNoise(), jitter: float = 0.05, seed: int = 0,
                     cameras: list[Camera] | None = None, errors: CorrelatedErrors | None = None) -> Detections:
    """Boxes for prompts about nothing in the scene (``kinds[p]``: ``category`` or
    ``sentence``), on their ``similar[p]`` objects or at random (see :class:`AbsentNoise`).
    ``errors``: the same look-alike objects draw an absent category's boxes from similar
    viewpoints, and an absent sentence is read as its similar object for good or not at all
    (:mod:`gaussdet.synth.errors`); None draws each view afresh."""
    scene_dir = Path(scene_dir)
    info = {"detector": "simulated-absent", "simulated": True, "noise": asdict(noise), "seed": seed}
    if errors is not None:
        info["errors"] = asdict(errors)
    det = Detections(list(prompts), {}, info)
    objs = {o["instance"]: o for o in load_gt(scene_dir)["objects"]}
    for cam in _cameras(scene_dir, cameras, None):
        m = gt_instance_mask(scene_dir, cam)
        ids, counts = np.unique(m[m >= 0], return_counts=True)
        visible = {i: c for i, c in zip(ids.tolist(), counts.tolist()) if c >= 40}
        w, h = cam.width, cam.height
        rows = []
        for pi, p in enumerate(prompts):
            rng = np.random.default_rng([seed, zlib.crc32(cam.name.encode()), zlib.crc32(p.encode()), 2])
            near = [i for i in similar.get(p, []) if i in visible]
            if kinds.get(p) == "sentence":  # the most similar object: the most visible one
                pick = max(near, key=visible.get) if near else None
                if pick is not None and (rng.random() < noise.sentence if errors is None else
                                         _absent_sentence_read(errors, noise, seed, cam, p, objs[pick])):
                    rows.append((_jitter(rng, _bbox(m == pick), jitter, w, h), pi, rng.uniform(0.3, 0.8)))
                continue
            boxes = (_absent_boxes(rng, m, near, noise, jitter) if errors is None else
                     _absent_boxes_correlated(rng, m, cam, p, near, objs, noise, jitter, seed, errors))
            rows += [(box, pi, rng.uniform(0.1, 0.45)) for box in boxes]
        rows = [r for r in rows if _sized(r[0])]
        det.images[cam.name] = _detections(rows, w, h)
    return det


def _absent_boxes(rng, m: np.ndarray, near: list[int], noise: AbsentNoise, jitter: float):
    """An absent category's false boxes in one view, each drawn afresh: on look-alikes or at
    random (a generator: its draws interleave with the scores', as they always have)."""
    h, w = m.shape
    for _ in range(rng.poisson(noise.category_boxes)):
        if near and rng.random() < noise.lookalike:
            yield _jitter(rng, _bbox(m == near[int(rng.integers(len(near)))]), jitter * 2, w, h)
        else:
            yield _random_box(rng, w, h)


def _absent_boxes_correlated(rng, m: np.ndarray, cam: Camera, p: str, near: list[int], objs: dict,
                             noise: AbsentNoise, jitter: float, seed: int, errors: CorrelatedErrors) -> list:
    """An absent category's false boxes in one view: on the look-alikes it draws to for good
    (a share ``errors.hallucinating`` of them), from similar viewpoints; and at random."""
    h, w = m.shape
    out = []
    for i in near:
        if E.persistent_share(seed, "hallucinating", p, i) < errors.hallucinating:
            if E.happens(errors, E.lookalike_logit(errors, seed, cam, objs[i], p), seed, cam.name, "hallucinate", p, i):
                out.append(_jitter(rng, _bbox(m == i), jitter * 2, w, h))
    out += [_random_box(rng, w, h) for _ in range(rng.poisson(noise.category_boxes * (1 - noise.lookalike)))]
    return out


def _absent_sentence_read(errors: CorrelatedErrors, noise: AbsentNoise, seed: int, cam: Camera, p: str,
                          pick: dict) -> bool:
    """Whether an absent sentence is read as its most similar object ``pick`` in this view:
    for good or hardly at all per sentence, alike from similar viewpoints."""
    x = E.logit(noise.sentence) + errors.lookalike_spread * E.persistent(seed, "absent", p)
    x += E.view_term(errors, seed, ("absent", p), E.direction(cam, pick["position"]))
    return E.happens(errors, x, seed, cam.name, "absent", p)


def simulated_multi(scene_dir: str | os.PathLike, sentences: list[str], targets: dict[str, list[int]],
                    p_correct: float = 0.8, jitter: float = 0.05, seed: int = 0,
                    cameras: list[Camera] | None = None) -> Detections:
    """A referring detector asked for several objects ("all the mugs"): a box on each
    visible target with probability ``p_correct``, drawn per view and target."""
    scene_dir = Path(scene_dir)
    det = Detections(list(sentences), {}, {"detector": "simulated-referring", "simulated": True,
                                           "p_correct": p_correct, "seed": seed})
    for cam in _cameras(scene_dir, cameras, None):
        m = gt_instance_mask(scene_dir, cam)
        rows = []
        for si, s in enumerate(sentences):
            rng = np.random.default_rng([seed, zlib.crc32(cam.name.encode()), zlib.crc32(s.encode()), 3])
            for t in targets.get(s, []):
                if (m == t).sum() >= 40 and rng.random() < p_correct:
                    box = _jitter(rng, _bbox(m == t), jitter, cam.width, cam.height)
                    if _sized(box):
                        rows.append((box, si, rng.uniform(0.5, 0.95)))
        det.images[cam.name] = _detections(rows, cam.width, cam.height)
    return det


def simulated_referring(scene_dir: str | os.PathLike, sentences: list[str], p_correct: float = 0.8,
                        p_distractor: float = 0.5, jitter: float = 0.05, seed: int = 0,
                        frames: list[str] | None = None, cameras: list[Camera] | None = None,
                        errors: CorrelatedErrors | None = None) -> Detections:
    """A referring detector: each sentence is a prompt; one box (or none) per view
    (``cameras``, default the scene's own). ``errors``: a share of the sentences is misread
    for good (:func:`_misread`), the rest err as without."""

    scene_dir = Path(scene_dir)
    gt = load_gt(scene_dir)
    known = {}
    for e in gt["referring"]:
        known.setdefault(e["sentence"], e)
    unknown = [s for s in sentences if s not in known]
    if unknown:
        raise GaussDetError(f"the simulated referring detector only knows this scene's generated expressions; "
                            f"unknown: '{unknown[0]}'", scene_dir / "gt" / "scene.json")
    objs = gt["objects"]
    det = Detections(list(sentences), {}, {"detector": "simulated-referring", "simulated": True,
                                           "p_correct": p_correct, "p_distractor": p_distractor, "seed": seed,
                                           **({"errors": asdict(errors)} if errors is not None else {})})
    for cam in _cameras(scene_dir, cameras, frames):
        m = gt_instance_mask(scene_dir, cam)
        ids, counts = np.unique(m[m >= 0], return_counts=True)
        visible = dict(zip(ids.tolist(), counts.tolist()))
        rows = []
        for si, s in enumerate(sentences):
            rng = np.random.default_rng([seed, zlib.crc32(cam.name.encode()), zlib.crc32(s.encode())])
            e = known[s]
            target = referent(e, objs, visible, cam)
            r = rng.random()
            pick = None
            wrong = _misread(errors, seed, e, objs, visible, cam, target) if errors is not None else None
            if wrong is not None and E.happens(errors, E.logit(errors.misread_views), seed, cam.name, "misread", s):
                pick = wrong
            elif target is not None and visible.get(target, 0) >= 40 and r < p_correct:
                pick = target
            elif rng.random() < p_distractor:
                same = [o["instance"] for o in objs if o["category"] == e["category"] and o["instance"] != target
                        and visible.get(o["instance"], 0) >= 40]
                others = [i for i in visible if visible[i] >= 40 and i != target]
                pool = same or others
                pick = int(rng.choice(pool)) if pool else None
            if pick is None:
                continue
            box = _jitter(rng, _bbox(m == pick), jitter, cam.width, cam.height)
            if _sized(box):
                rows.append((box, si, rng.uniform(0.5, 0.95)))
        det.images[cam.name] = _detections(rows, cam.width, cam.height)
    return det


def _misread(errors: CorrelatedErrors, seed: int, e: dict, objs: list[dict], visible: dict, cam: Camera,
             target: int | None) -> int | None:
    """The object a misread sentence names in this view, or None (read right, or its stand-in
    not visible). A share ``errors.misread`` of the sentences is misread for good: a
    viewpoint sentence as its mirror ("the leftmost" read as the rightmost), any other as one
    fixed distractor, a same-category object where there is one, else the nearest object of
    a look-alike category, else the nearest object."""
    s = e["sentence"]
    if E.persistent_share(seed, "misread", s) >= errors.misread:
        return None
    if e["kind"].startswith("viewpoint"):
        mirror = dict(e, kind="viewpoint-right" if e["kind"].endswith("left") else "viewpoint-left")
        pick = referent(mirror, objs, visible, cam)
        return pick if pick is not None and pick != target else None
    me = objs[e["instance"]]
    pos = np.asarray(me["position"])
    order = sorted((o for o in objs if o["instance"] != e["instance"]),
                   key=lambda o: float(np.linalg.norm(np.asarray(o["position"]) - pos)))
    same = [o for o in order if o["category"] == me["category"]]
    alike = [o for o in order if o["category"] in lookalikes(me["category"])]
    pool = same or alike[:3] or order[:3]
    if not pool:
        return None
    pick = pool[int(E.persistent_share(seed, "distractor", s) * len(pool))]["instance"]
    return pick if visible.get(pick, 0) >= 40 else None


def simulated_masks(scene_dir: str | os.PathLike, out_dir: str | os.PathLike, noise: MaskNoise | None = None,
                    seed: int = 0, progress: bool = True, frames: list[str] | None = None,
                    cameras: list[Camera] | None = None) -> Path:
    """Write ``<frame>_s.npy`` SAM-like masks for every view (``cameras``, default the
    scene's own; ``frames``: only these names; see the module docstring).

    Levels: s = object parts (each object split in two: across its centroid in each view,
    or along its fixed plane with ``noise.consistent``) and structure pieces; m = objects
    and structures; l = stacks merged (an apple with its book) and structures; default = m.
    ``noise``: default the scene's recorded ``mask_noise``, else :class:`MaskNoise`'s
    defaults. Resumable: existing files are kept.
    """
    scene_dir, out_dir = Path(scene_dir), Path(out_dir)
    gt = load_gt(scene_dir)
    if noise is None:
        noise = recorded(MaskNoise, gt, "mask_noise", scene_dir)
    objs = gt["objects"]
    n_obj = len(objs)
    g = np.load(scene_dir / "gt" / "gaussians.npz")
    # One label per object and per structure piece (table, floor, each of 4 walls).
    g_model = read_ply(find_ply(scene_dir))
    struct = g["structure_ids"]
    wall_piece = np.where(struct == 2, _wall_index(g_model.means), 0)
    piece = np.where(g["instance_ids"] >= 0, g["instance_ids"],
                     np.where(struct == 0, n_obj, np.where(struct == 1, n_obj + 1, n_obj + 2 + wall_piece)))
    n_labels = n_obj + 6
    if noise.consistent:  # each object's second part renders as a label of its own: n_obj + 6 + instance
        piece = np.where(_object_parts(g_model.means, g["instance_ids"], seed) == 1, n_labels + piece, piece)
        over = {o["instance"] for o in objs if E.persistent_share(seed, "over-segment", o["instance"]) < noise.over_segment}
        merged = _merged_pairs(objs, seed, noise.under_segment)
        n_labels += n_obj
    first_cell = n_labels
    if noise.surface_cell > 0:  # each cell renders as a label of its own: first_cell + cell
        cell = _surface_cells(g_model.means, struct, wall_piece, noise.surface_cell, seed)
        owner = np.zeros(cell.max() + 1, np.int64)
        owner[cell[cell >= 0]] = piece[cell >= 0]  # the surface each cell is part of
        piece = np.where(cell >= 0, first_cell + cell, piece)
        n_labels += len(owner)
    st = scene_tensors(g_model)
    labels_t = torch.as_tensor(piece)
    stack_of = {o["instance"]: (o["support"] if o["support"] is not None else o["instance"]) for o in objs}
    own = {c.name: i for i, c in enumerate(scene_cameras(scene_dir))}
    out_dir.mkdir(parents=True, exist_ok=True)
    write_json(out_dir / "simulated.json", {"source": "simulated SAM-like masks (gaussdet)", "simulated": True,
                                            "noise": asdict(noise), "seed": seed})
    for cam in tqdm(_cameras(scene_dir, cameras, frames), desc="simulated masks", unit="view", disable=not progress):
        path = out_dir / f"{cam.name}_s.npy"
        if path.is_file():
            continue
        # the view's index among the scene's own cameras (a subset's masks are the same), else its name
        rng = np.random.default_rng([seed, own[cam.name] if cam.name in own else 1_000_000 + zlib.crc32(cam.name.encode())])
        lab, _ = render_label_map(st, cam, labels_t, n_labels)
        lab = lab.numpy()
        cells = None
        if noise.surface_cell > 0:
            cells = np.where(lab >= first_cell, lab - first_cell, -1)
            lab = np.where(cells >= 0, owner[np.maximum(cells, 0)], lab)
        if noise.consistent:
            second = lab >= n_obj + 6  # the pixels of objects' second parts
            lab = np.where(second, lab - n_obj - 6, lab)
        m_masks, s_masks, l_masks = [], [], []
        m_of = {}  # consistent: instance -> its index in m_masks (the merged pairs below)
        for k in np.unique(lab[lab >= 0]):
            mk = lab == k
            if mk.sum() < noise.min_pixels:
                continue
            if k < n_obj:
                if rng.random() < noise.drop:
                    continue
                mk = _boundary_noise(rng, mk, noise.boundary)
                if noise.consistent:
                    parts = [p for p in (mk & ~second, mk & second) if p.sum() >= noise.min_pixels]
                    parts = parts if len(parts) == 2 else [mk]
                    s_masks += parts
                    if k in over and len(parts) == 2:
                        m_masks += parts
                    else:
                        m_of[int(k)] = len(m_masks)
                        m_masks.append(mk)
                    continue
                parts = _split(mk, rng)
                s_masks += parts
                m_masks += parts if rng.random() < noise.over_segment else [mk]
            elif cells is not None:  # the surface's cells at s and m; whole at l (below)
                for c in np.unique(cells[mk]):
                    cm = mk & (cells == c)
                    if c >= 0 and cm.sum() >= noise.min_pixels:
                        m_masks.append(cm)
                        s_masks.append(cm)
            else:
                m_masks.append(mk)
                s_masks += _split(mk, rng) if k == n_obj + 1 else [mk]  # floor pieces at s
        # l level: stacks merged
        for root in sorted(set(stack_of.values())):
            mk = np.isin(lab, [i for i, r in stack_of.items() if r == root])
            if mk.sum() >= noise.min_pixels:
                l_masks.append(mk)
        l_masks += [lab == k for k in range(n_obj, n_obj + 6) if (lab == k).sum() >= noise.min_pixels]
        if noise.consistent:  # the same pairs merged in every view that shows both
            gone = set()
            for a, b in merged:
                if a in m_of and b in m_of and m_of[a] not in gone and m_of[b] not in gone:
                    m_masks[m_of[a]] = m_masks[m_of[a]] | m_masks[m_of[b]]
                    gone.add(m_of[b])
            m_masks = [mk for i, mk in enumerate(m_masks) if i not in gone]
        # under-segmentation: merge a random object mask with its nearest neighbour at m
        elif rng.random() < noise.under_segment and len(m_masks) > 2:
            i = int(rng.integers(len(m_masks)))
            ci_ = np.argwhere(m_masks[i]).mean(0)
            dist = [np.inf if j == i else np.linalg.norm(np.argwhere(mm).mean(0) - ci_) for j, mm in enumerate(m_masks)]
            j = int(np.argmin(dist))
            m_masks[i] = m_masks[i] | m_masks[j]
            m_masks.pop(j)
        layers = [m_masks, s_masks, m_masks, l_masks]  # default, s, m, l
        seg = np.full((4, cam.height, cam.width), -1.0, np.float32)
        offset = 0
        for li, masks in enumerate(layers):
            for i, mk in enumerate(sorted(masks, key=lambda a: -a.sum())):  # larger first, smaller on top
                seg[li][mk] = offset + i
            offset += len(masks)
        save_npy(path, seg)
    return out_dir


def _object_parts(means: np.ndarray, instance_ids: np.ndarray, seed: int) -> np.ndarray:
    """[N] 0 / 1: which of its object's two parts each Gaussian is in (0 for the rest).

    A plane fixed on each object, as SAM cuts the same object into the same parts from every
    view: through a point a little off the centroid of its Gaussians, its normal mostly up
    (a top and a bottom part, as a head and a body) or sideways, drawn from the seed and the
    instance."""
    part = np.zeros(len(means), np.int64)
    for inst in np.unique(instance_ids[instance_ids >= 0]):
        sel = instance_ids == inst
        p = means[sel]
        n = np.array([E.persistent(seed, "part-plane", int(inst), a) for a in range(3)]) * [0.6, 0.6, 1.0]
        n /= max(float(np.linalg.norm(n)), 1e-9)
        d = (p - p.mean(0)) @ n
        part[sel] = d > 0.3 * d.std() * E.persistent(seed, "part-offset", int(inst))
    return part


def _surface_cells(means: np.ndarray, struct: np.ndarray, wall: np.ndarray, size: float, seed: int) -> np.ndarray:
    """[N] the cell of each structure Gaussian (-1 for objects): a grid of ``size`` metres on
    each surface (x, y on the table and the floor; along the wall and up on a wall), its
    origin shifted by the seed, cells numbered 0.. in order."""
    off = np.array([E.persistent_share(seed, "surface-cell", a) for a in range(3)]) * size
    x, y, z = ((means - off) / size).T
    along = np.where(np.isin(wall, (0, 1)), y, x)  # walls 0 / 1 face x, 2 / 3 face y
    u = np.where(struct == 2, along, x)
    v = np.where(struct == 2, z, y)
    key = np.stack([struct, wall * (struct == 2), np.floor(u), np.floor(v)], 1).astype(np.int64)
    cell = np.full(len(means), -1, np.int64)
    on = struct >= 0
    if on.any():
        cell[on] = np.unique(key[on], axis=0, return_inverse=True)[1].ravel()
    return cell


def _merged_pairs(objs: list[dict], seed: int, share: float) -> list[tuple[int, int]]:
    """(object, its nearest object) pairs that SAM merges at m from every view: a share
    ``share`` of the objects, drawn from the seed; each object in one pair at most."""
    pos = np.array([o["position"] for o in objs], np.float64).reshape(-1, 3)
    ids = [o["instance"] for o in objs]
    pairs, used = [], set()
    for a, i in enumerate(ids):
        if i in used or E.persistent_share(seed, "under-segment", i) >= share:
            continue
        d = np.linalg.norm(pos - pos[a], axis=1)
        d[[b for b, j in enumerate(ids) if j in used or j == i]] = np.inf
        b = int(np.argmin(d)) if len(d) else 0
        if len(d) and np.isfinite(d[b]):
            pairs.append((i, ids[b]))
            used |= {i, ids[b]}
    return pairs


def _wall_index(means: np.ndarray) -> np.ndarray:
    ax = np.abs(means[:, 0]) > np.abs(means[:, 1])
    return np.where(ax, np.where(means[:, 0] > 0, 0, 1), np.where(means[:, 1] > 0, 2, 3))


def _boundary_noise(rng, mask, px):
    if px <= 0:
        return mask
    k = np.ones((2 * px + 1, 2 * px + 1), np.uint8)
    op = cv2.dilate if rng.random() < 0.5 else cv2.erode
    out = op(mask.astype(np.uint8), k).astype(bool)
    return out if out.sum() > 10 else mask


def _split(mask, rng) -> list[np.ndarray]:
    ys, xs = np.nonzero(mask)
    if len(xs) < 80:
        return [mask]
    a = rng.uniform(0, np.pi)
    d = (xs - xs.mean()) * np.cos(a) + (ys - ys.mean()) * np.sin(a)
    p1 = np.zeros_like(mask)
    p1[ys[d < 0], xs[d < 0]] = True
    return [p1, mask & ~p1]
