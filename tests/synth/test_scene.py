import json

import numpy as np
import pytest

from gaussdet.io.scene import load_scene
from gaussdet.synth.scene import make_scene
from gaussdet.synth.vocab import CATEGORIES
from gaussdet.synth.write import write_scene


def test_vocabulary_and_determinism():
    assert len(CATEGORIES) >= 15
    a, b = make_scene("tiny", seed=3), make_scene("tiny", seed=3)
    np.testing.assert_array_equal(a.gaussians.means, b.gaussians.means)
    assert [o.category for o in a.objects] == [o.category for o in b.objects]
    c = make_scene("tiny", seed=4)
    assert len(c.gaussians) != len(a.gaussians) or not np.array_equal(c.gaussians.means, a.gaussians.means)


def test_presets_have_duplicates_stacks_and_views():
    s = make_scene("cluttered", seed=0)
    cats = [o.category for o in s.objects]
    assert len(s.objects) >= 40 and len(s.cameras) >= 100
    assert len(set(cats)) < len(cats)  # repeated categories
    assert any(o.support is not None for o in s.objects)  # stacked objects
    assert (s.instance_ids >= 0).sum() > 0.3 * len(s.instance_ids)


@pytest.fixture(scope="module")
def tiny_scene(tmp_path_factory):
    out = tmp_path_factory.mktemp("synth")
    write_scene(make_scene("tiny", seed=1), out, progress=False)
    return out


def test_written_like_a_trained_scene(tiny_scene):
    s = load_scene(tiny_scene)
    assert len(s.cameras) == 12 and s.gaussians.sh_degree == 0
    s.check_images()
    meta = json.loads((tiny_scene / "gt" / "scene.json").read_text())
    assert meta["synthetic"] and meta["eval_frames"]
    gt = np.load(tiny_scene / "gt" / "gaussians.npz")
    assert len(gt["instance_ids"]) == len(s.gaussians)
    lab = json.loads((tiny_scene / "gt" / "lerf_ovs" / f"{meta['eval_frames'][0]}.json").read_text())
    assert lab["info"]["width"] == 128 and lab["objects"]
    assert all(len(o["segmentation"]) >= 3 for o in lab["objects"])
    refs = list((tiny_scene / "gt" / "ref_lerf" / "json").glob("*.json"))
    assert refs
    ann = json.loads(refs[0].read_text())
    for o in ann["object"]:
        assert "_" not in o["category"] and o["segmentation"].startswith(o["category"] + "_")
        assert (tiny_scene / "gt" / "ref_lerf" / "gt_mask" / o["segmentation"]).is_file() and o["sentence"]


def test_cluttered_is_kept_as_it_was():
    import hashlib

    s = make_scene("cluttered", seed=0)  # the benchmark every published number was measured on
    assert hashlib.sha1(s.gaussians.means.tobytes() + s.instance_ids.tobytes()).hexdigest()[:16] == "3f013eaa1479ee1a"


def test_dense_preset_touching_stacks_and_its_noise(tmp_path):
    from gaussdet.synth.detector import SimulatedDetector
    from gaussdet.synth.sources import DetectorNoise

    s = make_scene("dense", seed=1)
    base = [o for o in s.objects if o.support is None]
    assert len(s.objects) >= 30 and len(s.cameras) >= 90
    assert sum(o.support is not None for o in s.objects) >= 3  # several stacks
    for o in base:  # no gaps: every object on the table touches another one
        gap = min(np.hypot(*(o.position[:2] - p.position[:2])) - o.radius - p.radius for p in base if p is not o)
        assert -1e-9 <= gap < 0.005
    assert s.meta["detector_noise"]["miss_rate"] == 0.25 and s.meta["referring_noise"]["p_correct"] == 0.7
    np.testing.assert_array_equal(make_scene("dense", seed=1).gaussians.means, s.gaussians.means)
    write_scene(make_scene("tiny", seed=1), tmp_path / "t", progress=False)
    gt = json.loads((tmp_path / "t" / "gt" / "scene.json").read_text())
    assert gt["detector_noise"] == {} and SimulatedDetector(tmp_path / "t").noise == DetectorNoise()
    gt["detector_noise"], gt["referring_noise"] = dict(s.meta["detector_noise"]), dict(s.meta["referring_noise"])
    (tmp_path / "t" / "gt" / "scene.json").write_text(json.dumps(gt))
    d = SimulatedDetector(tmp_path / "t")
    assert d.noise.miss_rate == 0.25 and d.noise.confusion == 0.10 and d.referring["p_correct"] == 0.7
    assert d.config["referring_noise"] == {"p_correct": 0.7, "p_distractor": 0.5}


def test_calibrated_preset_records_errors_that_persist_for_detectors_and_masks():
    s = make_scene("calibrated", seed=0)
    assert len(s.cameras) == 150 and (s.cameras[0].width, s.cameras[0].height) == (328, 242)
    assert s.meta["mask_noise"]["consistent"] is True and s.meta["mask_noise"]["surface_cell"] > 0
    assert s.meta["errors"] is not None and s.meta["detector_noise"] == {"jitter": 0.10}
    assert make_scene("cluttered", seed=0).meta["mask_noise"] == {}  # the old presets keep their masks
