"""What a run's model calls will cost, said before the first one (the plan line).

A run's cost is its model calls: one mask-source call an image, and for the detector one
call an image and prompt (Qwen-VL, OWLv2, Grounding DINO) or one an image for all its
prompts (YOLO-World; SAM 3, whose decoder then runs once a prompt). The seconds a call
below were measured by ``benchmarks/cost.py`` on the project's 2-core CPU with random
weights at each model's real size, at a LeRF frame's size (``benchmarks/results/cost.json``;
a test keeps this table equal to it). A GPU is tens to thousands of times faster: the
published GPU figures are in that JSON and in docs/benchmarks.md.
"""

from __future__ import annotations

from dataclasses import dataclass

from gaussdet.masks.sam2 import sam2_size

CPU = "a 2-core CPU"  # what the seconds below were measured on


@dataclass(frozen=True)
class CallCost:
    """One model call on the 2-core CPU: ``seconds`` a call, ``per_prompt`` more for each
    prompt in it; ``per_prompt_calls``: one call a prompt, or one for all an image's prompts."""

    model: str
    seconds: float
    per_prompt: float = 0.0
    per_prompt_calls: bool = True

    def calls(self, images: int, prompts: int) -> int:
        return images * prompts if self.per_prompt_calls else images

    def total(self, images: int, prompts: int) -> float:
        """Seconds for ``images`` images and ``prompts`` prompts each."""
        return self.calls(images, prompts) * self.seconds + images * prompts * self.per_prompt


# benchmarks/results/cost.json, "per_call" (SAM and SAM 2: LangSplat's 32x32 grid, every mask
# through the predicted-IoU filter; Qwen: ~900 visual tokens, 60 text tokens, 64 new ones, bf16)
MASK_CALLS: dict[str, CallCost] = {
    "sam_vit_b": CallCost("SAM ViT-B", 26.7, per_prompt_calls=False),
    "sam_vit_h": CallCost("SAM ViT-H", 69.1, per_prompt_calls=False),
    "sam2_tiny": CallCost("SAM 2.1 Hiera-tiny", 166.8, per_prompt_calls=False),
    "sam2_small": CallCost("SAM 2.1 Hiera-small", 131.1, per_prompt_calls=False),
    "sam2_base-plus": CallCost("SAM 2.1 Hiera-base-plus", 133.0, per_prompt_calls=False),
    "sam2_large": CallCost("SAM 2.1 Hiera-large", 168.1, per_prompt_calls=False),
}
DETECTOR_CALLS: dict[str, CallCost] = {
    "qwen": CallCost("Qwen2.5-VL-7B-Instruct", 66.8),
    "qwen3": CallCost("Qwen3-VL-8B-Instruct", 69.2),
    "owlv2": CallCost("OWLv2 base/16 (960 px)", 5.72),
    "grounding-dino": CallCost("Grounding DINO tiny (800x1083)", 7.52),
    "yolo-world": CallCost("YOLO-World v8x-worldv2 (640)", 0.98, per_prompt_calls=False),
    "sam3": CallCost("SAM 3 (1008 px)", 53.08, 4.45, per_prompt_calls=False),
}


def mask_cost(source: str | None, model_type: str, checkpoint: str | None = None) -> CallCost | None:
    """The cost of a mask-source call (None: not a model, or not measured). SAM: its
    ``model_type``; SAM 2: the size its model name says (``...-hiera-large``)."""
    if source == "sam":
        return MASK_CALLS.get(f"sam_{model_type}")
    if source == "sam2":
        return MASK_CALLS.get(f"sam2_{sam2_size(checkpoint)}")
    return None


def detector_cost(name: str | None) -> CallCost | None:
    """The cost of a detector call (None: simulated, an endpoint's server, or not measured)."""
    return DETECTOR_CALLS.get(name or "")


def duration(seconds: float) -> str:
    """``seconds`` as a person reads it: 40 s, 12 min, 3.4 h, 2.1 days."""
    if seconds < 90:
        return f"{seconds:.0f} s"
    if seconds < 90 * 60:
        return f"{seconds / 60:.0f} min"
    if seconds < 48 * 3600:
        return f"{seconds / 3600:.1f} h"
    return f"{seconds / 86400:.1f} days"
