"""What a LeRF-size scene costs in model calls, for every mask source and detector (#41).

Each model's call is timed here, on this machine's CPU, with random weights at the model's
real size (a call costs the same whatever its weights), on an input of a LeRF frame's size
(986x728), then multiplied out for a LeRF-size scene: 200 views, 10 labels and 10 referring
sentences. Published GPU figures for the same models stand beside them, with their source.

- The mask sources, SAM (ViT-B, ViT-H) and SAM 2.1 (Hiera tiny, small, base-plus, large),
  are read from ``benchmarks/sam.py``'s JSONs (``--sam-json``, one or more runs, each
  row naming its file; they must be this machine's):
  ``gaussdet masks --source sam`` / ``sam2``'s generator on one image, LangSplat's 32x32
  grid, every mask through the predicted-IoU filter (random IoUs are near 0; real SAM
  passes most masks at LaGa's 0.7), the stability filter, NMS and LaGa's rules as they are.
- Qwen2.5-VL-7B, Qwen3-VL-8B (bf16, as ``torch_dtype="auto"`` loads them): one call, the
  image's visual tokens as Qwen's processor makes them, 60 text tokens, 64 new tokens (a
  reply of two boxes). A 7-8B model on this CPU takes minutes a call, so the model is built
  with a few of its layers (its real widths), each layer timed by hooks, and the call is
  the measured rest plus each kind of layer's mean time times the real layer count.
- OWLv2 (base, 960 px), Grounding DINO (tiny, 800x1083), YOLO-World (v8x-worldv2, 640):
  one forward a call, at full depth; YOLO-World through ultralytics' ``predict``.
- SAM 3 (fp32): the vision pass once an image, then each prompt's text, DETR and mask
  decoder pass; the call is the first plus one of the second per prompt.

Processors, tokenizers and box post-processing are not timed (milliseconds against these).

    python benchmarks/cost.py [--only qwen,owlv2,...] \
        [--sam-json benchmarks/results/sam.json benchmarks/results/sam2.json] \
        [--reuse benchmarks/results/cost.json] > benchmarks/results/cost.json

``--reuse FILE`` takes the rows of the models not in ``--only`` from an earlier run's JSON
(this machine's), each marked with where it came from, so that a new ``sam.json`` can be
projected without timing every detector again (``--only ""`` times none).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from benchmarks._common import emit, machine  # noqa: E402

SCENE = {"views": 200, "width": 986, "height": 728, "labels": 10, "sentences": 10}

# Published per-call figures on GPUs (seconds a call), for the projection beside this CPU's.
PUBLISHED = {
    "sam_vit_h": (120.0, "about 2 minutes an image for LangSplat's automatic masks on an A6000 "
                         "(github.com/minghanqin/LangSplat/issues/15); the ViT-H image encoder alone "
                         "~0.15 s on an A100 (segment-anything.com FAQ)"),
    "qwen": (6.5, "6-7 s a 1920x1080 image on one A10, transformers (github.com/QwenLM/Qwen3-VL/issues/1364, "
                  "a user's report)"),
    "grounding-dino": (1 / 8.37, "8.37 FPS, Grounding DINO T (its paper, App. I; "
                                 "github.com/IDEA-Research/GroundingDINO/issues/50)"),
    "yolo-world": (1 / 52.0, "52.0 FPS on a V100, YOLO-World-L (its paper's abstract; the default here is X)"),
    "sam3": (0.088, "~88 ms an image and prompt on an H100 (docs.prodia.com, inference.sam3.segment.v1)"),
}


def _timed(fn, repeat: int = 1):
    fn()  # warm-up: one-time kernel selection and allocation
    t = time.perf_counter()
    for _ in range(repeat):
        out = fn()
    return (time.perf_counter() - t) / repeat, out


MASK_NAMES = {"vit_b": "SAM ViT-B", "vit_l": "SAM ViT-L", "vit_h": "SAM ViT-H"}


def mask_sources(sam_jsons: list[Path]) -> dict:
    """The mask sources' rows from benchmarks/sam.py's JSONs (seconds an image, this machine)."""
    import json

    rows = {}
    for sam_json in sam_jsons:
        for name, row in json.loads(sam_json.read_text())["models"].items():
            key = f"sam_{name}" if name in MASK_NAMES else name
            model = MASK_NAMES.get(name) or f"SAM 2.1 Hiera-{name[5:]}"
            rows[key] = {"model": model, "seconds_per_call": row["seconds_per_image"], "per_prompt_s": 0.0,
                         "calls": "one an image", "dtype": "float32", "from": f"{sam_json.name} (benchmarks/sam.py)"}
    return rows


class _LayerClock:
    """Forward hooks summing each module's wall time (prefill and every decoding step)."""

    def __init__(self, modules: dict[str, list]):
        self.total = {k: 0.0 for k in modules}
        self.count = {k: len(v) for k, v in modules.items()}
        self._start = {}
        for kind, mods in modules.items():
            for m in mods:
                m.register_forward_pre_hook(self._pre)
                m.register_forward_hook(lambda mod, a, o, kind=kind: self._post(mod, kind))

    def _pre(self, mod, args):
        self._start[id(mod)] = time.perf_counter()

    def _post(self, mod, kind):
        self.total[kind] += time.perf_counter() - self._start.pop(id(mod))


