"""The Python API, in-process: the README's example, in-memory scenes, configs."""

import json
import re
from pathlib import Path

import numpy as np
import pytest

import gaussdet
from gaussdet.config import RunConfig
from gaussdet.synth.scene import make_scene
from gaussdet.synth.write import write_scene

README = Path(__file__).resolve().parents[1] / "README.md"


@pytest.fixture(scope="module")
def scene_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("api_scene")
    write_scene(make_scene("tiny", seed=5), out, progress=False)
    return out


def test_readme_python_example_runs(scene_dir, tmp_path, monkeypatch):
    """The README's Python section, executed as written (on the tiny synthetic scene)."""
    block = re.search(r"## Python API.*?```python\n(.*?)```", README.read_text(), re.S).group(1)
    monkeypatch.chdir(tmp_path)
    ns = {"SCENE": str(scene_dir)}
    exec(compile(block.replace('"output/garden"', "SCENE"), "README.md", "exec"), ns)
    sel = ns["sel"]
    assert isinstance(sel, gaussdet.Selection) and sel.gaussians.dtype == bool and sel.gaussians.any()
    assert (tmp_path / "vase.ply").is_file()
    rest = gaussdet.read_gaussians(tmp_path / "without_vase.spz")
    assert len(rest) == len(ns["scene"].gaussians) - int(sel.gaussians.sum())
    mask = ns["mask"]
    assert mask.dtype == bool and mask.shape == (ns["scene"].cameras[0].height, ns["scene"].cameras[0].width)


def test_in_memory_scene_with_groups_and_detections(scene_dir, tmp_path):
    """No files for the scene: a GaussianModel and cameras, groups and detections in memory."""
    disk = gaussdet.open_scene(scene_dir)
    mem = gaussdet.Scene(disk.gaussians, disk.cameras)  # no root, no PLY path
    inst = np.load(scene_dir / "gt" / "gaussians.npz")["instance_ids"]
    gt = json.loads((scene_dir / "gt" / "scene.json").read_text())
    cat = gt["object_categories"][0]
    from gaussdet.synth.sources import simulated_detections

    det = simulated_detections(scene_dir, [cat], seed=0)
    cfg = gaussdet.RunConfig(labels=[cat])
    run = gaussdet.Pipeline(mem, cfg, tmp_path / "o", groups=np.where(inst >= 0, inst, inst.max() + 1),
                            detections=det, progress=False, log=lambda *a: None)
    res = run.run()
    want = np.isin(inst, [o["instance"] for o in gt["objects"] if o["category"] == cat])
    got = res.results[cat].selected
    assert (got & want).sum() / (got | want).sum() > 0.5
    assert json.loads((tmp_path / "o" / "run.json").read_text())["scene"] is None
    with pytest.raises(gaussdet.GaussDetError, match="given in memory"):
        gaussdet.Pipeline.open(tmp_path / "o")


def test_run_config_round_trips_exactly(tmp_path):
    cfg = RunConfig(labels=("a", "b"), queries=("a",), referring=("the a on b",), views=("v1",),
                    scene=gaussdet.SceneConfig("s", downscale=2, drop_invalid=True),
                    masks=gaussdet.MaskConfig(source="sam", checkpoint="x.pth"),
                    grouping=gaussdet.GroupingConfig(method="kmeans", k=9,
                                                     features=gaussdet.FeatureConfig(iterations=7, single_level=True)),
                    detector=gaussdet.DetectorConfig(name="qwen-openai", endpoint="http://h:1/v1", api_key="SECRET",
                                                     timeout=5, retries=0),
                    vasd=gaussdet.VASDConfig(ks=(20, 0), sbr=False), query=gaussdet.QueryConfig(topk=20),
                    label_assignment="bbox", seed=3)
    cfg.save(tmp_path / "run.json")
    assert "SECRET" not in (tmp_path / "run.json").read_text()  # the API key is never written
    back = RunConfig.load(tmp_path / "run.json")
    assert back == RunConfig.from_dict(cfg.to_dict())
    assert back.to_dict() == cfg.to_dict() and back.grouping.features.iterations == 7 and back.vasd.ks == (20, 0)


@pytest.mark.parametrize("kw, msg", [
    ({"labels": []}, "label space is empty"),
    ({"labels": ["a", "a"]}, "twice"),
    ({"labels": ["a"], "queries": ["b"]}, "not in the label space"),
    ({"labels": ["a"], "label_assignment": "x"}, "label_assignment"),
    ({"labels": "a;b"}, "list of texts"),
])
def test_run_config_validates(kw, msg):
    with pytest.raises(gaussdet.ConfigError, match=msg):
        RunConfig(**kw)


