"""A run on Gaussians from any splat format, segments written in any of them, and the
scene without a selection ("delete the vase")."""

import json
import subprocess

import numpy as np
import pytest

from gaussdet.cli import main
from gaussdet.io.gaussians import read_ply
from gaussdet.io.scene import find_ply
from gaussdet.io.splats import detect_format, read_gaussians, write_gaussians
from gaussdet.pipeline import Pipeline
from tests.helpers import tiny_synth_scene
from tests.io.test_splats import splat_transform


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    root = tmp_path_factory.mktemp("splatrun")
    sc, gt, ids = tiny_synth_scene(root, seed=5)
    g = read_ply(find_ply(sc))
    spz = write_gaussians(root / "scene.spz", g)
    return {"root": root, "scene": sc, "gt": gt, "labels": ";".join(gt["object_categories"]), "ids": ids,
            "spz": spz, "n": len(g)}


def _run(s, out, *extra):
    return main([str(a) for a in ["run", *extra, "--out", out, "--groups", s["ids"], "--detector", "simulated",
                                  "--labels", s["labels"], "--views", s["gt"]["eval_frames"][0]]])


def test_run_with_ply_from_an_spz_writes_sog_segments(scene, tmp_path):
    out = tmp_path / "out"
    assert _run(scene, out, scene["scene"], "--ply", scene["spz"], "--segment-format", "sog") == 0
    segs = sorted((out / "segments").iterdir())
    assert segs and all(p.name.endswith(".sog") and detect_format(p) == "sog" for p in segs)
    pipe = Pipeline.open(out)
    assert pipe.scene.meta["gaussians_format"] == "spz"
    label = scene["gt"]["object_categories"][0]
    sel = pipe.query(label)
    seg = read_gaussians(out / "segments" / f"{pipe.store.filename(label)}.sog")
    assert len(seg) == int(sel.gaussians.sum()) > 0 and seg.sh_degree == pipe.scene.gaussians.sh_degree
    # the API: the selection and the scene without it, each in the format its name asks for
    a = read_gaussians(sel.save(tmp_path / "sel.compressed.ply"))
    b = read_gaussians(sel.save(tmp_path / "rest.spz", remove=True))
    assert len(a) == int(sel.gaussians.sum()) and len(a) + len(b) == scene["n"]
    np.testing.assert_allclose(b.means, pipe.scene.gaussians.means[~sel.gaussians], atol=2 ** -12)


def test_bare_splat_as_scene_with_cameras_and_images_runs(scene, tmp_path):
    # next to gt/ (the simulated detector reads the ground truth from the scene folder)
    sog = write_gaussians(scene["scene"] / "splat.sog", read_ply(find_ply(scene["scene"])))
    out = tmp_path / "out"
    assert _run(scene, out, sog, "--cameras", scene["scene"] / "cameras.json", "--images",
                scene["scene"] / "images") == 0
    ply_run = tmp_path / "ply_out"
    assert _run(scene, ply_run, scene["scene"]) == 0
    # quantisation barely moves the answer: the same groups, nearly the same selections
    for q in scene["gt"]["object_categories"]:
        a = np.load(out / "scores" / f"{Pipeline.open(out).store.filename(q)}.npy")
        b = np.load(ply_run / "scores" / f"{Pipeline.open(ply_run).store.filename(q)}.npy")
        assert ((a >= 0.5) == (b >= 0.5)).mean() > 0.98


def test_query_remove_writes_the_scene_without_the_selection(scene, tmp_path, capsys):
    out = tmp_path / "out"
    assert _run(scene, out, scene["scene"]) == 0
    label = scene["gt"]["object_categories"][0]
    rest = tmp_path / "without.sog"
    assert main(["query", str(out), label, "--remove", "--out", str(rest)]) == 0
    n_sel = int(Pipeline.open(out).query(label).gaussians.sum())
    assert 0 < n_sel < scene["n"] and len(read_gaussians(rest)) == scene["n"] - n_sel
    capsys.readouterr()
    for argv, match in [(["query", str(out), label, "--remove"], "--remove takes one query"),
                        (["query", str(out), label, "x", "--remove", "--out", str(rest)], "--remove takes one query"),
                        (["query", str(out), label, "--remove", "--out", str(tmp_path / "x.gltf")], "splat format"),
                        (["query", str(out), label, "--out", str(rest)], "output of --remove")]:
        assert main(argv) == 2
        err = capsys.readouterr().err
        assert match in err and err.count("\n") == 1


def test_query_segments_in_another_format_read_by_splat_transform(scene, tmp_path):
    out = tmp_path / "out"
    assert _run(scene, out, scene["scene"]) == 0
    label = scene["gt"]["object_categories"][0]
    assert main(["query", str(out), label, "--segments", "--segment-format", "compressed-ply"]) == 0
    seg = next((out / "segments").glob("*.compressed.ply"))
    n = int(Pipeline.open(out).query(label).gaussians.sum())
    assert len(read_gaussians(seg)) == n
    tool = splat_transform()
    for fmt, ext in [("sog", ".sog"), ("spz", ".spz")]:
        assert main(["query", str(out), label, "--segments", "--segment-format", fmt]) == 0
        seg = next((out / "segments").glob(f"*{ext}"))
        st = subprocess.run([tool, str(seg), "--stats", "json", "null"], capture_output=True, text=True, timeout=120)
        assert st.returncode == 0, st.stderr
        stats = json.loads(st.stdout)
        assert stats["numGaussians"] == n and stats["shBands"] == 0


def test_segment_format_is_validated():
    from gaussdet.config import RunConfig
    from gaussdet.errors import ConfigError

    with pytest.raises(ConfigError, match="segment_format"):
        RunConfig(labels=("a",), segment_format="gltf")
