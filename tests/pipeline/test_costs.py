import json
from pathlib import Path

import pytest

from gaussdet.detect.registry import DETECTORS
from gaussdet.pipeline.costs import DETECTOR_CALLS, MASK_CALLS, CallCost, detector_cost, duration, mask_cost

COST_JSON = Path(__file__).resolve().parents[2] / "benchmarks" / "results" / "cost.json"


def test_the_cost_table_is_what_benchmarks_cost_measured():
    """#41: the plan line's seconds a call are benchmarks/cost.py's, not numbers typed apart."""
    per_call = json.loads(COST_JSON.read_text())["per_call"]
    table = {**MASK_CALLS, **DETECTOR_CALLS}
    assert set(table) == set(per_call)
    for key, cost in table.items():
        row = per_call[key]
        assert (cost.model, cost.seconds, cost.per_prompt) == (row["model"], row["seconds_per_call"],
                                                               row["per_prompt_s"]), key
        assert cost.per_prompt_calls == row["calls"].startswith("one an image and prompt"), key
    assert set(DETECTOR_CALLS) <= set(DETECTORS)


def test_call_counts_and_durations():
    per_prompt, per_image = CallCost("a", 2.0), CallCost("b", 10.0, 0.5, per_prompt_calls=False)
    assert (per_prompt.calls(200, 20), per_prompt.total(200, 20)) == (4000, 8000.0)
    assert (per_image.calls(200, 20), per_image.total(200, 20)) == (200, 200 * 10.0 + 4000 * 0.5)
    assert [duration(s) for s in (40, 720, 3.4 * 3600, 3 * 86400)] == ["40 s", "12 min", "3.4 h", "3.0 days"]
    assert mask_cost("sam", "vit_b") is MASK_CALLS["sam_vit_b"] and mask_cost("simulated", "vit_b") is None
    assert mask_cost("sam2", "vit_h", None) is MASK_CALLS["sam2_large"]  # the default, facebook/sam2.1-hiera-large
    assert mask_cost("sam2", "vit_h", "facebook/sam2.1-hiera-tiny") is MASK_CALLS["sam2_tiny"]
    assert detector_cost("simulated") is None and detector_cost(None) is None


@pytest.mark.parametrize("name", ["qwen-openai", "qwen3-openai"])
def test_an_endpoint_is_not_priced_here(name):
    assert detector_cost(name) is None  # its server's hardware is not this machine