def _qwen_call(model, cfg, pixel_values, grid_thw, n_image_tokens: int, text_tokens: int = 60,
               new_tokens: int = 64):
    vocab = cfg.text_config.vocab_size
    text = torch.randint(1000, 100000, (text_tokens,))
    ids = torch.cat([torch.tensor([cfg.vision_start_token_id]), torch.full((n_image_tokens,), cfg.image_token_id),
                     torch.tensor([cfg.vision_end_token_id]), text])[None]
    assert ids.max() < vocab

    def call():
        with torch.no_grad():
            return model.generate(input_ids=ids, attention_mask=torch.ones_like(ids), pixel_values=pixel_values,
                                  image_grid_thw=grid_thw, max_new_tokens=new_tokens, min_new_tokens=new_tokens,
                                  do_sample=False)
    return call


def qwen(version: str) -> dict:
    """One call of Qwen2.5-VL-7B or Qwen3-VL-8B, built with a few layers at real widths."""
    import transformers
    from PIL import Image

    from gaussdet.detect.qwen import smart_resize

    if version == "2.5":
        text = dict(hidden_size=3584, intermediate_size=18944, num_hidden_layers=28, num_attention_heads=28,
                    num_key_value_heads=4, vocab_size=152064, rope_parameters={
                        "rope_type": "default", "rope_theta": 1e6, "mrope_section": [16, 24, 24]})
        vision = dict(depth=32, hidden_size=1280, intermediate_size=3420, num_heads=16, out_hidden_size=3584,
                      patch_size=14, spatial_merge_size=2, temporal_patch_size=2, window_size=112,
                      fullatt_block_indexes=[7, 15, 23, 31])
        built = dict(text_layers=2, vision=dict(depth=8, fullatt_block_indexes=[7]))
        kinds = {"window block": 28, "full-attention block": 4}
        cfg_cls, model_cls, patch, name = "Qwen2_5_VLConfig", "Qwen2_5_VLForConditionalGeneration", 14, \
            "Qwen2.5-VL-7B-Instruct"
    else:
        text = dict(hidden_size=4096, intermediate_size=12288, num_hidden_layers=36, num_attention_heads=32,
                    num_key_value_heads=8, head_dim=128, vocab_size=151936, rope_parameters={
                        "rope_type": "default", "rope_theta": 5e6, "mrope_section": [24, 20, 20],
                        "mrope_interleaved": True})
        vision = dict(depth=27, hidden_size=1152, intermediate_size=4304, num_heads=16, out_hidden_size=4096,
                      patch_size=16, spatial_merge_size=2, temporal_patch_size=2, num_position_embeddings=2304,
                      deepstack_visual_indexes=[8, 16, 24])
        built = dict(text_layers=2, vision=dict(depth=9, deepstack_visual_indexes=[8]))
        kinds = {"block": 27}
        cfg_cls, model_cls, patch, name = "Qwen3VLConfig", "Qwen3VLForConditionalGeneration", 16, \
            "Qwen3-VL-8B-Instruct"
    real = {"text_layers": text["num_hidden_layers"], "vision_blocks": vision["depth"]}
    cfg = getattr(transformers, cfg_cls)(text_config=dict(text, num_hidden_layers=built["text_layers"]),
                                         vision_config=dict(vision, **built["vision"]))
    torch.manual_seed(0)
    model = getattr(transformers, model_cls)._from_config(cfg, dtype=torch.bfloat16).eval()
    h, w = smart_resize(SCENE["height"], SCENE["width"], factor=2 * patch)
    proc = transformers.Qwen2VLImageProcessorPil(patch_size=patch, merge_size=2, temporal_patch_size=2,
                                                 min_pixels=3136, max_pixels=12845056)
    img = Image.fromarray(np.random.default_rng(0).integers(0, 255, (SCENE["height"], SCENE["width"], 3),
                                                            dtype=np.uint8))
    px = proc(images=[img], return_tensors="pt")
    grid = px["image_grid_thw"]
    n_tokens = int(grid.prod()) // 4
    blocks = list(model.model.visual.blocks)
    if version == "2.5":
        full = set(built["vision"]["fullatt_block_indexes"])
        groups = {"window block": [b for i, b in enumerate(blocks) if i not in full],
                  "full-attention block": [b for i, b in enumerate(blocks) if i in full]}
    else:
        groups = {"block": blocks}
    groups["text layer"] = list(model.model.language_model.layers)
    kinds["text layer"] = real["text_layers"]
    call = _qwen_call(model, cfg, px["pixel_values"].to(torch.bfloat16), grid, n_tokens)
    call()  # warm-up
    clock = _LayerClock(groups)
    t = time.perf_counter()
    call()
    measured = time.perf_counter() - t
    layers = sum(clock.total.values())
    per = {k: clock.total[k] / clock.count[k] for k in groups}
    projected = measured - layers + sum(per[k] * kinds[k] for k in groups)
    return {"model": name, "seconds_per_call": round(projected, 1), "per_prompt_s": 0.0,
            "calls": "one an image and prompt", "dtype": "bfloat16",
            "input": {"image": [w, h], "visual_tokens": n_tokens, "text_tokens": 60, "new_tokens": 64},
            "built": {"text_layers": built["text_layers"], "vision_blocks": built["vision"]["depth"]},
            "real": real, "measured_call_s": round(measured, 2),
            "per_layer_s": {k: round(v, 3) for k, v in per.items()},
            "rest_s": round(measured - layers, 2)}


