"""Answers to texts the scene does not hold: an empty selection that says why, the same
from `gaussdet run`, `gaussdet query` and the API (#38)."""

import json

import numpy as np
import pytest

from gaussdet.cli import main
from gaussdet.pipeline import Pipeline
from tests.helpers import tiny_synth_scene


@pytest.fixture(scope="module")
def run_with_giraffe(tmp_path_factory):
    """A run whose label space holds 'giraffe', of which the detection file has no box."""
    root = tmp_path_factory.mktemp("absent")
    sc, gt, ids = tiny_synth_scene(root, seed=6)
    labels = gt["object_categories"]
    dets = root / "dets.json"
    assert main(["detect", str(sc), "--detector", "simulated", "--prompts", ";".join(labels), "--out", str(dets)]) == 0
    coco = json.loads(dets.read_text())
    coco["categories"].append({"id": max(c["id"] for c in coco["categories"]) + 1, "name": "giraffe"})
    dets.write_text(json.dumps(coco))
    return {"scene": sc, "ids": ids, "dets": dets, "labels": labels, "out": root / "out"}


def _reason_line(text: str, name: str) -> str:
    lines = [ln.strip() for ln in text.splitlines() if ln.strip().startswith(f"{name}: ")]
    assert len(lines) == 1, text
    return lines[0]


def test_run_query_and_api_answer_an_absent_label_alike(run_with_giraffe, capsys):
    r = run_with_giraffe
    capsys.readouterr()
    assert main(["run", str(r["scene"]), "--out", str(r["out"]), "--groups", str(r["ids"]), "--detections",
                 str(r["dets"]), "--labels", ";".join(r["labels"] + ["giraffe"])]) == 0
    run_line = _reason_line(capsys.readouterr().out, "giraffe")
    assert run_line.startswith("giraffe: nothing in this scene supports it; best group 0.00 < 0.95"), run_line
    assert main(["query", str(r["out"]), "giraffe", r["labels"][0]]) == 0
    out = capsys.readouterr()
    assert _reason_line(out.out, "giraffe") == run_line and "error" not in out.err
    assert "Gaussians selected" in _reason_line(out.out, r["labels"][0])  # an absent query blocks no other
    sel = Pipeline.open(r["out"]).query("giraffe")
    assert sel.empty and not sel.gaussians.any() and f"giraffe: {sel.reason}" == run_line
    present = Pipeline.open(r["out"]).query(r["labels"][0])
    assert not present.empty and present.reason is None


def test_query_remove_refuses_to_write_over_an_input(run_with_giraffe, capsys):
    """#42: the run's own scene file given as --out of --remove is refused, untouched."""
    r = run_with_giraffe
    if not (r["out"] / "run.json").is_file():
        assert main(["run", str(r["scene"]), "--out", str(r["out"]), "--groups", str(r["ids"]), "--detections",
                     str(r["dets"]), "--labels", ";".join(r["labels"])]) == 0
    pipe = Pipeline.open(r["out"])
    ply = pipe.scene.ply_path
    before = ply.read_bytes()
    capsys.readouterr()
    assert main(["query", str(r["out"]), r["labels"][0], "--remove", "--out", str(ply)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "input of this run" in err and str(ply) in err
    assert ply.read_bytes() == before
    with pytest.raises(Exception, match="input of this run"):
        pipe.query(r["labels"][0]).save(ply, remove=True)


def test_a_multi_target_sentence_selects_every_target(tmp_path, capsys):
    """#38: with --count-objects, "both X" / "all the X" selects every object it names (the
    simulated referring detector boxes each visible target, and every one of its groups
    passes) and "the X" one of them."""
    import numpy as np

    from gaussdet.query.targets import parse_targets, plural_label
    from gaussdet.synth.scene import make_scene
    from gaussdet.synth.write import write_scene

    sc = tmp_path / "scene"
    write_scene(make_scene("tiny", seed=0), sc, progress=False)
    gt = json.loads((sc / "gt" / "scene.json").read_text())
    multi = next(g for g in gt["generalized"] if g["kind"] == "multi")
    assert parse_targets(multi["sentence"], gt["object_categories"]).several
    inst = np.load(sc / "gt" / "gaussians.npz")["instance_ids"]
    ids = tmp_path / "ids.npy"
    np.save(ids, np.where(inst >= 0, inst, inst.max() + 1))
    out = tmp_path / "out"
    assert main(["run", str(sc), "--out", str(out), "--groups", str(ids), "--mask-source", "simulated", "--detector",
                 "simulated", "--labels", ";".join(gt["object_categories"]), "--referring", multi["sentence"],
                 "--output-views", gt["eval_frames"][0], "--count-objects"]) == 0  # an option, off by default
    sel = Pipeline.open(out).query(multi["sentence"])
    assert not sel.empty
    hit = [t for t in multi["instances"] if sel.gaussians[inst == t].mean() > 0.5]
    assert hit == multi["instances"], (hit, multi)
    assert sel.gaussians[~np.isin(inst, multi["instances"])].mean() < 0.05
    # the same evidence asked for one object selects one of them, the rest untouched
    pipe = Pipeline.open(out)
    head = parse_targets(multi["sentence"], gt["object_categories"]).head
    votes = pipe.vasd(pipe.vasd_stats(), pipe.prompt_detections(multi["sentence"]))
    one = pipe.score(f"the {head}", votes, 1)
    hit = [t for t in multi["instances"] if one.selected[inst == t].mean() > 0.5]
    assert len(hit) == 1, (hit, multi)
    assert one.selected[~np.isin(inst, hit)].mean() < 0.05
    assert pipe.score(f"all the {plural_label(head)}", votes, 1).selected.sum() == sel.gaussians.sum()


def test_a_label_answered_on_a_run_of_another_vasd_setting_uses_its_own_vasd(run_with_giraffe, monkeypatch):
    """The label space's VASD kept in OUT is read back only by a pipeline of the setting
    and detections it was made with: another setting (here no SBR) makes its own."""
    from dataclasses import replace

    from gaussdet.pipeline import stages

    r = run_with_giraffe
    if not (r["out"] / "run.json").is_file():
        assert main(["run", str(r["scene"]), "--out", str(r["out"]), "--groups", str(r["ids"]), "--detections",
                     str(r["dets"]), "--labels", ";".join(r["labels"])]) == 0
    run = Pipeline.open(r["out"])

    def ensembles(pipe):
        return [v.ensemble for v in pipe.label_vasd().values()]

    kept = ensembles(run)
    made = []
    real = stages.vasd_from_stats
    monkeypatch.setattr(stages, "vasd_from_stats", lambda *a, **k: made.append(1) or real(*a, **k))
    assert all(np.array_equal(a, b) for a, b in zip(ensembles(Pipeline.open(r["out"])), kept)) and not made  # read

    cfg = replace(run.config, vasd=replace(run.config.vasd, sbr=False))
    other = Pipeline(run.scene, cfg, r["out"], progress=False, record=False)
    got = ensembles(other)
    assert made and all(np.allclose(a, b) for a, b in
                        zip(got, ensembles(Pipeline(run.scene, cfg, r["out"] / "fresh", progress=False, record=False))))
    assert not all(np.allclose(a, b) for a, b in zip(got, kept))
