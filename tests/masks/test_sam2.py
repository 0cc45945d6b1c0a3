"""SAM 2's mask source without the model: names, and what it needs said in one line."""

import importlib.util

import pytest

from gaussdet.cli import main
from gaussdet.errors import GaussDetError
from gaussdet.masks.sam2 import check_sam2, sam2_size
from tests.helpers import tiny_synth_scene


def test_sizes_read_from_model_names():
    assert [sam2_size(n) for n in (None, "facebook/sam2.1-hiera-large", "facebook/sam2-hiera-base-plus",
                                   "/models/sam2.1_hiera_small", "facebook/sam2.1-hiera-tiny", "sam2_hiera_b+",
                                   "my/segmenter")] == ["large", "large", "base-plus", "small", "tiny", "base-plus",
                                                        None]


def test_a_missing_model_folder_or_package_is_one_line(tmp_path, capsys):
    have = all(importlib.util.find_spec(m) for m in ("transformers", "torchvision"))
    with pytest.raises(GaussDetError, match="folder not found" if have else "SAM 2 masks need"):
        check_sam2(str(tmp_path / "no_such_model"))
    sc, gt, _ = tiny_synth_scene(tmp_path, seed=3)
    assert main(["run", str(sc), "--out", str(tmp_path / "out"), "--labels", gt["object_categories"][0],
                 "--mask-source", "sam2", "--checkpoint", str(tmp_path / "no_such_model"),
                 "--detector", "simulated"]) == 2
    err = capsys.readouterr().err
    assert "SAM 2" in err and err.count("\n") == 1 and "Traceback" not in err
