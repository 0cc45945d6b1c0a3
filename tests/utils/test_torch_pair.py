import re
from pathlib import Path

import pytest

from gaussdet.utils.torch_pair import pair_problem, paired_torchvision

ROOT = Path(__file__).resolve().parents[2]


def test_paired_series():
    assert paired_torchvision("2.13.0+cpu") == "0.28"
    assert paired_torchvision("2.14.1") == "0.29"
    assert paired_torchvision("1.13.1") is None


def test_mismatch_is_one_line_naming_the_pair():
    msg = pair_problem("2.13.0+cpu", "0.29.1")
    assert "0.29.1" in msg and "2.13.0+cpu" in msg and "0.28" in msg and "\n" not in msg
    assert "CPU-only build" in pair_problem("2.13.0+cpu", "0.28.0")  # right series, wrong build
    assert pair_problem("2.14.1", "0.29.1") is None
    assert pair_problem("2.14.1+cu126", "0.29.1+cu126") is None


@pytest.mark.parametrize("path", sorted((ROOT / "constraints").glob("torch-*.txt")), ids=lambda p: p.name)
def test_constraint_files_pin_a_pair(path):
    pins = dict(re.findall(r"^(torch|torchvision)==(\S+)$", path.read_text(), re.M))
    assert set(pins) == {"torch", "torchvision"}
    assert pair_problem(pins["torch"], pins["torchvision"]) is None
    assert path.name == f"torch-{'.'.join(pins['torch'].split('.')[:2])}.txt"


@pytest.mark.models
def test_installed_pair_imports():
    """The models stage installs through constraints/torch-2.14.txt: the pair must import."""
    import torch
    import torchvision

    assert pair_problem() is None
    boxes = torch.tensor([[0.0, 0, 10, 10], [1, 1, 10, 10], [20, 20, 30, 30]])
    assert torchvision.ops.nms(boxes, torch.tensor([0.9, 0.8, 0.7]), 0.5).tolist() == [0, 2]


def test_loader_turns_a_broken_torchvision_into_one_line():
    pytest.importorskip("transformers")
    from gaussdet.errors import GaussDetError
    from gaussdet.utils.hf import load_pretrained

    def load():
        raise RuntimeError("operator torchvision::nms does not exist")

    with pytest.raises(GaussDetError, match="torchvision") as e:
        load_pretrained("Qwen2.5-VL", "tiny", load)
    assert "\n" not in str(e.value)

    def other():
        raise RuntimeError("CUDA out of memory")

    with pytest.raises(RuntimeError, match="out of memory"):  # not ours to reword
        load_pretrained("Qwen2.5-VL", "tiny", other)
