"""The views stage and the commands around it under hostile input (#42): one line naming
the file, exit 2, no traceback, before any render where the problem is known up front."""

import json

import numpy as np
import pytest

from gaussdet.cli import main
from gaussdet.io.gaussians import GaussianModel
from gaussdet.io.splats import write_gaussians
from gaussdet.render.view import NEAR_PLANE, scene_near_plane
from gaussdet.views.generate import frame_scene
from tests.helpers import tiny_synth_scene


def _error_line(err: str) -> str:
    """The one error line of a refusal (progress bars share stderr), and no traceback."""
    lines = [ln for ln in err.splitlines() if ln.startswith("gaussdet: error:")]
    assert len(lines) == 1 and "Traceback" not in err, err[-800:]
    return lines[0]


def _cloud(path, n, opacity_logit=4.0, seed=0, size=1.0):
    m = (np.random.default_rng(seed).uniform(-1, 1, (n, 3)) * size).astype(np.float32)
    g = GaussianModel(m, np.full((n, 3), -4.0 + np.log(size), np.float32), np.tile(np.float32([1, 0, 0, 0]), (n, 1)),
                      np.full(n, opacity_logit, np.float32), np.zeros((n, 1, 3), np.float32))
    return write_gaussians(path, g)


@pytest.mark.parametrize("n", [5, 300, 2000])
def test_points_spread_through_a_cube_are_framed_by_their_bulk(n):
    m = np.random.default_rng(1).uniform(-1, 1, (n, 3))
    f = frame_scene(m, np.ones(n), scales=np.full((n, 3), 0.01))
    assert np.all(np.abs(f.centre) < 0.5) and f.counts["core_gaussians"] >= min(n, 8) - 3


def test_views_and_info_on_a_sparse_cloud_and_a_transparent_one(tmp_path, capsys):
    sparse = _cloud(tmp_path / "sparse.ply", 300)
    assert main(["views", str(sparse), "--out", str(tmp_path / "v"), "--count", "4", "--size", "64", "48"]) == 0
    clear = _cloud(tmp_path / "clear.ply", 50, opacity_logit=-9.0)
    capsys.readouterr()
    assert main(["info", str(clear)]) == 0  # info describes the file; only a run would fail
    assert "generated views: none (no Gaussian is opaque" in capsys.readouterr().out
    assert main(["views", str(clear), "--out", str(tmp_path / "w")]) == 2
    err = _error_line(capsys.readouterr().err)
    assert str(clear) in err and "no Gaussian is opaque" in err


def test_a_scene_millimetres_across_gets_the_views_it_would_at_unit_scale(tmp_path):
    """#42: the near plane (1 cm) and the nearest camera distance scale with the scene, so a
    cloud 2 mm across is seen as the same cloud 2 units across is."""
    seen = {}
    for size in (1.0, 1e-3):
        ply = _cloud(tmp_path / f"c{size}.ply", 2000, size=size)
        assert main(["views", str(ply), "--out", str(tmp_path / f"v{size}"), "--count", "6", "--size", "64", "48"]) == 0
        seen[size] = json.loads((tmp_path / f"v{size}" / "views.json").read_text())["coverage"]
    assert seen[1e-3]["seen_by_candidates"] >= 0.95 * seen[1.0]["seen_by_candidates"] > 0
    assert abs(seen[1e-3]["chosen_seen_ge1"] - seen[1.0]["chosen_seen_ge1"]) < 0.05
    m = np.random.default_rng(0).uniform(-1, 1, (500, 3))
    assert scene_near_plane(m) == NEAR_PLANE and scene_near_plane(m * 1e-3) == pytest.approx(0.01 * 0.98 * 2e-3 * 3**0.5,
                                                                                                rel=0.05)


