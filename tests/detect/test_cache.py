import numpy as np

from gaussdet.detect import detect_scene
from gaussdet.detect.base import Detected, Detector
from gaussdet.io.detections import ImageDetections
from gaussdet.io.scene import load_scene
from tests.helpers import write_inria_scene


class Counting(Detector):
    def __init__(self, threshold=0.5):
        super().__init__("counting", {"threshold": threshold})
        self.calls = 0

    def detect(self, image, prompts, image_name=""):
        self.calls += 1
        h, w = image.shape[:2]
        return Detected(ImageDetections(np.array([[1, 1, 10, 10]], np.float32), np.array([0]),
                                        np.array([0.9], np.float32), w, h), {})


def test_cache_resumes_and_keys_change(tmp_path):
    scene = load_scene(write_inria_scene(tmp_path / "s"))
    d = Counting()
    det = detect_scene(scene, d, ["mug", "bowl"], tmp_path / "cache", progress=False)
    assert d.calls == 8 and len(det.images) == 4  # 4 images x 2 prompts (one prompt per call)
    assert sorted(set(det.images["frame_00001"].labels.tolist())) == [0, 1]
    d2 = Counting()
    detect_scene(scene, d2, ["mug", "bowl"], tmp_path / "cache", progress=False)
    assert d2.calls == 0  # everything finished is reused
    # an interrupted run: one cache entry missing -> only that one is recomputed
    next((tmp_path / "cache").rglob("frame_00003.json")).unlink()
    d3 = Counting()
    detect_scene(scene, d3, ["mug", "bowl"], tmp_path / "cache", progress=False)
    assert d3.calls == 1
    d4 = Counting(threshold=0.3)  # a new threshold is a new key
    detect_scene(scene, d4, ["mug"], tmp_path / "cache", progress=False)
    assert d4.calls == 4
    assert Counting().cache_key("mug") != Counting().cache_key("mug ")
