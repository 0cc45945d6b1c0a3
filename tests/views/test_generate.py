"""Generated views for a splat without cameras: framing, candidates, images, the CLI, a
run on a synthetic scene whose cameras and images were deleted, and bad input."""

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from gaussdet.cli import main
from gaussdet.errors import ConfigError, GaussDetError
from gaussdet.io.cameras import load_cameras
from gaussdet.io.gaussians import GaussianModel, write_ply
from gaussdet.io.scene import open_scene
from gaussdet.io.splats import read_gaussians
from gaussdet.render.view import render_view, scene_tensors
from gaussdet.views import GenerateConfig, candidate_cameras, frame_scene, generate_views, render_images
from tests.helpers import tiny_synth_scene

DONUT = Path(__file__).resolve().parents[1] / "data" / "donut_3dgs" / "fused.ply"


@pytest.fixture(scope="module")
def donut():
    return read_gaussians(DONUT)


def _points(means, opacity=0.9) -> GaussianModel:
    n = len(means)
    return GaussianModel.from_activated(np.asarray(means, np.float64), np.full((n, 3), 0.004),
                                        np.tile([1.0, 0, 0, 0], (n, 1)), np.full(n, opacity), rgb=np.full((n, 3), 0.5))


def _concat(a: GaussianModel, b: GaussianModel) -> GaussianModel:
    k = a.sh.shape[1]
    sh_b = np.zeros((len(b), k, 3), np.float32)
    sh_b[:, :1] = b.sh[:, :1]
    return GaussianModel(np.concatenate([a.means, b.means]).astype(np.float32),
                         np.concatenate([a.log_scales, b.log_scales]).astype(np.float32),
                         np.concatenate([a.quats_raw, b.quats_raw]).astype(np.float32),
                         np.concatenate([a.opacity_logits, b.opacity_logits]).astype(np.float32),
                         np.concatenate([a.sh, sh_b]).astype(np.float32))


def test_framing_ignores_floaters_and_finds_up(donut):
    f = frame_scene(donut.means, donut.opacities)
    assert np.allclose(f.up, [0, 0, 1]) and "z" in f.up_rule
    lo, hi = np.percentile(f.core, [0, 100], axis=0)
    assert np.all(hi - lo < 0.25) and np.all(hi - lo > 0.05)  # the donut (about 0.2 x 0.2 x 0.08)
    # 400 floaters far out, and a sparse shell around: the framing does not move
    rng = np.random.default_rng(0)
    far = rng.normal(0, 1, (400, 3))
    far = 3.0 * far / np.linalg.norm(far, axis=1, keepdims=True)
    shell = rng.normal(0, 1, (3000, 3))
    shell = 0.6 * shell / np.linalg.norm(shell, axis=1, keepdims=True)
    g = _concat(_concat(donut, _points(far)), _points(shell))
    f2 = frame_scene(g.means, g.opacities)
    lo2, hi2 = np.percentile(f2.core, [0, 100], axis=0)
    assert np.abs(f2.centre - f.centre).max() < 0.01 and np.abs((hi2 - lo2) - (hi - lo)).max() < 0.02


def test_up_rules():
    rng = np.random.default_rng(1)
    floor = np.c_[rng.uniform(-1, 1, 6000), rng.normal(0, 0.005, 6000), rng.uniform(-1, 1, 6000)]
    things = np.c_[rng.uniform(-0.3, 0.3, 1500), rng.uniform(0, 0.5, 1500), rng.uniform(-0.3, 0.3, 1500)]
    op = np.ones(7500)
    f = frame_scene(np.r_[floor, things], op)  # flattest along y, objects above a floor at y = 0
    assert np.allclose(f.up, [0, 1, 0]) and "denser side" in f.up_rule
    f = frame_scene(np.r_[floor, things * [1, -1, 1]], op)
    assert np.allclose(f.up, [0, -1, 0])
    slab = np.c_[rng.uniform(-1, 1, 5000), rng.uniform(-0.1, 0.1, 5000), rng.uniform(-1, 1, 5000)]
    f = frame_scene(slab, np.ones(5000))  # no denser side: COLMAP's frame, y down
    assert np.allclose(f.up, [0, -1, 0]) and "COLMAP" in f.up_rule
    f = frame_scene(slab, np.ones(5000), GenerateConfig(up="-x"))
    assert np.allclose(f.up, [-1, 0, 0]) and f.up_rule == "--up -x"


