"""OWLv2 and Grounding DINO through transformers, and YOLO-World through ultralytics."""

from __future__ import annotations

import warnings

import numpy as np
import torch
from PIL import Image

from gaussdet.boxes import classwise_nms
from gaussdet.detect.base import Detected, Detector, add_dropped, clean_boxes
from gaussdet.errors import GaussDetError
from gaussdet.utils.hf import hf_model


class Owlv2Detector(Detector):
    """OWLv2 (``google/owlv2-base-patch16-ensemble`` by default). Text is truncated to the
    model's 16-token limit (with a warning); boxes come back in the padded square, so the
    post-processing gets ``target_sizes = (S, S)``, S = max(H, W); class-wise NMS and
    clipping follow, since OWLv2 applies neither."""

    def __init__(self, model: str = "google/owlv2-base-patch16-ensemble", threshold: float = 0.1,
                 nms_iou: float = 0.3, device: str | None = None, model_obj=None, processor=None, **_):
        super().__init__("owlv2", {"model": str(model), "threshold": threshold, "nms_iou": nms_iou})
        self.threshold, self.nms_iou = float(threshold), float(nms_iou)
        self.model, self.processor = hf_model("OWLv2", model, "Owlv2ForObjectDetection", "Owlv2Processor",
                                               model_obj, processor, device)

    def detect(self, image, prompts, image_name=""):
        h, w = image.shape[:2]
        tok = self.processor.tokenizer
        limit = getattr(tok, "model_max_length", 16) or 16
        for p in prompts:
            if len(tok(p)["input_ids"]) > limit:
                warnings.warn(f"OWLv2: prompt '{p[:40]}...' is longer than {limit} tokens and is truncated", stacklevel=2)
        inputs = self.processor(text=[list(prompts)], images=Image.fromarray(image), return_tensors="pt",
                                truncation=True, padding="max_length", max_length=limit)
        inputs = {k: v.to(self.model.device) for k, v in inputs.items()}
        with torch.no_grad():
            out = self.model(**inputs)
        S = max(h, w)
        res = self.processor.post_process_grounded_object_detection(out, threshold=self.threshold,
                                                                    target_sizes=[(S, S)])[0]
        b = res["boxes"].cpu().numpy()
        s = res["scores"].cpu().numpy()
        lab = res["labels"].cpu().numpy()
        d, dropped = clean_boxes(b, lab, s, w, h)
        if len(d):
            k = classwise_nms(d.boxes, d.labels, d.scores, self.nms_iou)
            d.boxes, d.labels, d.scores = d.boxes[k], d.labels[k], d.scores[k]
        return Detected(d, dropped)


def _norm(s: str) -> str:
    return " ".join(s.lower().replace(".", " ").split())


class GroundingDinoDetector(Detector):
    """Grounding DINO (``IDEA-Research/grounding-dino-tiny``). Labels come back as phrases;
    they are matched to prompts by normalised text (exact, then containment), and
    unmatched phrases are dropped. Long prompts are truncated to the text limit."""

    def __init__(self, model: str = "IDEA-Research/grounding-dino-tiny", threshold: float = 0.35,
                 text_threshold: float = 0.25, nms_iou: float = 0.5, device: str | None = None,
                 model_obj=None, processor=None, **_):
        super().__init__("grounding-dino", {"model": str(model), "threshold": threshold,
                                            "text_threshold": text_threshold, "nms_iou": nms_iou})
        self.threshold, self.text_threshold, self.nms_iou = float(threshold), float(text_threshold), float(nms_iou)
        self.model, self.processor = hf_model("Grounding DINO", model, "AutoModelForZeroShotObjectDetection",
                                               "AutoProcessor", model_obj, processor, device)

    def match(self, phrase: str, prompts: list[str]) -> int:
        p = _norm(phrase)
        norm = [_norm(q) for q in prompts]
        if p in norm:
            return norm.index(p)
        hits = [i for i, q in enumerate(norm) if p and (p in q or q in p)]
        return hits[0] if len(hits) == 1 else -1

    def detect(self, image, prompts, image_name=""):
        h, w = image.shape[:2]
        text = ". ".join(p.lower().strip().rstrip(".") for p in prompts) + "."
        limit = getattr(self.model.config, "max_text_len", 256)
        inputs = self.processor(images=Image.fromarray(image), text=text, return_tensors="pt", truncation=True,
                                max_length=limit)
        if inputs["input_ids"].shape[1] >= limit:
            warnings.warn(f"Grounding DINO: prompts are longer than {limit} tokens and are truncated", stacklevel=2)
        inputs = {k: v.to(self.model.device) for k, v in inputs.items()}
        with torch.no_grad():
            out = self.model(**inputs)
        res = self.processor.post_process_grounded_object_detection(
            out, inputs["input_ids"], threshold=self.threshold, text_threshold=self.text_threshold,
            target_sizes=[(h, w)])[0]
        phrases = res.get("text_labels", res.get("labels"))
        lab = np.array([self.match(str(t), prompts) for t in phrases], np.int64)
        b = res["boxes"].cpu().numpy().reshape(-1, 4)
        s = res["scores"].cpu().numpy()
        ok = lab >= 0
        d, dropped = clean_boxes(b[ok], lab[ok], s[ok], w, h)
        if (~ok).any():
            add_dropped(dropped, {"unmatched phrase": int((~ok).sum())})
        if len(d):
            k = classwise_nms(d.boxes, d.labels, d.scores, self.nms_iou)
            d.boxes, d.labels, d.scores = d.boxes[k], d.labels[k], d.scores[k]
        return Detected(d, dropped)


class YoloWorldDetector(Detector):
    """YOLO-World (ultralytics), confidence 0.08 and NMS IoU 0.3 as the paper uses for
    ScanNet. ``set_classes`` needs the CLIP text model (downloaded by ultralytics); a
    ``.pt`` saved after ``set_classes`` runs without it."""

    def __init__(self, model: str = "yolov8x-worldv2.pt", threshold: float = 0.08, nms_iou: float = 0.3,
                 device: str | None = None, imgsz: int = 640, model_obj=None, **_):
        super().__init__("yolo-world", {"model": str(model), "threshold": threshold, "nms_iou": nms_iou, "imgsz": imgsz},
                         per_prompt=False)
        self.threshold, self.nms_iou, self.device, self.imgsz = float(threshold), float(nms_iou), device, imgsz
        if model_obj is None:
            try:
                from ultralytics import YOLOWorld
            except ImportError:
                raise GaussDetError("the yolo-world detector needs ultralytics: pip install 'gaussdet[yolo]'") from None
            model_obj = YOLOWorld(model)
        self.model = model_obj
        self._classes = None

    def set_classes(self, prompts):
        if self._classes != list(prompts):
            self.model.set_classes(list(prompts))
            self._classes = list(prompts)

    def detect(self, image, prompts, image_name=""):
        h, w = image.shape[:2]
        self.set_classes(prompts)
        r = self.model.predict(np.ascontiguousarray(image[..., ::-1]), conf=self.threshold, iou=self.nms_iou,
                               imgsz=self.imgsz, device=self.device, verbose=False)[0]
        return clean_boxes(r.boxes.xyxy.cpu().numpy(), r.boxes.cls.cpu().numpy().astype(np.int64),
                           r.boxes.conf.cpu().numpy(), w, h)
