import json
import time
from http.server import BaseHTTPRequestHandler

import numpy as np
import pytest

from gaussdet.detect import make_detector
from gaussdet.detect.qwen import PROMPT, map_boxes, parse_qwen_reply, qwen_prompt, shuffled, smart_resize
from gaussdet.errors import GaussDetError
from gaussdet.pipeline.costs import DETECTOR_CALLS, duration
from tests.detect import tiny_models
from tests.helpers import send_body, serve


def image(h=60, w=80, seed=0):
    return np.random.default_rng(seed).integers(0, 255, (h, w, 3), dtype=np.uint8)


def test_paper_prompt_verbatim():
    assert qwen_prompt("the red mug") == (
        "Detect the objects corresponding to the following description if present: 'the red mug'. "
        "Output the results as a JSON list where each item has a key 'bbox_2d' and a value being the bounding box "
        "coordinates.")
    assert "{target_str}" in PROMPT


@pytest.mark.parametrize("reply,boxes,bad", [
    ('```json\n[{"bbox_2d": [1, 2, 30, 40], "label": "mug"}]\n```', [[1, 2, 30, 40]], 0),
    ('[{"bbox_2d": [1, 2, 30, 40]}, {"label": "x"}] and some text', [[1, 2, 30, 40]], 1),
    ('Sure! {"bbox_2d": [5, 5, 9, 9]}', [[5, 5, 9, 9]], 0),
    ('```json\n[{"bbox_2d": [1, 2, "nan", 4]}, {"bbox_2d": [0, 0, 3]}]\n```', [], 2),
    ("I see no such object.", [], 0),
    ('```json\n[{"bbox_2d": [10, 20, 30, 40]},\n {"bbox_2d": [1, 1, 2, 2]}', [[10, 20, 30, 40], [1, 1, 2, 2]], 0),
])
def test_parse_canned_replies(reply, boxes, bad):
    b, nb = parse_qwen_reply(reply)
    assert b == boxes and nb == bad


def test_coordinate_mapping_and_smart_resize():
    assert smart_resize(728, 986) == (728, 980)  # the notes' verified LeRF example
    assert smart_resize(968, 1296, max_pixels=1280 * 28 * 28) == (840, 1148)
    # separate x / y scales: input 980x728 for a 986x728 image
    np.testing.assert_allclose(map_boxes([[98, 72.8, 196, 145.6]], (728, 980), (728, 986)),
                               [[98.6, 72.8, 197.2, 145.6]], rtol=1e-6)
    assert sorted(shuffled(["a", "b", "c"], "f1", 0)) == [0, 1, 2]
    assert shuffled(["a", "b", "c", "d", "e"], "f1", 0) == shuffled(["a", "b", "c", "d", "e"], "f1", 0)


def test_qwen3_reads_its_0_1000_grid_and_qwen25_its_input_pixels():
    """#40: one reply, two conventions. Qwen3-VL's bbox_2d is on a relative 0-1000 grid;
    Qwen2.5-VL's in its resized input's pixels. Each detector class maps its own, so reading
    one convention as the other fails here."""
    from gaussdet.detect.qwen import QwenDetector, Qwen3Detector, Qwen3OpenAIDetector, QwenOpenAIDetector

    reply = '```json\n[{"bbox_2d": [100, 50, 300, 200]}]\n```'
    h, w = 480, 640
    input_hw = smart_resize(h, w)  # (476, 644): what Qwen2.5-VL's processor feeds the model
    want = {"qwen3": [[64, 24, 192, 96]],  # 0-1000 over the 640x480 image
            "qwen": [[100 * w / input_hw[1], 50 * h / input_hw[0], 300 * w / input_hw[1], 200 * h / input_hw[0]]]}
    for cls in (QwenDetector, Qwen3Detector):
        det = cls.__new__(cls)  # no model: the canned reply stands for generate()
        det.seed, det.generate = 0, lambda img, t: (reply, input_hw)
        d, _ = det.detect(np.zeros((h, w, 3), np.uint8), ["mug"], "f")
        np.testing.assert_allclose(d.boxes, want[cls.NAME], rtol=1e-6)
    assert not np.allclose(want["qwen3"], want["qwen"], rtol=0.05)  # a mix-up would show
    for cls, name in ((QwenOpenAIDetector, "qwen"), (Qwen3OpenAIDetector, "qwen3")):  # the endpoint clients alike
        det = cls(endpoint="http://127.0.0.1:9/v1")
        det._request = lambda b64, t: reply
        d, _ = det.detect(np.zeros((h, w, 3), np.uint8), ["mug"], "f")
        np.testing.assert_allclose(d.boxes, want[name], rtol=1e-6)
    assert make_detector("qwen3-openai", endpoint="http://127.0.0.1:9/v1").config["model"] == "Qwen/Qwen3-VL-8B-Instruct"