def test_a_flat_core_gets_closer_views_too_and_a_compact_one_does_not(donut):
    from gaussdet.views.generate import CLOSE, FLAT
    rng = np.random.default_rng(2)
    table = np.c_[rng.uniform(-0.8, 0.8, 8000), rng.uniform(-0.5, 0.5, 8000), rng.uniform(0, 0.15, 8000)]
    ball = rng.normal(0, 0.3, (8000, 3))
    out = {}
    for name, pts in (("table", table), ("ball", ball)):
        f = frame_scene(pts, np.ones(len(pts)), GenerateConfig(up="z"))
        cams, fams = candidate_cameras(f, GenerateConfig(up="z", count=24))
        far = [np.linalg.norm(c.center - f.centre) for c, fam in zip(cams, fams) if fam == "outside-in"]
        out[name] = (f.flatness, far)
    flat, far = out["table"]
    assert flat >= FLAT and len(far) % 2 == 0  # each direction twice: the framing distance, then CLOSE of it
    np.testing.assert_allclose(np.array(far[1::2]) / np.array(far[0::2]), CLOSE, rtol=1e-9)
    flat, far = out["ball"]
    assert flat < 2 and len(far) * 2 == len(out["table"][1])
    m = donut  # a single object keeps the framing distance alone (closer views cut it)
    assert frame_scene(m.means, m.opacities, GenerateConfig(), m.scales).flatness < FLAT


def test_generated_views_frame_the_donut_and_are_deterministic(donut, tmp_path):
    cfg = GenerateConfig(count=8, size=(160, 120))
    a = generate_views(donut, cfg, tmp_path / "a")
    b = generate_views(donut, cfg)
    assert [c.name for c in a.cameras] == [c.name for c in b.cameras]
    assert all(np.array_equal(x.viewmat, y.viewmat) for x, y in zip(a.cameras, b.cameras))
    assert len(a.cameras) == 8 and a.selection.coverage["chosen_seen_ge1"] > 0.6
    assert sorted(p.stem for p in (tmp_path / "a" / "images").glob("*.png")) == sorted(c.name for c in a.cameras)
    back = sorted(load_cameras(tmp_path / "a" / "cameras.json"), key=lambda c: c.name)
    assert [c.name for c in back] == sorted(c.name for c in a.cameras)
    views = json.loads((tmp_path / "a" / "views.json").read_text())
    assert set(views["model_views"]) <= set(views["candidates"]) and views["generated"]["framing"]["up"] == [0, 0, 1]
    st = scene_tensors(donut)
    for cam in a.cameras:  # framed: the donut fills a good part of the image and touches no border
        alpha = render_view(st, cam).alphas.numpy().reshape(cam.height, cam.width)
        border = np.r_[alpha[0], alpha[-1], alpha[:, 0], alpha[:, -1]]
        assert border.max() < 0.2, cam.name
        assert (alpha > 0.5).mean() > 0.15, cam.name
        img = np.asarray(Image.open(tmp_path / "a" / "images" / f"{cam.name}.png"))
        assert img.shape == (120, 160, 3) and img.max() > 100


def test_images_resume_and_redo_on_a_new_key(donut, tmp_path):
    cams = candidate_cameras(frame_scene(donut.means, donut.opacities, scales=donut.scales),
                             GenerateConfig(size=(64, 48)))[0][:2]
    d = tmp_path / "im"
    render_images(donut, cams, d, key="k1")
    p = d / f"{cams[0].name}.png"
    p.write_bytes(b"kept")  # a finished file is not redone with the same key
    render_images(donut, cams, d, key="k1")
    assert p.read_bytes() == b"kept"
    render_images(donut, cams, d, key="k2")  # made from something else: redone
    assert p.read_bytes() != b"kept" and Image.open(p).size == (64, 48)