@pytest.mark.parametrize("build, msg", [
    (lambda: gaussdet.VASDConfig(ks=()), "ks must be non-empty"),
    (lambda: gaussdet.QueryConfig(score_norm="mean"), "score_norm"),
    (lambda: gaussdet.GroupingConfig(method="dbscan"), "unknown grouping method"),
    (lambda: gaussdet.DetectorConfig(name="yolo-v99"), "unknown detector"),
    (lambda: gaussdet.DetectorConfig(name="qwen-openai", timeout=0), "timeout"),
    (lambda: gaussdet.MaskConfig(source="sam9"), "unknown mask source"),
    (lambda: gaussdet.SceneConfig("s", downscale=0), "downscale"),
    (lambda: RunConfig.from_dict({"labels": ["a"], "vasd": {"kz": [1]}}), "unknown option 'config.vasd.kz'"),
])
def test_stage_configs_validate(build, msg):
    with pytest.raises(gaussdet.ConfigError, match=msg):
        build()


def test_device_auto_is_the_cpu_here_and_cpu_runs(scene_dir, tmp_path):
    import torch

    from gaussdet.sources import resolve_device

    assert resolve_device("auto") == torch.device("cuda" if torch.cuda.is_available() else "cpu")
    assert resolve_device("cpu") == torch.device("cpu")
    inst = np.load(scene_dir / "gt" / "gaussians.npz")["instance_ids"]
    gt = json.loads((scene_dir / "gt" / "scene.json").read_text())
    cfg = gaussdet.RunConfig(labels=gt["object_categories"], detector=gaussdet.DetectorConfig(name="simulated"),
                             views=(gt["eval_frames"][0],), device="cpu")
    run = gaussdet.Pipeline(gaussdet.open_scene(scene_dir), cfg, tmp_path / "o", groups=np.maximum(inst, 0),
                            progress=False, log=lambda *a: None)
    assert run.scene_tensors.means.device.type == "cpu"
    res = run.run()
    assert json.loads((tmp_path / "o" / "run.json").read_text())["device"] == "cpu"
    assert any(r.selected.any() for r in res.results.values())


def test_defaults_are_the_best_measured_and_paper_is_one_flag():
    from gaussdet.cli import build_parser, run_config
    from gaussdet.config import RunConfig

    base = ["run", "scene", "--out", "o", "--labels", "a;b"]
    d = run_config(build_parser().parse_args(base))
    assert d.preset == "default" and d.vasd.occlusion_aware and d.vasd.repair is not None
    # the referring prior and the view transfer are off: they fail the worst-case rule on the calibrated preset
    assert d.query.referring_prior == "off" and d.query.view_neighbors == 12 and not d.query.view_transfer
    p = run_config(build_parser().parse_args([*base, "--paper"]))
    assert p.preset == "paper" and not p.vasd.occlusion_aware and p.vasd.repair is None
    assert p.query.referring_prior == "off" and p.query.view_neighbors == 0 and not p.query.view_transfer
    assert run_config(build_parser().parse_args([*base, "--view-transfer"])).query.view_transfer
    assert run_config(build_parser().parse_args([*base, "--referring-prior", "gate"])).query.referring_prior == "gate"
    assert not d.query.count_objects and not p.query.count_objects  # off, as the worst-case rule has it
    assert run_config(build_parser().parse_args([*base, "--count-objects"])).query.count_objects
    assert run_config(build_parser().parse_args([*base, "--paper", "--count-objects"])).query.count_objects
    assert d.vasd.label_nms is None and p.vasd.label_nms is None  # an option: with it on, group repair fails the rule
    assert run_config(build_parser().parse_args([*base, "--label-nms", "0.3"])).vasd.label_nms == 0.3
    assert run_config(build_parser().parse_args([*base, "--label-nms", "off"])).vasd.label_nms is None
    assert p.vasd.ks == d.vasd.ks and p.vasd.significance_threshold == 0.2  # the paper's ensemble and thresholds
    assert d.grouping.cluster.vote_candidates == 2 and p.grouping.cluster.vote_candidates == 1
    assert d.grouping.file_tag == "" and p.grouping.file_tag == "_nearest"
    votes = run_config(build_parser().parse_args([*base, "--paper", "--vote-candidates", "2"]))
    assert votes.grouping.cluster.vote_candidates == 2 and votes.grouping.file_tag == "" and votes.vasd.repair is None
    mixed = run_config(build_parser().parse_args([*base, "--paper", "--repair", "--view-neighbors", "3"]))
    assert mixed.vasd.repair is not None and mixed.query.view_neighbors == 3 and not mixed.vasd.occlusion_aware
    off = run_config(build_parser().parse_args([*base, "--no-repair", "--significance", "isolated",
                                                "--referring-prior", "off"]))
    assert off.vasd.repair is None and not off.vasd.occlusion_aware and off.query.referring_prior == "off"
    for c in (d, p, mixed, off):  # run.json keeps exactly what ran
        assert RunConfig.from_dict(c.to_dict()) == c
    assert RunConfig.from_dict(d.to_dict()).paper() == p.paper()