@pytest.mark.models
def test_qwen_tiny_model_real_path():
    pytest.importorskip("transformers")
    from gaussdet.detect.qwen import QwenDetector

    try:
        import torchvision  # noqa: F401
    except ImportError:
        pytest.skip("transformers' Qwen2.5-VL processor needs torchvision, which cannot be installed beside the "
                    "CPU torch wheel on this machine; parser and coordinate mapping are tested on canned replies")
    model, proc = tiny_models.tiny_qwen25vl()
    det = QwenDetector(model_obj=model, processor=proc, max_new_tokens=4)
    reply, input_hw = det.generate(image(70, 90), "the red mug")
    assert isinstance(reply, str) and input_hw[0] % 28 == 0 and input_hw[1] % 28 == 0
    d, _ = det.detect(image(70, 90), ["mug", "bowl"], "frame_1")  # random weights: garbage text, no boxes, no crash
    assert d.boxes.shape[1] == 4 and np.isnan(d.scores).all()
    # canned reply through the same mapping: a box in input pixels lands in original pixels
    det.generate = lambda img, t: ('```json\n[{"bbox_2d": [0, 0, %d, %d]}]\n```' % input_hw[::-1], input_hw)
    d, _ = det.detect(image(70, 90), ["mug"], "f")
    np.testing.assert_allclose(d.boxes, [[0, 0, 90, 70]], atol=1e-4)


@pytest.mark.models
def test_qwen3_tiny_model_from_a_local_path_end_to_end(tmp_path, capsys):
    """#40: Qwen3-VL through transformers (a tiny random model saved to a folder, the real
    Qwen3VLProcessor and generate), its 0-1000 boxes mapped to pixels, and a run on a scene
    with --detector qwen3 writing the usual OUT layout."""
    pytest.importorskip("transformers")
    path = tiny_models.tiny_qwen3vl(tmp_path / "qwen3")
    det = make_detector("qwen3", model=str(path), max_new_tokens=4)
    reply, input_hw = det.generate(image(70, 90), "the red mug")
    assert isinstance(reply, str) and input_hw[0] % 32 == 0 and input_hw[1] % 32 == 0
    det.generate = lambda img, t: ('[{"bbox_2d": [0, 0, 500, 1000]}]', input_hw)  # half the width, the full height
    d, _ = det.detect(image(70, 90), ["mug"], "f")
    np.testing.assert_allclose(d.boxes, [[0, 0, 45, 70]], atol=1e-4)
    assert det.per_prompt == DETECTOR_CALLS["qwen3"].per_prompt_calls  # the cost table counts its calls
    capsys.readouterr()
    _run_with(tmp_path, "qwen3", path, "--max-new-tokens", "4")
    # #41: the plan line prices the calls before the first one: 3 views x 2 labels
    s = DETECTOR_CALLS["qwen3"].seconds
    assert (f"detector qwen3 on 3 images for 2 label prompts (6 calls, ~{duration(6 * s)}); model time on a "
            f"2-core CPU: ~{duration(6 * s)}") in capsys.readouterr().out


def _run_with(tmp_path, detector: str, model, *options) -> dict:
    """`gaussdet run` on a tiny synthetic scene with a model backend on 3 views: the usual
    OUT layout; returns the run's detection file (COCO)."""
    from gaussdet.cli import main
    from tests.helpers import tiny_synth_scene

    sc, gt, ids = tiny_synth_scene(tmp_path, seed=3)
    out = tmp_path / "out"
    assert main(["run", str(sc), "--out", str(out), "--labels", ";".join(gt["object_categories"][:2]), "--groups",
                 str(ids), "--detector", detector, "--model", str(model), *options, "--model-views", "3",
                 "--output-views", gt["eval_frames"][0]]) == 0
    det_file = json.loads((out / "detections" / "labels.json").read_text())
    assert det_file["info"]["detector"] == detector and len(det_file["images"]) == 3
    assert (out / "scores").is_dir() and (out / "masks" / gt["eval_frames"][0]).is_dir()
    return det_file


def test_owlv2_tiny_model_from_local_path(tmp_path):
    pytest.importorskip("transformers")
    path = tiny_models.tiny_owlv2(tmp_path / "owl")
    det = make_detector("owlv2", model=str(path), threshold=0.0)
    with pytest.warns(UserWarning, match="truncated"):
        d, _ = det.detect(image(50, 70), ["a red mug", "the apple on top of the blue book next to the bowl"])
    assert len(d) > 0 and d.boxes.shape[1] == 4 and det.per_prompt == DETECTOR_CALLS["owlv2"].per_prompt_calls
    assert (d.boxes[:, [0, 2]] <= 70).all() and (d.boxes[:, [1, 3]] <= 50).all() and (d.boxes >= 0).all()
    assert set(d.labels.tolist()) <= {0, 1} and np.isfinite(d.scores).all()
    # class-wise NMS: no two kept boxes of a class overlap more than the IoU threshold
    from gaussdet.boxes import box_iou

    for c in (0, 1):
        b = d.boxes[d.labels == c].astype(np.float64)
        if len(b) > 1:
            iou = box_iou(b, b)
            assert (iou[~np.eye(len(b), dtype=bool)] <= 0.3 + 1e-6).all()