def test_bad_generate_config_and_invisible_splats(donut, tmp_path):
    for kw in ({"count": 0}, {"size": (5, 5)}, {"size": (640,)}, {"fov": 200}, {"up": "sideways"}):
        with pytest.raises(ConfigError):
            GenerateConfig(**kw)
    with pytest.raises(GaussDetError, match="no Gaussian is opaque"):
        frame_scene(donut.means, np.zeros(len(donut)))
    bad = GaussianModel(donut.means.copy(), donut.log_scales, donut.quats_raw,
                        np.full(len(donut), -20.0, np.float32), donut.sh)
    write_ply(tmp_path / "invisible.ply", bad)
    nan = GaussianModel(np.full_like(donut.means, np.nan), donut.log_scales, donut.quats_raw, donut.opacity_logits,
                        donut.sh)
    write_ply(tmp_path / "nan.ply", nan)
    return_codes = []
    for args in (["views", str(tmp_path / "invisible.ply"), "--out", str(tmp_path / "v")],
                 ["views", str(tmp_path / "nan.ply"), "--out", str(tmp_path / "v")],
                 ["views", str(tmp_path / "nan.ply"), "--drop-invalid", "--out", str(tmp_path / "v")]):
        return_codes.append(main(args))
    assert return_codes == [2, 2, 2]
    # info describes a valid transparent splat (it is a run that cannot make views of it; #42)
    assert main(["info", str(tmp_path / "invisible.ply")]) == 0


@pytest.mark.parametrize("args", [["--up", "sideways"], ["--count", "0"], ["--size", "5", "5"], ["--fov", "wide"]])
def test_views_usage_errors(args, tmp_path, capsys):
    with pytest.raises(SystemExit) as e:
        main(["views", str(DONUT), "--out", str(tmp_path / "v"), *args])
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert err.count("\n") <= 2 and "error" in err  # argparse: usage line + one error line


def test_views_cli_and_info(tmp_path, capsys):
    assert main(["info", str(DONUT)]) == 0
    out = capsys.readouterr().out
    assert "generated views: 48 views at 640x480" in out and "'gaussdet run' generates 48 views" in out
    v = tmp_path / "donut_views"
    assert main(["views", str(DONUT), "--out", str(v), "--count", "6", "--size", "96", "72", "--fov", "50"]) == 0
    out = capsys.readouterr().out
    assert "wrote 6 views" in out and f"gaussdet run {v} --ply {DONUT}" in out
    assert len(list((v / "images").glob("*.png"))) == 6
    sc = open_scene(v, ply=str(DONUT))  # a scene folder like any capture
    assert len(sc.cameras) == 6 and sc.images_dir == v / "images"
    sc.check_images()
    assert abs(np.degrees(2 * np.arctan(48 / sc.cameras[0].K[0, 0])) - 50) < 1e-6


@pytest.fixture(scope="module")
def bare(tmp_path_factory):
    """A tiny synthetic scene with its cameras.json and images/ removed."""
    root = tmp_path_factory.mktemp("bare")
    sc, gt, _ = tiny_synth_scene(root, seed=2)
    shutil.copy(sc / "cameras.json", root / "captured_cameras.json")
    (sc / "cameras.json").unlink()
    shutil.rmtree(sc / "images")
    return {"root": root, "scene": sc, "gt": gt}


