"""2D detectors behind one interface, and a resumable per-image detection cache.

``Detector.detect(image, prompts) -> Detected`` (boxes [K, 4] xyxy in the original
image's pixels, prompt index [K], score [K] or NaN, and the boxes dropped by reason).
Backends (see :mod:`gaussdet.detect.registry`): Qwen2.5-VL (transformers, or an
OpenAI-compatible server), OWLv2 and Grounding DINO (transformers), YOLO-World
(ultralytics), and the synthetic benchmark's simulated detector. A backend's module is
imported only when it is built.
"""

from gaussdet.detect.base import Detected, Detector, clean_boxes
from gaussdet.detect.cache import detect_scene
from gaussdet.detect.registry import available_detectors, check_detector_name, make_detector

__all__ = ["Detected", "Detector", "available_detectors", "check_detector_name", "clean_boxes", "detect_scene",
           "make_detector"]
