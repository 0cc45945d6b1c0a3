"""2D detectors behind one interface, and a resumable per-image detection cache.

``Detector.detect(image, prompts) -> ImageDetections`` (boxes [K, 4] xyxy in the
original image's pixels, prompt index [K], score [K] or NaN). Backends: Qwen2.5-VL
(transformers, or an OpenAI-compatible server), OWLv2 and Grounding DINO
(transformers), YOLO-World (ultralytics), and the synthetic benchmark's simulated
detector. Heavy libraries are imported only when a backend is built.
"""

from gaussdet.detect.base import Detector, available_detectors, make_detector
from gaussdet.detect.cache import detect_scene

__all__ = ["Detector", "available_detectors", "detect_scene", "make_detector"]