def test_run_on_a_scene_without_cameras_and_masks_at_the_original_cameras(bare, capsys):
    from gaussdet.eval import evaluate_lerf_ovs

    sc, gt, root = bare["scene"], bare["gt"], bare["root"]
    out = root / "out"
    labels = ";".join(gt["object_categories"])
    assert main(["info", str(sc)]) == 0
    assert "generated views: 48 views" in capsys.readouterr().out
    assert main(["run", str(sc), "--out", str(out), "--labels", labels, "--mask-source", "simulated",
                 "--detector", "simulated", "--iterations", "60", "--model-views", "12", "--view-size", "128", "96",
                 "--fov", "58"]) == 0
    text = capsys.readouterr().out
    made = {p: p.stat().st_mtime_ns for p in out.rglob("*.key")}
    assert "no cameras: generating 12 views from the Gaussians" in text and "SIMULATED" in text
    assert "plan: 12 of 12 views to the models" in text
    cams = sorted(load_cameras(out / "views" / "cameras.json"), key=lambda c: c.name)
    assert len(cams) == 12 and all(c.name.startswith("view_") for c in cams)
    assert {p.name[:-len("_s.npy")] for p in (out / "instance_masks").glob("*_s.npy")} == {c.name for c in cams}
    # masks at the original (captured) evaluation cameras, which the models never saw
    masks = root / "masks_at_captured"
    assert main(["query", str(out), *gt["object_categories"], "--cameras", str(root / "captured_cameras.json"),
                 "--views", ",".join(gt["eval_frames"]), "--masks-out", str(masks)]) == 0
    assert sorted(p.name for p in masks.iterdir()) == sorted(gt["eval_frames"])
    m = np.asarray(Image.open(next((masks / gt["eval_frames"][0]).glob("*.png"))))
    assert m.shape == (96, 128)
    miou = evaluate_lerf_ovs(masks, sc / "gt" / "lerf_ovs")["miou"]
    assert miou > 0.5, miou
    # a rerun reuses the generated views (same cameras, nothing regenerated), and every stage
    # after them: the cameras' key survives their round trip through cameras.json (#42)
    assert main(["query", str(out), gt["object_categories"][0]]) == 0
    assert "generating" not in capsys.readouterr().out
    assert {p: p.stat().st_mtime_ns for p in made} == made


def test_damaged_generated_cameras_are_made_again(bare, tmp_path, caplog):
    from gaussdet.config import DetectorConfig, MaskConfig, RunConfig
    from gaussdet.pipeline import Pipeline

    caplog.set_level("INFO", logger="gaussdet")
    gt = bare["gt"]
    cfg = RunConfig(labels=tuple(gt["object_categories"]), masks=MaskConfig(source="simulated"),
                    detector=DetectorConfig(name="simulated"), generated_views=GenerateConfig(count=4, size=(64, 48)))
    first = Pipeline(open_scene(bare["scene"]), cfg, tmp_path / "out", progress=False).scene.cameras
    (tmp_path / "out" / "views" / "cameras.json").write_text("[{\"img_name\": ")  # a torn write
    again = Pipeline(open_scene(bare["scene"]), cfg, tmp_path / "out", progress=False).scene.cameras
    assert "damaged or foreign artifact" in caplog.text and "generating 4 views" in caplog.text
    assert [c.name for c in again] == [c.name for c in first]
    assert all(np.allclose(a.viewmat, b.viewmat) for a, b in zip(first, again))


def test_views_of_an_older_rule_are_made_again(bare, tmp_path, caplog, monkeypatch):
    """The generated-views key holds the candidate rules' version: an OUT/views/ made by
    an older rule is remade on resume, one made by this rule is reused."""
    from gaussdet.config import DetectorConfig, MaskConfig, RunConfig
    from gaussdet.pipeline import Pipeline
    from gaussdet.views import generate

    caplog.set_level("INFO", logger="gaussdet")
    gt = bare["gt"]
    cfg = RunConfig(labels=tuple(gt["object_categories"]), masks=MaskConfig(source="simulated"),
                    detector=DetectorConfig(name="simulated"), generated_views=GenerateConfig(count=4, size=(64, 48)))
    monkeypatch.setattr(generate, "RULES_VERSION", generate.RULES_VERSION - 1)
    Pipeline(open_scene(bare["scene"]), cfg, tmp_path / "out", progress=False).scene
    assert caplog.text.count("generating 4 views") == 1
    Pipeline(open_scene(bare["scene"]), cfg, tmp_path / "out", progress=False).scene
    assert caplog.text.count("generating 4 views") == 1  # same rule: reused
    monkeypatch.undo()
    Pipeline(open_scene(bare["scene"]), cfg, tmp_path / "out", progress=False).scene
    assert caplog.text.count("generating 4 views") == 2  # the rule changed: made again


