"""Detector backends. Each is built by ``make_detector(name, ...)``."""

from __future__ import annotations

from pathlib import Path


from gaussdet.detect.base import Detector, register
from gaussdet.errors import GaussDetError
from gaussdet.io.detections import ImageDetections


class SimulatedDetector(Detector):
    """The synthetic benchmark's simulated detector (a measuring instrument, not a
    model): boxes from the scene's ground truth with noise. Prompts that are generated
    referring expressions of the scene go to the simulated referring detector.
    All prompts are detected in one call, so class confusion can happen."""

    per_prompt = False

    def __init__(self, scene_dir: str | Path, seed: int = 0, **noise):
        from gaussdet.synth.sources import DetectorNoise, load_gt

        self.scene_dir = Path(scene_dir)
        self.gt = load_gt(self.scene_dir)
        self.noise = DetectorNoise(**noise)
        self.seed = seed
        self._refs = {e["sentence"] for e in self.gt["referring"]}
        super().__init__("simulated", {"scene": str(self.scene_dir.resolve()), "seed": seed,
                                       "noise": self.noise.__dict__}, simulated=True)

    def detect(self, image, prompts, image_name=""):
        from gaussdet.synth.sources import simulated_detections, simulated_referring

        h, w = image.shape[:2]
        if all(p in self._refs for p in prompts) and not any(p in self.gt["object_categories"] for p in prompts):
            det = simulated_referring(self.scene_dir, prompts, seed=self.seed, frames=[image_name])
        else:
            unknown = [p for p in prompts if p not in self.gt["object_categories"]]
            if unknown:
                raise GaussDetError(f"the simulated detector knows the scene's categories and generated expressions "
                                    f"only; '{unknown[0]}' is neither")
            det = simulated_detections(self.scene_dir, prompts, self.noise, seed=self.seed, frames=[image_name])
        return det.images.get(image_name, ImageDetections.empty(w, h))


@register("simulated")
def _simulated(scene_dir=None, **kw):
    if scene_dir is None:
        raise GaussDetError("the simulated detector needs a synthetic scene (made by 'gaussdet synth')")
    return SimulatedDetector(scene_dir, **kw)


@register("qwen")
def _qwen(**kw):
    from gaussdet.detect.qwen import QwenDetector

    return QwenDetector(**kw)


@register("qwen-openai")
def _qwen_openai(**kw):
    from gaussdet.detect.qwen import QwenOpenAIDetector

    return QwenOpenAIDetector(**kw)


@register("owlv2")
def _owlv2(**kw):
    from gaussdet.detect.hf_open import Owlv2Detector

    return Owlv2Detector(**kw)


@register("grounding-dino")
def _gdino(**kw):
    from gaussdet.detect.hf_open import GroundingDinoDetector

    return GroundingDinoDetector(**kw)


@register("yolo-world")
def _yolo(**kw):
    from gaussdet.detect.hf_open import YoloWorldDetector

    return YoloWorldDetector(**kw)
