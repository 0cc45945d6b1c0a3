"""SAM 3 (promptable concept segmentation) through transformers, as a mask detector.

Each prompt is a short noun phrase ("yellow toy car"); SAM 3 answers with every matching
instance: a mask, a box and a score (its query score times its presence score). The
image is encoded once per call and the prompts reuse its embeddings, so a call is one
vision pass and one light decoder pass per prompt. Masks are kept as compressed COCO RLE
(:mod:`gaussdet.io.rle`) for the label maps (``--label-maps masks``). SAM 3 does not
parse long referring sentences: give those to a VLM (``gaussdet detect SCENE --detector qwen3
--prompts-file sentences.txt --out sentences.json``, then ``gaussdet run ... --detector sam3
--referring-detections sentences.json``).
"""

from __future__ import annotations

import numpy as np
import torch
from PIL import Image

from gaussdet.detect.base import Detector, clean_boxes
from gaussdet.io.rle import encode
from gaussdet.utils.hf import hf_model


class Sam3Detector(Detector):
    """SAM 3 (``facebook/sam3`` by default, a local path or hub name): instances scoring
    above ``threshold``, masks binarised at ``mask_threshold`` (transformers' defaults
    for its post-processing are 0.3 and 0.5; SAM 3's examples use 0.5 for both)."""

    def __init__(self, model: str = "facebook/sam3", threshold: float = 0.5, mask_threshold: float = 0.5,
                 device: str | None = None, model_obj=None, processor=None, **_):
        super().__init__("sam3", {"model": str(model), "threshold": threshold, "mask_threshold": mask_threshold},
                         per_prompt=False)
        self.threshold, self.mask_threshold = float(threshold), float(mask_threshold)
        self.model, self.processor = hf_model("SAM 3", model, "Sam3Model", "Sam3Processor", model_obj, processor,
                                               device)

    def detect(self, image, prompts, image_name=""):
        h, w = image.shape[:2]
        dev = self.model.device
        pix = self.processor(images=Image.fromarray(image), return_tensors="pt")
        boxes, labels, scores, masks = [], [], [], []
        with torch.no_grad():
            vision = self.model.get_vision_features(pixel_values=pix["pixel_values"].to(dev, self.model.dtype))
            for i, p in enumerate(prompts):
                text = self.processor(text=p, return_tensors="pt")
                out = self.model(vision_embeds=vision, input_ids=text["input_ids"].to(dev),
                                 attention_mask=text["attention_mask"].to(dev))
                res = self.processor.post_process_instance_segmentation(
                    out, threshold=self.threshold, mask_threshold=self.mask_threshold, target_sizes=[(h, w)])[0]
                b = res["boxes"].float().cpu().numpy().reshape(-1, 4)
                boxes.append(b)
                labels.append(np.full(len(b), i, np.int64))
                scores.append(res["scores"].float().cpu().numpy())
                masks += [encode(m) for m in res["masks"].cpu().numpy().astype(bool)]
        return clean_boxes(np.concatenate(boxes) if boxes else np.zeros((0, 4)),
                           np.concatenate(labels) if labels else np.zeros(0, np.int64),
                           np.concatenate(scores) if scores else np.zeros(0), w, h, masks=masks)