def owlv2() -> dict:
    from transformers import Owlv2Config, Owlv2ForObjectDetection

    cfg = Owlv2Config(vision_config=dict(image_size=960, patch_size=16), text_config=dict(max_position_embeddings=16))
    torch.manual_seed(0)
    model = Owlv2ForObjectDetection(cfg).eval()
    px = torch.rand(1, 3, 960, 960)
    ids = torch.randint(1, 49000, (1, 16))

    def call():
        with torch.no_grad():
            return model(input_ids=ids, attention_mask=torch.ones_like(ids), pixel_values=px)
    s, _ = _timed(call)
    return {"model": "OWLv2 base/16 (960 px)", "seconds_per_call": round(s, 2), "per_prompt_s": 0.0,
            "calls": "one an image and prompt", "dtype": "float32"}


def grounding_dino() -> dict:
    from transformers import GroundingDinoConfig, GroundingDinoForObjectDetection

    torch.manual_seed(0)
    model = GroundingDinoForObjectDetection(GroundingDinoConfig()).eval()  # the defaults are grounding-dino-tiny
    px = torch.rand(1, 3, 800, 1083)  # shortest edge 800, as its processor resizes 986x728
    ids = torch.randint(1000, 30000, (1, 8))

    def call():
        with torch.no_grad():
            return model(pixel_values=px, pixel_mask=torch.ones(1, 800, 1083, dtype=torch.long), input_ids=ids,
                         attention_mask=torch.ones_like(ids), token_type_ids=torch.zeros_like(ids))
    s, _ = _timed(call)
    return {"model": "Grounding DINO tiny (800x1083)", "seconds_per_call": round(s, 2), "per_prompt_s": 0.0,
            "calls": "one an image and prompt", "dtype": "float32"}


