"""Errors that persist across views (#39): the same misses, look-alike boxes and misread
sentences from nearby viewpoints, own errors from far ones; scenes without them unchanged."""

import json

import numpy as np
import pytest

from gaussdet.io.cameras import Camera, intrinsics, look_at
from gaussdet.synth import errors as E
from gaussdet.synth.errors import CorrelatedErrors
from gaussdet.synth.scene import TABLE_Z, make_scene
from gaussdet.synth.sources import (DetectorNoise, _missed, gt_instance_mask, simulated_detections,
                                    simulated_referring)
from gaussdet.synth.write import write_scene


@pytest.fixture(scope="module")
def scenes(tmp_path_factory):
    out = {}
    for errs in ("independent", "correlated"):
        d = tmp_path_factory.mktemp(errs)
        write_scene(make_scene("small", seed=1, errors=errs), d, progress=False)
        out[errs] = d
    return out


def ring(n=48, radius=1.4, height=0.6):
    """Cameras round the table, every 360/n degrees."""
    cams = []
    for i in range(n):
        a = 2 * np.pi * i / n
        eye = np.array([radius * np.cos(a), radius * np.sin(a), TABLE_Z + height])
        cams.append(Camera(f"ring_{i:02d}", look_at(eye, np.array([0, 0, TABLE_Z])), intrinsics(200, 200, 120, 90),
                           240, 180))
    return cams


def agreement(flags: np.ndarray, step: int) -> float:
    """Share of (object, view) pairs whose flag equals the flag ``step`` views round the ring,
    among objects whose flag changes somewhere (always-seen or never-seen ones say nothing)."""
    varied = flags.any(1) & ~flags.all(1)
    f = flags[varied]
    return float((f == np.roll(f, -step, axis=1)).mean())


def test_correlated_misses_agree_between_nearby_views_and_not_far_ones(scenes):
    errors, noise = CorrelatedErrors(), DetectorNoise(miss_rate=0.3)
    gt = json.loads((scenes["correlated"] / "gt" / "scene.json").read_text())
    assert gt["errors"] == json.loads(json.dumps(CorrelatedErrors().__dict__))  # recorded whole
    cams = ring()
    masks = [gt_instance_mask(scenes["correlated"], c) for c in cams]
    objs = gt["objects"]
    px = np.array([[int((m == o["instance"]).sum()) for m in masks] for o in objs])
    flags = np.array([[_missed(errors, noise, 1, c, o, int(p)) for c, p in zip(cams, row)]
                      for o, row in zip(objs, px)])
    near, far = agreement(flags, 1), agreement(flags, len(cams) // 2)
    assert near > 0.8 and near > far + 0.08, (near, far)
    # drawn afresh in each view at each object's own rate, neighbours agree no more than any two
    fresh = np.random.default_rng(0).random(flags.shape) < flags.mean(1, keepdims=True)
    assert agreement(fresh, 1) < near - 0.1
    # smaller objects and hidden ones are missed more
    small = px < np.median(px[px > 0])
    assert flags[small & (px > 0)].mean() > flags[~small & (px > 0)].mean()


def test_view_term_correlation_falls_with_angle():
    errors = CorrelatedErrors(view_smooth=1.0, view_scale=0.5)
    a = np.linspace(0, 2 * np.pi, 73)[:-1]
    dirs = np.stack([np.cos(a), np.sin(a), np.zeros_like(a)], 1)
    f = np.array([[E.view_term(errors, 0, ("k", i), d) for d in dirs] for i in range(200)])
    corr = lambda s: float(np.mean(f * np.roll(f, -s, 1)) / np.mean(f * f))  # noqa: E731
    assert corr(1) > 0.9 and corr(36) < 0.3  # 5 degrees apart vs opposite sides
    assert abs(np.std(f) - 1.0) < 0.2


def test_a_misread_sentence_names_the_same_distractor_from_most_views(scenes):
    sd = scenes["correlated"]
    gt = json.loads((sd / "gt" / "scene.json").read_text())
    errors = CorrelatedErrors(misread=1.0, misread_views=0.9)  # every sentence misread, for the test
    sents = sorted({e["sentence"] for e in gt["referring"] if e["kind"] in ("attribute", "size")})
    det = simulated_referring(sd, sents, errors=errors, p_correct=1.0, p_distractor=0.0, jitter=0.0)
    clean = simulated_referring(sd, sents, p_correct=1.0, p_distractor=0.0, jitter=0.0)
    shared = 0
    for si in range(len(sents)):
        picks = {tuple(np.round(d.boxes[d.labels == si][0])) for d in det.images.values() if (d.labels == si).any()}
        right = {tuple(np.round(d.boxes[d.labels == si][0])) for d in clean.images.values() if (d.labels == si).any()}
        shared += len(picks & right) < 0.5 * len(picks)  # mostly not the target's boxes
    assert shared >= 0.7 * len(sents)


def test_scenes_without_correlated_errors_keep_their_detections(scenes):
    sd = scenes["independent"]
    gt = json.loads((sd / "gt" / "scene.json").read_text())
    assert "errors" not in gt and {"radius", "height"} <= set(gt["objects"][0])
    cats = gt["object_categories"]
    a = simulated_detections(sd, cats, seed=3)
    b = simulated_detections(sd, cats, seed=3, errors=None)
    assert all(np.array_equal(a.images[k].boxes, b.images[k].boxes) for k in a.images)
    c = simulated_detections(sd, cats, seed=3, errors=CorrelatedErrors())
    assert any(not np.array_equal(a.images[k].boxes, c.images[k].boxes) for k in a.images)
    with pytest.raises(ValueError, match="errors must be"):
        make_scene("tiny", 0, errors="sometimes")


def test_recorded_parameters_that_do_not_fit_are_one_line_naming_the_file(scenes, tmp_path):
    import shutil

    from gaussdet.errors import GaussDetError
    from gaussdet.synth.detector import SimulatedDetector

    sd = tmp_path / "scene"
    shutil.copytree(scenes["correlated"], sd)
    gt = json.loads((sd / "gt" / "scene.json").read_text())
    assert SimulatedDetector(sd).errors == CorrelatedErrors(**gt["errors"])
    gt["errors"]["sometimes"] = 1
    (sd / "gt" / "scene.json").write_text(json.dumps(gt))
    with pytest.raises(GaussDetError, match=r"'errors' does not fit CorrelatedErrors") as e:
        SimulatedDetector(sd)
    assert "scene.json" in str(e.value) and "\n" not in str(e.value)