def test_a_run_json_from_before_the_presets_keeps_what_it_ran(tmp_path):
    import json

    from gaussdet.config import RunConfig

    d = RunConfig(labels=("a",)).paper().to_dict()
    del d["preset"], d["vasd"]["repair"], d["query"]["referring_prior"], d["query"]["view_neighbors"]
    (tmp_path / "run.json").write_text(json.dumps(d))
    c = RunConfig.load(tmp_path / "run.json")
    assert c.vasd.repair is None and c.query.referring_prior == "off" and c.query.view_neighbors == 0


def test_a_run_json_from_before_the_view_transfer_keeps_what_it_ran(tmp_path):
    import json

    from gaussdet.config import RunConfig

    d = RunConfig(labels=("a",)).chosen(view_transfer=True, count_objects=True).to_dict()
    assert d["query"]["view_transfer"] is True and d["query"]["count_objects"] is True
    del d["query"]["view_transfer"], d["query"]["count_objects"]
    (tmp_path / "run.json").write_text(json.dumps(d))
    c = RunConfig.load(tmp_path / "run.json")
    assert not c.query.view_transfer and c.query.view_neighbors == 12
    assert not c.query.count_objects  # nor from before a sentence kept as many objects as it names


def test_a_run_json_from_before_the_left_out_views_fed_grouping_keeps_what_it_ran(tmp_path):
    import json

    from gaussdet.config import RunConfig

    d = RunConfig(labels=("a",), model_views=4).to_dict()
    assert d["grouping"]["feature_views"] == "all"
    (tmp_path / "new.json").write_text(json.dumps(d))
    assert RunConfig.load(tmp_path / "new.json").grouping.feature_views == "all"
    del d["grouping"]["feature_views"]
    (tmp_path / "run.json").write_text(json.dumps(d))
    assert RunConfig.load(tmp_path / "run.json").grouping.feature_views == "model"


def test_repair_coherence_flag_and_a_run_json_from_before_the_guard(tmp_path):
    """#26: the coherence guard is on by default, set or turned off with one flag, and a
    run.json written before it keeps the repair it ran (no guard)."""
    import json

    from gaussdet.cli import build_parser, run_config
    from gaussdet.config import RunConfig

    base = ["run", "scene", "--out", "o", "--labels", "a;b"]
    assert run_config(build_parser().parse_args(base)).vasd.repair.min_coherence == 0.6
    assert run_config(build_parser().parse_args([*base, "--repair-coherence", "0"])).vasd.repair.min_coherence == 0.0
    assert run_config(build_parser().parse_args([*base, "--no-repair", "--repair-coherence", "0.3"])).vasd.repair is None
    assert run_config(build_parser().parse_args(base)).vasd.repair.max_misread == 1.0  # the misread guard: off
    assert run_config(build_parser().parse_args([*base, "--repair-misread", "0.4"])).vasd.repair.max_misread == 0.4
    d = RunConfig(labels=("a",)).to_dict()
    del d["vasd"]["repair"]["min_coherence"], d["vasd"]["repair"]["min_share"]
    (tmp_path / "run.json").write_text(json.dumps(d))
    assert RunConfig.load(tmp_path / "run.json").vasd.repair.min_coherence == 0.0


def test_a_run_json_from_before_the_mask_votes_keeps_the_nearest_centre(tmp_path):
    import json

    from gaussdet.config import RunConfig

    d = RunConfig(labels=("a",)).to_dict()
    del d["grouping"]["cluster"]["vote_candidates"]
    (tmp_path / "run.json").write_text(json.dumps(d))
    assert RunConfig.load(tmp_path / "run.json").grouping.cluster.vote_candidates == 1
    assert RunConfig.from_dict(RunConfig(labels=("a",)).to_dict()).grouping.cluster.vote_candidates == 2
