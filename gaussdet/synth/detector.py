"""The synthetic benchmark's simulated detector behind the :class:`Detector` interface.

A measuring instrument, not a model: boxes made from the scene's ground truth with
noise (see :mod:`gaussdet.synth.sources`); ``simulated-masks`` adds instance masks. It
answers every prompt as a detector would: a prompt about nothing in the scene gets false
boxes (:class:`~gaussdet.synth.sources.AbsentNoise`), never an error. Prompts that are generated referring
expressions of the scene go to the simulated referring detector. It is asked one prompt
per call, like Qwen2.5-VL in the paper (every number the project has published was
measured that way); ``simulated_detections`` given several prompts at once can also
confuse classes.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from gaussdet.detect.base import Detected, Detector
from gaussdet.errors import GaussDetError
from gaussdet.io.cameras import Camera
from gaussdet.io.detections import ImageDetections
from gaussdet.query.referring import head_category
from gaussdet.query.targets import parse_targets
from gaussdet.synth.errors import CorrelatedErrors
from gaussdet.synth.sources import (AbsentNoise, DetectorNoise, MaskDetectorNoise, load_gt, recorded, scene_cameras,
                                    simulated_absent, simulated_detections, simulated_multi, simulated_referring)
from gaussdet.synth.vocab import CATEGORIES, lookalikes


class SimulatedDetector(Detector):
    NAME = "simulated"
    MASKS = False  # instance masks with the boxes (the mask detector below)

    def __init__(self, scene_dir: str | Path | None = None, seed: int = 0, cameras: list[Camera] | None = None,
                 **noise):
        """``cameras``: the views it will be asked about by name (default: the scene's own)."""
        if scene_dir is None:
            raise GaussDetError("the simulated detector needs a synthetic scene (made by 'gaussdet synth')")
        self.scene_dir = Path(scene_dir)
        self.cameras = {c.name: c for c in (scene_cameras(self.scene_dir) if cameras is None else cameras)}
        self.gt = load_gt(self.scene_dir)
        self.noise = self._recorded(DetectorNoise, "detector_noise", noise)  # the preset's, then the caller's
        self.referring = dict(self.gt.get("referring_noise", {}))
        self.seed = seed
        self._refs = {e["sentence"] for e in self.gt["referring"]}
        self._generalized = {g["sentence"]: g for g in self.gt.get("generalized", [])}
        self._by_cat: dict[str, list[int]] = {}  # category -> its instances
        for o in self.gt["objects"]:
            self._by_cat.setdefault(o["category"], []).append(o["instance"])
        self.absent = self._recorded(AbsentNoise, "absent_noise")
        cfg = {"scene": str(self.scene_dir.resolve()), "seed": seed, "noise": self.noise.__dict__}
        if self.referring:  # (absent for the presets with default noise: their cache keys stay)
            cfg["referring_noise"] = self.referring
        self.mask_noise = self._recorded(MaskDetectorNoise, "mask_detector_noise") if self.MASKS else None
        if self.MASKS:
            cfg["mask_noise"] = self.mask_noise.__dict__
        if self.gt.get("absent_noise"):  # (absent for the presets with the defaults: their cache keys stay)
            cfg["absent_noise"] = self.absent.__dict__
        # errors that persist across views (a scene made with them; gaussdet.synth.errors), else None
        self.errors = self._recorded(CorrelatedErrors, "errors") if self.gt.get("errors") is not None else None
        if self.errors is not None:
            cfg["errors"] = self.errors.__dict__
        super().__init__(self.NAME, cfg, simulated=True, per_prompt=True)

    def _recorded(self, cls, key: str, over: dict | None = None):
        return recorded(cls, self.gt, key, self.scene_dir, over)

    def kind(self, prompt: str) -> tuple[str, list[int]]:
        """How the simulation answers ``prompt``: (``category`` | ``referring`` | ``multi`` |
        ``absent-category`` | ``absent-sentence``, the target or similar instances).

        It knows the scene's categories, its generated sentences and its zero- and
        multi-target queries (gt/scene.json). Any other text is about something it cannot
        place: a plural of a scene category ("the mugs") asks for all of them; a sentence
        whose head is a scene category ("the mug near the lamp") is answered as an absent
        sentence on that category's objects; anything else as an absent category, its false
        boxes on look-alikes of its head category where it names one."""
        cats = self.gt["object_categories"]
        if prompt in cats:
            return "category", []
        if prompt in self._refs:
            return "referring", []
        if prompt in self._generalized:
            g = self._generalized[prompt]
            return g["kind"], list(g["instances"] or g["similar"])
        by_cat = self._by_cat
        t = parse_targets(prompt, cats)
        if t.head is not None and t.several:
            return "multi", by_cat[t.head]
        if t.head is not None:
            return "absent-sentence", by_cat[t.head]
        head = head_category(prompt, list(CATEGORIES))
        near = [i for c in lookalikes(head) for i in by_cat.get(c, [])] if head else []
        words = prompt.lower().split()
        if len(words) > 3 or (words and words[0] in ("the", "a", "an")):
            return "absent-sentence", near
        return "absent-category", near

    def detect(self, image, prompts, image_name=""):
        h, w = image.shape[:2]
        if image_name not in self.cameras:
            raise GaussDetError(f"the simulated detector has no camera '{image_name}'")
        cams = [self.cameras[image_name]]
        kinds = {p: self.kind(p) for p in prompts}
        if all(k == "category" for k, _ in kinds.values()):  # several categories at once may be confused
            det = simulated_detections(self.scene_dir, prompts, self.noise, seed=self.seed, cameras=cams,
                                       masks=self.mask_noise, errors=self.errors)
            return Detected(det.images.get(image_name, ImageDetections.empty(w, h)), {})
        parts = []
        for i, p in enumerate(prompts):  # one prompt at a time, as the pipeline asks (per_prompt)
            k, ids = kinds[p]
            if k == "category":
                d = simulated_detections(self.scene_dir, [p], self.noise, seed=self.seed, cameras=cams,
                                         masks=self.mask_noise, errors=self.errors)
            elif k == "referring":
                d = simulated_referring(self.scene_dir, [p], seed=self.seed, cameras=cams, errors=self.errors,
                                        **self.referring)
            elif k == "multi":
                d = simulated_multi(self.scene_dir, [p], {p: ids}, seed=self.seed, cameras=cams,
                                    p_correct=self.referring.get("p_correct", 0.8))
            else:
                d = simulated_absent(self.scene_dir, [p], {p: ids}, {p: k.split("-")[1]}, self.absent,
                                     seed=self.seed, cameras=cams, errors=self.errors)
            one = d.images.get(image_name, ImageDetections.empty(w, h))
            parts.append(one.relabelled(np.full(len(one), i, np.int64)))
        return Detected(ImageDetections.concat(parts, w, h), {})


class SimulatedMaskDetector(SimulatedDetector):
    """The simulated detector as a mask detector (SAM 3's kind): every category detection
    carries an instance mask (:class:`~gaussdet.synth.sources.MaskDetectorNoise`), its box
    the mask's box; referring sentences get boxes, as from the VLM that answers them."""

    NAME = "simulated-masks"
    MASKS = True
