"""YOLO-World through ultralytics (second CI stage; ultralytics installed with --no-deps so
that it does not replace torch).

The network is built offline from ultralytics' own model configuration (random weights)
and our detector runs ultralytics' real ``predict`` and our box cleaning on it. Setting
the classes needs YOLO-World's text encoder, ultralytics' CLIP fork from GitHub and its
weights, which cannot be installed or downloaded offline: that part is then skipped with
the reason, after the rest has run.
"""

import numpy as np
import pytest

from gaussdet.detect.hf_open import YoloWorldDetector
from gaussdet.pipeline.costs import DETECTOR_CALLS

pytestmark = pytest.mark.models


def test_yolo_world_through_ultralytics(monkeypatch):
    pytest.importorskip("ultralytics", reason="pip install --no-deps ultralytics (the models stage does)")
    from ultralytics import YOLOWorld

    monkeypatch.setenv("YOLO_OFFLINE", "1")
    det = YoloWorldDetector(model_obj=YOLOWorld("yolov8s-worldv2.yaml"), imgsz=128)
    prompts = ["vase", "bowl"]
    try:
        det.set_classes(prompts)
        missing = None
    except (ImportError, OSError, RuntimeError) as e:  # no text encoder offline
        missing = f"{type(e).__name__}: {e}"
        det._classes = list(prompts)  # run the rest on the configuration's own classes
    d, dropped = det.detect(np.zeros((96, 128, 3), np.uint8), prompts)
    assert d.boxes.shape[1] == 4 and (d.width, d.height) == (128, 96) and isinstance(dropped, dict)
    assert len(d.labels) == len(d.scores) == len(d.boxes)
    assert det.per_prompt == DETECTOR_CALLS["yolo-world"].per_prompt_calls  # the cost table counts its calls
    if missing:
        pytest.skip(f"YOLO-World's text encoder (ultralytics' CLIP fork from GitHub, and its weights) cannot be "
                    f"had offline, so set_classes was not run; the model built from its yaml and predict ran "
                    f"({missing[:120]})")
