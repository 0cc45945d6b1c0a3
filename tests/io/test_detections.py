"""COCO detections in and out: a content key that a write and a read back keep."""

import numpy as np

from gaussdet.io.detections import Detections, ImageDetections, detections_key, read_coco, write_coco
from gaussdet.io.rle import encode


def test_the_key_of_detections_survives_a_write_and_a_read_and_follows_their_content(tmp_path):
    rng = np.random.default_rng(0)
    mask = np.zeros((48, 64), bool)
    mask[5:30, 7:41] = True
    boxes = rng.uniform(0, 40, (3, 4)).astype(np.float32)
    boxes[:, 2:] += boxes[:, :2] + 3.3337  # sizes that the file rounds, so its area differs from the box's
    d = ImageDetections(boxes, np.array([0, 1, 0]), rng.uniform(0, 1, 3).astype(np.float32), 64, 48,
                        [encode(mask), None, None])
    det = Detections(["mug", "teapot"], {"frame_00001": d})
    write_coco(tmp_path / "dets.json", det)
    back = read_coco(tmp_path / "dets.json")
    assert detections_key(back) == detections_key(det)  # what was made and what is read back: one key
    write_coco(tmp_path / "again.json", back)
    assert detections_key(read_coco(tmp_path / "again.json")) == detections_key(det)
    moved = ImageDetections(boxes + np.float32(0.01), d.labels, d.scores, 64, 48, d.masks)
    assert detections_key(Detections(det.prompts, {"frame_00001": moved})) != detections_key(det)
    other = ImageDetections(boxes, d.labels, d.scores, 64, 48, [encode(~mask), None, None])
    assert detections_key(Detections(det.prompts, {"frame_00001": other})) != detections_key(det)
