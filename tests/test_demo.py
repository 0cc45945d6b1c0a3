"""The README's main job, `gaussdet demo`, end to end on the tiny preset (two variants)."""

import json

from gaussdet.demo import run_demo


def test_demo_writes_its_report(tmp_path):
    out = run_demo(tmp_path / "demo", preset="tiny", seed=5, variants=("gaussdet", "paper", "no-sbr"))
    text = (out / "report.md").read_text()
    assert "SIMULATED" in text and "SBR" in text and "ReferSplat-compatible" in text
    for f in ("queries.png", "vasd.png"):
        assert (out / "figures" / f).stat().st_size > 1000
    rep = json.loads((out / "report.json").read_text())
    assert rep["simulated_sources"] is True and set(rep["variants"]) == {"gaussdet", "paper", "no-sbr"}
    g, paper = rep["variants"]["gaussdet"], rep["variants"]["paper"]
    assert 0.5 < g["lerf_ovs_miou"] <= 1.0
    assert paper["lerf_ovs_miou"] > rep["variants"]["no-sbr"]["lerf_ovs_miou"]  # the paper's ordering
    assert "the paper's setting (--paper)" in text
    # the groups against the ground truth, before and after repair, in the report
    assert "## Instance groups against the ground truth" in text
    for lv, q in rep["groups"].items():
        for tag in ("before", "after"):
            p = q[tag]["median_object_group_purity"]  # None: no group has an object for its majority
            assert (p is None or 0 < p <= 1) and 0 < q[tag]["mean_object_best_match_iou"] <= 1
            assert (p is None) == (q[tag]["object_groups"] == 0)
        assert q["after"]["groups"] >= q["before"]["groups"]
