"""The simulated box-to-mask refiner: SAM prompted with a box, on a synthetic scene.

A measuring instrument, not a model. For a box it segments the object the box outlines:
the ground-truth instance whose visible pixels best match the box (the highest IoU between
them and the box's rectangle: a loose box still finds its object, a neighbour that reaches
into it or a larger object under it does not win), when that IoU is at least ``MIN_IOU``;
else (a box on the background or on a sliver of an object) an ellipse in the box, as a
segmenter given a box on nothing returns a blob. The mask then
errs as the simulated mask detector's do (:class:`~gaussdet.synth.sources.MaskDetectorNoise`:
eroded or spilled edges, sometimes a touching object taken in). The box decides the object:
a misread sentence's box on a distractor is refined to the distractor, as SAM would.
"""

from __future__ import annotations

import zlib
from pathlib import Path

import numpy as np

from gaussdet.detect.refine import BoxRefiner
from gaussdet.errors import GaussDetError
from gaussdet.io.rle import encode
from gaussdet.synth.sources import MaskDetectorNoise, _noisy_mask, gt_instance_mask, load_gt, scene_cameras

MIN_IOU = 0.1  # between an object's visible pixels and the box, for the box to outline it


class SimulatedRefiner(BoxRefiner):
    name = "simulated"
    simulated = True

    def __init__(self, scene_dir: str | Path | None = None, seed: int = 0, cameras=None, **_):
        if scene_dir is None:
            raise GaussDetError("the simulated mask refiner needs a synthetic scene (made by 'gaussdet synth')")
        self.scene_dir = Path(scene_dir)
        gt = load_gt(self.scene_dir)
        try:
            self.noise = MaskDetectorNoise(**gt.get("mask_detector_noise", {}))
        except TypeError as e:
            raise GaussDetError(f"'mask_detector_noise' does not fit MaskDetectorNoise ({e})",
                                self.scene_dir / "gt" / "scene.json") from None
        self.cameras = {c.name: c for c in (scene_cameras(self.scene_dir) if cameras is None else cameras)}
        self.seed = seed
        super().__init__({"scene": str(self.scene_dir.resolve()), "seed": seed, "noise": self.noise.__dict__,
                          "min_iou": MIN_IOU})

    def masks(self, image, boxes, image_name=""):
        if image_name not in self.cameras:
            raise GaussDetError(f"the simulated mask refiner has no camera '{image_name}'")
        inst = gt_instance_mask(self.scene_dir, self.cameras[image_name])
        rng = np.random.default_rng([self.seed, zlib.crc32(image_name.encode()), 7])
        return [encode(_noisy_mask(rng, inst, _held(inst, b), b, self.noise, 1.0)) for b in np.asarray(boxes)]


def _held(inst: np.ndarray, box: np.ndarray) -> int | None:
    """The instance whose visible pixels have the highest IoU with ``box``'s rectangle
    (None: under MIN_IOU)."""
    h, w = inst.shape
    x0, y0 = int(np.clip(np.floor(box[0]), 0, w)), int(np.clip(np.floor(box[1]), 0, h))
    x1, y1 = int(np.clip(np.ceil(box[2]), 0, w)), int(np.clip(np.ceil(box[3]), 0, h))
    inside = inst[y0:y1, x0:x1].ravel()
    ids, within = np.unique(inside[inside >= 0], return_counts=True)
    if len(ids) == 0:
        return None
    total = np.array([(inst == i).sum() for i in ids])
    iou = within / (total + (x1 - x0) * (y1 - y0) - within)
    k = int(np.argmax(iou))
    return int(ids[k]) if iou[k] >= MIN_IOU else None
