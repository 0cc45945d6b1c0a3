"""The detector registry: one table of names to classes, imported when built.

Importing a backend module may need optional packages (transformers, ultralytics), so
nothing is imported until ``make_detector`` builds that backend.
"""

from __future__ import annotations

import importlib
import importlib.util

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
    "sam3": ("gaussdet.detect.sam3", "Sam3Detector"),
    # The synthetic benchmark's measuring instrument, not a model.
    "simulated": ("gaussdet.synth.detector", "SimulatedDetector"),
    "simulated-masks": ("gaussdet.synth.detector", "SimulatedMaskDetector"),
}


# The measuring instruments: they read a synthetic scene's ground truth, not its images.
SIMULATED_DETECTORS = ("simulated", "simulated-masks")

# Box-to-mask refiners (gaussdet.detect.refine; --refine-masks): off, two promptable
# segmenters through transformers, and the synthetic benchmark's simulated one.
REFINERS = ("off", "sam2", "sam3", "simulated")

# The clients of an OpenAI-compatible server: cheap to build, bounded requests, an API key.
ENDPOINT_DETECTORS = ("qwen-openai", "qwen3-openai")


# What each model backend imports, checked (without importing) before a run does any work.
REQUIRES: dict[str, tuple[tuple[str, str], ...]] = {
    "qwen": (("transformers", "detectors"),), "qwen3": (("transformers", "detectors"),),
    "owlv2": (("transformers", "detectors"),), "grounding-dino": (("transformers", "detectors"),),
    "yolo-world": (("ultralytics", "yolo"),),
    # Sam3ImageProcessor is a torchvision-backed processor
    "sam3": (("transformers", "detectors"), ("torchvision", "detectors")),
}


def check_requirements(name: str) -> None:
    """A one-line error when a package backend ``name`` imports is not installed."""
    for module, extra in REQUIRES.get(name, ()):
        if importlib.util.find_spec(module) is None:
            pair = " (the build paired with your torch: see docs/install.md)" if module == "torchvision" else ""
            raise ConfigError(f"the {name} detector needs {module}{pair}: pip install 'gaussdet[{extra}]'")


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
