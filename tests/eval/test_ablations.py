"""Ablation variants are configurations derived from a run's (gaussdet.eval.ablations)."""

import pytest

from gaussdet.config import DetectorConfig, RunConfig
from gaussdet.errors import GaussDetError
from gaussdet.eval.ablations import variant_config

BASE = RunConfig(labels=("mug", "bowl"), detector=DetectorConfig(name="simulated"))


def test_presence_and_refine_variants():
    assert variant_config(BASE, "presence-0.5").query.presence_threshold == 0.5
    assert variant_config(BASE, "presence-0.5").query.threshold == BASE.query.threshold  # only "not here" moves
    r = variant_config(BASE, "gaussdet+refine-masks")
    assert (r.detector.refine_masks, r.vasd.label_maps) == ("simulated", "masks")  # simulated detections
    real = RunConfig(labels=("mug",), detector=DetectorConfig(name="owlv2"))
    assert variant_config(real, "gaussdet+refine-masks").detector.refine_masks == "sam2"
    back = variant_config(r, "no-label-masks")  # boxes: nothing refined to masks either
    assert (back.detector.refine_masks, back.vasd.label_maps) == ("off", "boxes")
    paper = variant_config(BASE, "refine-masks")  # alone: on the paper's setting
    assert paper.preset == "paper" and paper.detector.refine_masks == "simulated"
    assert variant_config(BASE, "gaussdet+label-nms").vasd.label_nms == 0.5
    nms = variant_config(BASE, "label-nms-0.7")  # alone: on the paper's setting
    assert nms.preset == "paper" and nms.vasd.label_nms == 0.7
    with pytest.raises(GaussDetError, match="unknown ablation variant"):
        variant_config(BASE, "presence")


def test_repair_guard_variants():
    base = RunConfig(labels=["a"], queries=["a"])
    v = variant_config(base, "gaussdet+repair-cross-0.3")
    assert v.vasd.repair.max_cross == 0.3 and v.vasd.repair.min_coherence == base.vasd.repair.min_coherence
    assert variant_config(base, "repair-share-0.6").vasd.repair.min_share == 0.6  # the paper setting + repair
    assert variant_config(base, "repair-share-0.6").vasd.occlusion_aware == base.paper().vasd.occlusion_aware
