"""Write a :class:`SynthScene` exactly like a trained scene, plus its ground truth.

Layout of ``OUT``::

    cameras.json                               INRIA cameras
    point_cloud/iteration_30000/point_cloud.ply INRIA PLY
    images/frame_00001.png ...                 rendered views (the "photos")
    gt/scene.json                              objects, classes, eval frames, referring expressions,
                                               zero- and multi-target queries (synth/generalized.py)
    gt/gaussians.npz                           instance_ids, class_ids, structure_ids per Gaussian
    gt/instance_masks/frame_00001.png          uint16: visible object instance + 1, 0 = none
    gt/lerf_ovs/frame_00005.json ...           LeRF-OVS label files (polygons) for eval frames
    gt/ref_lerf/json/frame_00005.json          Ref-LeRF annotations (category, segmentation, sentence)
    gt/ref_lerf/gt_mask/<category>_<frame>.png binary masks
    gt/scannet/synth_vh_clean_2.labels.ply     ScanNet-style per-point labels (1..C, 0 = unlabelled)
    gt/scannet/classes.txt                     class names in label order
"""

from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np
import torch
from plyfile import PlyData, PlyElement
from tqdm import tqdm

from gaussdet.io.cameras import write_inria_cameras
from gaussdet.io.gaussians import write_ply
from gaussdet.render.view import render_label_map, render_view, scene_tensors, to_uint8
from gaussdet.synth.generalized import generalized_queries
from gaussdet.synth.referring import referring_expressions
from gaussdet.synth.scene import SynthScene
from gaussdet.utils.atomic import atomic_path, save_npz, save_png, write_json, write_text

MIN_LABEL_PIXELS = 30


def write_scene(scene: SynthScene, out: str | os.PathLike, eval_every: int = 4, progress: bool = True) -> Path:
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    write_ply(out / "point_cloud" / "iteration_30000" / "point_cloud.ply", scene.gaussians)
    write_inria_cameras(out / "cameras.json", scene.cameras)
    st = scene_tensors(scene.gaussians)
    inst = torch.as_tensor(scene.instance_ids)
    n_obj = len(scene.objects)
    eval_frames = [c.name for c in scene.cameras[eval_every // 2 :: eval_every]]
    masks: dict[str, np.ndarray] = {}
    for cam in tqdm(scene.cameras, desc="synth: rendering views", disable=not progress, unit="view"):
        img = render_view(st, cam, background=(0.0, 0.0, 0.0))
        save_png(out / "images" / f"{cam.name}.png", to_uint8(img.colors))
        lab, _ = render_label_map(st, cam, inst, max(n_obj, 1))
        m = lab.numpy().astype(np.int32)
        masks[cam.name] = m
        save_png(out / "gt" / "instance_masks" / f"{cam.name}.png", (m + 1).astype(np.uint16))
    exprs = referring_expressions(scene, masks, eval_frames)
    _write_lerf_labels(scene, masks, eval_frames, out / "gt" / "lerf_ovs")
    _write_ref_lerf(scene, masks, exprs, out / "gt" / "ref_lerf")
    _write_scannet(scene, out / "gt" / "scannet")
    save_npz(out / "gt" / "gaussians.npz", instance_ids=scene.instance_ids, class_ids=scene.class_ids,
             structure_ids=scene.structure_ids)
    objects = [
        {"instance": o.instance, "category": o.category, "color": o.color, "size": o.size,
         "position": [round(float(x), 5) for x in o.position], "support": o.support,
         "radius": round(float(o.radius), 5), "height": round(float(o.height), 5)}
        for o in scene.objects
    ]
    write_json(out / "gt" / "scene.json", {
        "synthetic": True,
        "preset": scene.preset,
        "detector_noise": scene.meta.get("detector_noise", {}),  # the simulated sources' noise beyond their defaults
        "referring_noise": scene.meta.get("referring_noise", {}),
        **({"mask_noise": scene.meta["mask_noise"]} if scene.meta.get("mask_noise") else {}),  # the simulated SAM's
        **({"errors": scene.meta["errors"]} if scene.meta.get("errors") else {}),  # errors that persist across views
        "seed": scene.seed,
        "classes": scene.classes,
        "object_categories": scene.object_categories,
        "eval_frames": eval_frames,
        "objects": objects,
        "referring": exprs,
        "generalized": generalized_queries(objects, scene.seed),  # zero- and multi-target queries
    })
    return out


def _components(mask: np.ndarray) -> list[np.ndarray]:
    """Outer polygons (float [x, y] lists) of the connected parts of a binary mask."""

    contours, _ = cv2.findContours(mask.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    return [c[:, 0, :].astype(np.float64) for c in contours if cv2.contourArea(c) >= 4 and len(c) >= 3]


def _write_lerf_labels(scene: SynthScene, masks, frames, folder: Path) -> None:
    """LeRF-OVS label files: one polygon per connected part; same-category objects separate."""
    for f in frames:
        m = masks[f]
        h, w = m.shape
        objs = []
        for o in scene.objects:
            bm = m == o.instance
            if bm.sum() < MIN_LABEL_PIXELS:
                continue
            for poly in _components(bm):
                x1, y1 = poly.min(0)
                x2, y2 = poly.max(0)
                area = 0.5 * abs(np.dot(poly[:, 0], np.roll(poly[:, 1], 1)) - np.dot(poly[:, 1], np.roll(poly[:, 0], 1)))
                objs.append({"category": o.category, "group": o.instance, "segmentation": poly.tolist(),
                             "area": float(area), "layer": 0.0, "bbox": [float(x1), float(y1), float(x2), float(y2)],
                             "iscrowd": 0, "note": f"synthetic instance {o.instance} ({o.color} {o.size})"})
        write_json(folder / f"{f}.json", {"info": {"name": f"{f}.png", "width": w, "height": h, "depth": 3,
                                                   "note": "synthetic (gaussdet synth)"}, "objects": objs})


def ref_category(o) -> str:
    """A per-object key usable as a Ref-LeRF category: unique, no '_' (the mask-file prefix)."""
    return f"{o.category.replace(' ', '-').replace('_', '-')}-{o.instance}"


def _write_ref_lerf(scene: SynthScene, masks, exprs, folder: Path) -> None:
    by_frame: dict[str, list] = {}
    for e in exprs:
        by_frame.setdefault(e["frame"], []).append(e)
    for f, items in by_frame.items():
        objs = {}
        for e in items:
            o = scene.objects[e["instance"]]
            key = ref_category(o)
            if key not in objs:
                mask_name = f"{key}_{f}.png"
                save_png(folder / "gt_mask" / mask_name, ((masks[f] == o.instance) * 255).astype(np.uint8))
                objs[key] = {"category": key, "class": o.category, "segmentation": mask_name, "sentence": []}
            objs[key]["sentence"].append(e["sentence"])
        write_json(folder / "json" / f"{f}.json", {"object": list(objs.values())})


def _write_scannet(scene: SynthScene, folder: Path) -> None:
    g = scene.gaussians
    arr = np.empty(len(g), dtype=[("x", "f4"), ("y", "f4"), ("z", "f4"), ("label", "u2")])
    arr["x"], arr["y"], arr["z"] = g.means.T
    arr["label"] = scene.class_ids + 1  # 0 is reserved for unlabelled, as in ScanNet
    with atomic_path(folder / "synth_vh_clean_2.labels.ply") as tmp:
        PlyData([PlyElement.describe(arr, "vertex")]).write(str(tmp))
    write_text(folder / "classes.txt", "\n".join(scene.classes) + "\n")
