"""The detector registry: one table of names to classes, imported when built.

Importing a backend module may need optional packages (transformers, ultralytics), so
nothing is imported until ``make_detector`` builds that backend.
"""

from __future__ import annotations

import importlib

from gaussdet.detect.base import Detector
from gaussdet.errors import ConfigError

DETECTORS: dict[str, tuple[str, str]] = {
    "qwen": ("gaussdet.detect.qwen", "QwenDetector"),
    "qwen-openai": ("gaussdet.detect.qwen", "QwenOpenAIDetector"),
    "qwen3": ("gaussdet.detect.qwen", "Qwen3Detector"),
    "qwen3-openai": ("gaussdet.detect.qwen", "Qwen3OpenAIDetector"),
    "owlv2": ("gaussdet.detect.hf_open", "Owlv2Detector"),
    "grounding-dino": ("gaussdet.detect.hf_open", "GroundingDinoDetector"),
    "yolo-world": ("gaussdet.detect.hf_open", "YoloWorldDetector"),
    # The synthetic benchmark's measuring instrument, not a model.
    "simulated": ("gaussdet.synth.detector", "SimulatedDetector"),
}


# The clients of an OpenAI-compatible server: cheap to build, bounded requests, an API key.
ENDPOINT_DETECTORS = ("qwen-openai", "qwen3-openai")


def available_detectors() -> list[str]:
    return sorted(DETECTORS)


def check_detector_name(name: str) -> None:
    if name not in DETECTORS:
        raise ConfigError(f"unknown detector '{name}' (available: {', '.join(available_detectors())})")


def make_detector(name: str, **options) -> Detector:
    """Build the backend ``name`` with its keyword options (model, thresholds, ...)."""
    check_detector_name(name)
    module, cls = DETECTORS[name]
    return getattr(importlib.import_module(module), cls)(**options)