def test_views_out_that_is_a_file_is_refused_before_any_render(tmp_path, capsys):
    sparse = _cloud(tmp_path / "sparse.ply", 300)
    target = tmp_path / "taken.txt"
    target.write_text("keep me")
    assert main(["views", str(sparse), "--out", str(target)]) == 2
    err = capsys.readouterr().err
    assert "existing file, not a folder" in _error_line(err) and target.read_text() == "keep me"
    assert "views: candidates" not in err  # nothing rendered


def test_a_budget_of_every_generated_view_still_checks_the_detections(tmp_path, capsys):
    sc, gt, ids = tiny_synth_scene(tmp_path, seed=7)
    (sc / "cameras.json").unlink()
    labels = gt["object_categories"]
    dets = tmp_path / "dets.json"  # a detection file that covers none of the generated views
    dets.write_text(json.dumps({"images": [{"id": 0, "file_name": "elsewhere.png", "width": 64, "height": 48}],
                                "annotations": [], "categories": [{"id": i, "name": c} for i, c in enumerate(labels)]}))
    code = main(["run", str(sc), "--out", str(tmp_path / "out"), "--labels", ";".join(labels), "--groups", str(ids),
                 "--detections", str(dets), "--model-views", "4", "--view-size", "64", "48"])
    err = _error_line(capsys.readouterr().err)
    assert code == 2 and "has no image for view" in err and str(dets) in err


@pytest.mark.parametrize("edit, match", [
    (lambda cams: cams[0].update(width=100000, height=100000), "must be at most 16384"),
    (lambda cams: cams.clear(), "holds no camera"),
])
def test_query_cameras_file_bounds(tmp_path, capsys, edit, match):
    sc, gt, ids = tiny_synth_scene(tmp_path, seed=8)
    out = tmp_path / "out"
    assert main(["run", str(sc), "--out", str(out), "--labels", ";".join(gt["object_categories"]), "--groups", str(ids),
                 "--detector", "simulated", "--output-views", gt["eval_frames"][0]]) == 0
    cams = json.loads((sc / "cameras.json").read_text())
    edit(cams)
    bad = tmp_path / "cams.json"
    bad.write_text(json.dumps(cams))
    capsys.readouterr()
    assert main(["query", str(out), gt["object_categories"][0], "--cameras", str(bad)]) == 2
    err = _error_line(capsys.readouterr().err)
    assert match in err and str(bad) in err
    with pytest.raises(SystemExit) as e:  # a usage error: argparse exits with 2
        main(["query", str(out), gt["object_categories"][0], "--threshold", "nan"])
    assert e.value.code == 2 and "the share must be in 0..1" in _error_line(capsys.readouterr().err)


def test_clusters_far_apart_are_said_to_be_missed(tmp_path, capsys):
    """Coverage is measured against what the candidates see; when that is a small share of
    the opaque Gaussians, the views stage says so instead of reporting 100% (#42)."""
    rng = np.random.default_rng(0)
    m = np.concatenate([rng.normal(0, 0.3, (740, 3)), rng.normal(0, 0.3, (740, 3)) + 1e4]).astype(np.float32)
    n = len(m)
    g = GaussianModel(m, np.full((n, 3), -4.0, np.float32), np.tile(np.float32([1, 0, 0, 0]), (n, 1)),
                      np.full(n, 4.0, np.float32), rng.uniform(-1, 1, (n, 1, 3)).astype(np.float32))
    p = write_gaussians(tmp_path / "two.ply", g)
    assert main(["views", str(p), "--out", str(tmp_path / "v"), "--count", "8", "--size", "64", "48"]) == 0
    out = capsys.readouterr().out
    assert "warning: the candidate views see" in out and "of the 1480 opaque Gaussians" in out


def test_up_takes_a_negative_axis(tmp_path, capsys):
    sparse = _cloud(tmp_path / "sparse.ply", 300)
    assert main(["views", str(sparse), "--out", str(tmp_path / "v"), "--count", "4", "--size", "64", "48",
                 "--up", "-y"]) == 0
    assert "(--up -y)" in capsys.readouterr().out  # argparse alone would take -y for an option
