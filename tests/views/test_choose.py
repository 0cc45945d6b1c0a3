"""The views stage: choosing the views SAM and the detector see, and a run that reads
nothing outside them."""

import json
import shutil

import numpy as np
import pytest

from gaussdet.cli import main
from gaussdet.errors import ConfigError, GaussDetError
from gaussdet.io.scene import open_scene
from gaussdet.render.view import scene_tensors
from gaussdet.views import ViewSelection, ViewsConfig, choose_views
from tests.helpers import tiny_synth_scene


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    root = tmp_path_factory.mktemp("views")
    sc, gt, _ = tiny_synth_scene(root, seed=3)
    return {"root": root, "scene": sc, "gt": gt}


def test_choice_is_deterministic_spread_and_covers(scene):
    s = open_scene(scene["scene"])
    st = scene_tensors(s.gaussians)
    a = choose_views(st, s.cameras, ViewsConfig(count=4))
    b = choose_views(st, s.cameras, ViewsConfig(count=4))
    assert a.model_views == b.model_views and len(a.model_views) == 4 and len(set(a.model_views)) == 4
    cov = a.coverage
    assert 0 < cov["chosen_seen_ge3"] <= cov["chosen_seen_ge1"] <= cov["candidates_seen_ge1"] == 1.0
    # greedy sees more of the scene than a bad pick: the four views nearest its first one
    first = s.camera(a.model_views[0])
    d = [np.linalg.norm(c.center - first.center) for c in s.cameras]
    cluster = [s.cameras[i] for i in np.argsort(d)[:4]]
    cc = choose_views(st, cluster, ViewsConfig(count=4)).coverage
    # (shares are of what the candidates see: compare counts)
    assert cov["chosen_seen_ge1"] * cov["seen_by_candidates"] > 1.1 * cc["chosen_seen_ge1"] * cc["seen_by_candidates"]
    # spread: the chosen directions are not all within 15 degrees of each other
    cams = [s.camera(v) for v in a.model_views]
    centre = np.median(s.gaussians.means, 0)
    dirs = np.stack([(c.center - centre) / np.linalg.norm(c.center - centre) for c in cams])
    off = dirs @ dirs.T
    assert off[~np.eye(4, dtype=bool)].min() < np.cos(np.radians(15))


def test_views_json_round_trip_and_damage(tmp_path, scene):
    s = open_scene(scene["scene"])
    sel = choose_views(scene_tensors(s.gaussians), s.cameras, ViewsConfig(count=3))
    sel.save(tmp_path / "views.json")
    back = ViewSelection.load(tmp_path / "views.json")
    assert back.model_views == sel.model_views and back.coverage == sel.coverage
    (tmp_path / "views.json").write_text('{"candidates": ["a"], "model_views": ["b"]}')
    with pytest.raises(GaussDetError, match="not candidates"):
        ViewSelection.load(tmp_path / "views.json")


def test_bad_views_config_and_invisible_scene(scene):
    for kw in ({"count": 0}, {"count": 2.5}, {"weight_threshold": 0}, {"min_angle": 200}):
        with pytest.raises(ConfigError):
            ViewsConfig(**kw)
    s = open_scene(scene["scene"])
    st = scene_tensors(s.gaussians)
    st.opacities.zero_()
    with pytest.raises(GaussDetError, match="nothing for the views to see"):
        choose_views(st, s.cameras, ViewsConfig(count=2))


def _run(scene, out, *extra):
    gt = scene["gt"]
    return main([str(a) for a in ["run", scene["scene"], "--out", out, "--labels", ";".join(gt["object_categories"]),
                                  "--iterations", "30", "--views", gt["eval_frames"][0], *extra]])