def test_grounding_dino_tiny_model_from_local_path(tmp_path):
    pytest.importorskip("transformers")
    path = tiny_models.tiny_grounding_dino(tmp_path / "gd")
    det = make_detector("grounding-dino", model=str(path), threshold=0.0, text_threshold=0.0)
    d, _ = det.detect(image(60, 90), ["red mug", "toy car"])
    assert d.boxes.shape[1] == 4 and set(d.labels.tolist()) <= {0, 1}
    assert det.per_prompt == DETECTOR_CALLS["grounding-dino"].per_prompt_calls
    assert det.match("Red Mug", ["red mug", "toy car"]) == 0 and det.match("zzz", ["red mug"]) == -1


def test_missing_weights_is_a_clear_error(tmp_path):
    pytest.importorskip("transformers")
    with pytest.raises(GaussDetError, match="cannot load OWLv2"):
        make_detector("owlv2", model=str(tmp_path / "nowhere"))
    with pytest.raises(GaussDetError, match="unknown detector"):
        make_detector("yolo-v99")


class _Handler(BaseHTTPRequestHandler):
    delay = 0.0
    replies = []
    calls = []

    def do_POST(self):
        body = json.loads(self.rfile.read(int(self.headers["Content-Length"])))
        text = body["messages"][0]["content"][1]["text"]
        type(self).calls.append(text)
        if "fail-once" in text and text not in type(self).replies:
            type(self).replies.append(text)
            self.send_response(503)
            self.end_headers()
            return
        time.sleep(type(self).delay)
        content = '```json\n[{"bbox_2d": [28, 28, 56, 84]}]\n```'
        send_body(self, json.dumps({"choices": [{"message": {"content": content}}]}).encode())

    def log_message(self, *a):
        pass


@pytest.fixture
def server():
    _Handler.calls.clear()
    _Handler.replies.clear()
    with serve(_Handler) as url:
        yield url


def test_openai_endpoint_client(server):
    det = make_detector("qwen-openai", endpoint=server, concurrency=4, retries=2)
    img = image(112, 140)  # smart_resize keeps 112x140
    outs = det.detect_many([(img, "a"), (img, "b")], ["mug", "fail-once bowl"])
    assert len(_Handler.calls) == 5  # 2 images x 2 prompts + 1 retry after a 503
    for d, dropped in outs:
        assert len(d) == 2 and dropped == {}
        np.testing.assert_allclose(d.boxes[0], [28, 28, 56, 84])


def test_openai_endpoint_unreachable_is_clear():
    det = make_detector("qwen-openai", endpoint="http://127.0.0.1:9/v1", retries=0, timeout=2)
    with pytest.raises(GaussDetError, match="no answer after 1 tries"):
        det.detect(image(), ["mug"])


@pytest.mark.models
def test_sam3_tiny_model_masks_as_detections_end_to_end(tmp_path):
    """#40: SAM 3 through transformers (a tiny random model from a folder, the real
    Sam3Processor and its instance post-processing): every instance of every prompt with
    its box, score and mask, the mask as COCO RLE equal to the processor's own; a run with
    --detector sam3 writes the usual OUT layout and keeps the masks in its detections."""
    pytest.importorskip("torchvision", reason="Sam3ImageProcessor needs torchvision (the models stage installs it)")
    transformers = pytest.importorskip("transformers")
    import torch
    from PIL import Image

    from gaussdet.io.rle import decode

    path = tiny_models.tiny_sam3(tmp_path / "sam3")
    det = make_detector("sam3", model=str(path), threshold=0.0)
    img = image(60, 80)
    d, dropped = det.detect(img, ["red mug", "book"], "f")
    assert len(d) == 16 and set(d.labels.tolist()) == {0, 1} and not dropped  # 8 queries a prompt, none below 0
    assert d.masks is not None and len(d.masks) == len(d) and all(m["size"] == [60, 80] for m in d.masks)
    assert det.per_prompt == DETECTOR_CALLS["sam3"].per_prompt_calls
    proc, model = transformers.Sam3Processor.from_pretrained(path), transformers.Sam3Model.from_pretrained(path)
    with torch.no_grad():
        out = model(**proc(images=Image.fromarray(img), text="red mug", return_tensors="pt"))
    ref = proc.post_process_instance_segmentation(out, threshold=0.0, target_sizes=[(60, 80)])[0]
    mine = [i for i in range(len(d)) if d.labels[i] == 0]
    assert all((decode(d.masks[i], 60, 80) == ref["masks"][k].numpy().astype(bool)).all() for k, i in enumerate(mine))
    np.testing.assert_allclose(d.scores[mine], ref["scores"].numpy(), atol=1e-5)
    det_file = _run_with(tmp_path, "sam3", path, "--threshold", "0.2")
    assert all("segmentation" in a for a in det_file["annotations"])