def test_simulated_sources_at_any_camera(bare, tmp_path):
    from gaussdet.synth.sources import gt_instance_mask, simulated_detections

    root, sc, gt = bare["root"], bare["scene"], bare["gt"]
    captured = sorted(load_cameras(root / "captured_cameras.json"), key=lambda c: c.name)
    cam = captured[0]
    # the scene folder has no cameras.json now: the mask is rendered; it matches the one written
    rendered = gt_instance_mask(sc, cam)
    written = np.asarray(Image.open(sc / "gt" / "instance_masks" / f"{cam.name}.png")).astype(np.int64) - 1
    assert (rendered == written).mean() > 0.99
    moved = cam.scaled(0.5)
    small = gt_instance_mask(sc, moved)
    assert small.shape == (cam.height // 2, cam.width // 2) and (small >= 0).any()
    det = simulated_detections(sc, gt["object_categories"], cameras=[moved])
    assert det.info["simulated"] and det.images[moved.name].width == moved.width


def test_cameras_without_images_get_them_rendered(tmp_path, caplog):
    from gaussdet.config import DetectorConfig, MaskConfig, RunConfig
    from gaussdet.pipeline import Pipeline
    from tests.helpers import write_inria_scene

    sc = write_inria_scene(tmp_path / "s", images=False)
    scene = open_scene(sc)
    assert scene.images_dir is None
    dets = tmp_path / "dets.json"
    dets.write_text(json.dumps({"images": [{"id": i, "file_name": f"{c.name}.png", "width": c.width, "height": c.height}
                                           for i, c in enumerate(scene.cameras)],
                                "annotations": [], "categories": [{"id": 0, "name": "a"}]}))
    pipe = Pipeline(scene, RunConfig(labels=("a",), masks=MaskConfig(source="classical"), scene=scene.source,
                                     detector=DetectorConfig(detections=str(dets))), tmp_path / "out", progress=False)
    assert "no images for the 4 cameras: rendering them" in caplog.text
    assert pipe.scene.images_dir == tmp_path / "out" / "views" / "images"
    pipe.scene.check_images()
    assert Image.open(pipe.scene.image_path(pipe.scene.cameras[0])).size == (64, 48)


@pytest.mark.models
def test_donut_run_from_generated_views_reaches_a_real_detector(tmp_path, capsys):
    """The real donut PLY (no cameras): generated views, then a real backend (OWLv2,
    a tiny randomly initialised model from a local folder) detects on their images."""
    pytest.importorskip("transformers")
    from tests.detect import tiny_models

    owl = tiny_models.tiny_owlv2(tmp_path / "owl")
    ids = tmp_path / "ids.npy"
    g = read_gaussians(DONUT)
    np.save(ids, (g.means[:, 0] > np.median(g.means[:, 0])).astype(np.int64))  # two groups: the donut's halves
    out = tmp_path / "out"
    assert main(["run", str(DONUT), "--out", str(out), "--labels", "donut;plate", "--groups", str(ids),
                 "--detector", "owlv2", "--model", str(owl), "--threshold", "0.0", "--model-views", "4",
                 "--view-size", "96", "72"]) == 0
    text = capsys.readouterr().out
    assert "no cameras: generating 4 views" in text and "detector owlv2 on 4 images" in text
    det = json.loads((out / "detections" / "labels.json").read_text())
    assert len(det["images"]) == 4 and det["info"]["detector"] == "owlv2"
    assert len(list((out / "views" / "images").glob("*.png"))) == 4