def test_budgeted_run_reads_only_the_model_views(scene, tmp_path, capsys):
    a = tmp_path / "a"
    assert _run(scene, a, "--mask-source", "simulated", "--detector", "simulated", "--model-views", "8") == 0
    out = capsys.readouterr().out
    assert "plan: 8 of 12 views to the models; simulated masks on 8 images; detector simulated on 8 images" in out
    views = json.loads((a / "views.json").read_text())
    chosen = set(views["model_views"])
    assert len(chosen) == 8 and len(views["candidates"]) == 12
    made = {p.name[:-len("_s.npy")] for p in (a / "instance_masks").glob("*_s.npy")}
    assert made == chosen
    det = json.loads((a / "detections" / "labels.json").read_text())
    assert {im["file_name"].rsplit(".", 1)[0] for im in det["images"]} == chosen
    # the same run fed only those views' masks and detections: the same scores
    masks = tmp_path / "masks_only"
    masks.mkdir()
    for v in chosen:
        shutil.copy(a / "instance_masks" / f"{v}_s.npy", masks)
    b = tmp_path / "b"
    assert _run(scene, b, "--masks", masks, "--detections", a / "detections" / "labels.json",
                "--model-views", "8") == 0
    for p in sorted((a / "scores").glob("*.npy")):
        np.testing.assert_array_equal(np.load(p), np.load(b / "scores" / p.name))
    # output masks still at any view, including one the models never saw
    unseen = next(c for c in json.loads((scene["scene"] / "cameras.json").read_text())
                  if c["img_name"] not in chosen)["img_name"]
    q = scene["gt"]["object_categories"][0]
    assert main(["query", str(b), q, "--views", unseen]) == 0
    assert any((b / "masks" / unseen).glob("*.png"))


def test_model_views_bad_input_and_clamping(scene, tmp_path, capsys):
    for bad in ("0", "-3", "many"):
        with pytest.raises(SystemExit) as e:  # a usage error: argparse exits 2 with one line
            _run(scene, tmp_path / "x", "--mask-source", "simulated", "--detector", "simulated", "--model-views", bad)
        assert e.value.code == 2
        err = capsys.readouterr().err
        assert "model views" in err or "number of views" in err
        assert err.count("\n") == 1
    c = tmp_path / "c"
    assert _run(scene, c, "--mask-source", "simulated", "--detector", "simulated", "--model-views", "50") == 0
    out = capsys.readouterr().out
    assert "50 asked, the scene has 12 cameras: using all of them" in out and not (c / "views.json").exists()
    with pytest.raises(ConfigError, match="model_views"):
        from gaussdet.config import RunConfig

        RunConfig(labels=("a",), model_views=0)


def test_mask_and_detector_budgets_apart(scene, tmp_path, capsys):
    """#41: --mask-views and --detect-views: the mask source sees only its views, the
    detector only its own, both the first of one coverage order, listed in views.json."""
    a = tmp_path / "a"
    assert _run(scene, a, "--mask-source", "simulated", "--detector", "simulated", "--mask-views", "8",
                "--detect-views", "4") == 0
    out = capsys.readouterr().out
    assert ("plan: 8 of 12 views to the models (8 to the mask source, 4 to the detector); simulated masks on 8 "
            "images; detector simulated on 4 images") in out
    views = json.loads((a / "views.json").read_text())
    assert len(views["mask_views"]) == 8 and views["detect_views"] == views["mask_views"][:4]
    made = {p.name[:-len("_s.npy")] for p in (a / "instance_masks").glob("*_s.npy")}
    assert made == set(views["mask_views"])
    det = json.loads((a / "detections" / "labels.json").read_text())
    assert {im["file_name"].rsplit(".", 1)[0] for im in det["images"]} == set(views["detect_views"])
    stats = np.load(a / "vasd" / "views_s.npz")
    assert len(stats["visibility"]) == 4  # VASD reads the detector's views alone
    # masks on every view, the detector on a quarter: the masks are all the cameras'
    b = tmp_path / "b"
    assert _run(scene, b, "--mask-source", "simulated", "--detector", "simulated", "--detect-views", "3") == 0
    assert "plan: 12 of 12 views to the models (12 to the mask source, 3 to the detector)" in capsys.readouterr().out
    assert len(list((b / "instance_masks").glob("*_s.npy"))) == 12
    assert len(json.loads((b / "detections" / "labels.json").read_text())["images"]) == 3