def yolo_world() -> dict:
    import os

    os.environ.setdefault("YOLO_OFFLINE", "1")
    from ultralytics import YOLOWorld

    model = YOLOWorld("yolov8x-worldv2.yaml")  # built from its configuration: random weights, its 80 classes
    img = np.random.default_rng(0).integers(0, 255, (SCENE["height"], SCENE["width"], 3), dtype=np.uint8)
    s, _ = _timed(lambda: model.predict(img, imgsz=640, conf=0.08, iou=0.3, device="cpu", verbose=False))
    return {"model": "YOLO-World v8x-worldv2 (640)", "seconds_per_call": round(s, 2), "per_prompt_s": 0.0,
            "calls": "one an image, every prompt (text features made once a run)", "dtype": "float32"}


def sam3() -> dict:
    from transformers import Sam3Config, Sam3Model

    torch.manual_seed(0)
    model = Sam3Model(Sam3Config()).eval()  # the defaults are facebook/sam3's sizes
    size = model.config.vision_config.backbone_config.image_size
    px = torch.rand(1, 3, size, size)
    ids = torch.randint(1, 49000, (1, 32))
    with torch.no_grad():
        s_vision, vision = _timed(lambda: model.get_vision_features(pixel_values=px))

        def prompt():
            return model(vision_embeds=vision, input_ids=ids, attention_mask=torch.ones_like(ids))
        s_prompt, _ = _timed(prompt)
    return {"model": f"SAM 3 ({size} px)", "seconds_per_call": round(s_vision, 2), "per_prompt_s": round(s_prompt, 2),
            "calls": "one an image, every prompt (a vision pass, then a decoder pass a prompt)", "dtype": "float32"}


MEASURES = {"qwen": lambda: qwen("2.5"),
            "qwen3": lambda: qwen("3"), "owlv2": owlv2, "grounding-dino": grounding_dino, "yolo-world": yolo_world,
            "sam3": sam3}


def _committed(path: Path) -> str:
    """``path`` and the commit that last wrote it (what a reused row was measured at)."""
    import subprocess

    try:
        sha = subprocess.run(["git", "log", "-1", "--format=%h", "--", path.name], cwd=path.parent,
                             capture_output=True, text=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        sha = ""
    return f"{path.name} at {sha}" if sha else path.name


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--only", default=",".join(MEASURES))
    ap.add_argument("--sam-json", nargs="+", default=[str(Path(__file__).parent / "results" / n)
                                                      for n in ("sam.json", "sam2.json")])
    ap.add_argument("--reuse", help="an earlier cost.json: the rows of the models not in --only")
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    rows = mask_sources([Path(x) for x in a.sam_json])
    only = [k for k in a.only.split(",") if k]
    if a.reuse:
        import json

        earlier = json.loads(Path(a.reuse).read_text())["per_call"]
        where = _committed(Path(a.reuse))
        for key in MEASURES:
            if key not in only and key in earlier:
                rows[key] = dict(earlier[key], reused_from=earlier[key].get("reused_from", where))
    for key in only:
        print(f"cost: {key}", file=sys.stderr)
        rows[key] = MEASURES[key]()
    v, prompts = SCENE["views"], SCENE["labels"] + SCENE["sentences"]
    table = {}
    for key, row in rows.items():
        per_prompt = "prompt" in row["calls"].split(",")[0]
        p = {"calls": v * prompts if per_prompt else v}
        p["cpu_hours"] = round((p["calls"] * row["seconds_per_call"]
                                + (0 if per_prompt else v * prompts * row["per_prompt_s"])) / 3600, 2)
        if key.startswith(("sam_", "sam2_")):  # a mask source: one call an image
            p = {"calls": v, "cpu_hours": round(v * row["seconds_per_call"] / 3600, 2)}
        if key in PUBLISHED:
            gpu_s, source = PUBLISHED[key]
            gpu_calls = v * prompts if key == "sam3" else p["calls"]  # the published SAM 3 figure is per prompt
            p["gpu_hours_published"] = round(gpu_calls * gpu_s / 3600, 3)
            p["gpu_source"] = source
        table[key] = p
    emit({"benchmark": "cost", "machine": machine(), "scene": SCENE,
          "weights": "random, at each model's real size", "per_call": rows, "projection": table})


if __name__ == "__main__":
    main()
