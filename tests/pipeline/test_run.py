import json
from dataclasses import replace
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from gaussdet.cli import main
from gaussdet.pipeline import Pipeline
from gaussdet.synth.scene import make_scene
from gaussdet.synth.write import write_scene


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    out = tmp_path_factory.mktemp("pipe_scene")
    write_scene(make_scene("tiny", seed=5), out, progress=False)
    return out


def run_args(scene, out, extra=()):
    gt = json.loads((scene / "gt" / "scene.json").read_text())
    labels = ";".join(gt["object_categories"])
    sents = ";".join(dict.fromkeys(e["sentence"] for e in gt["referring"][:4]))
    return [sys.executable, "-m", "gaussdet", "run", str(scene), "--out", str(out), "--mask-source", "simulated",
            "--detector", "simulated", "--labels", labels, "--referring", sents, "--iterations", "60",
            "--views", ",".join(gt["eval_frames"]), *extra]


def outputs(out: Path) -> dict:
    files = sorted(p for d in ("scores", "masks", "segments") for p in (out / d).rglob("*") if p.is_file())
    return {str(p.relative_to(out)): p.read_bytes() for p in files}


def test_interrupted_run_resumes_to_identical_outputs(scene, tmp_path):
    ref = tmp_path / "ref"
    r = subprocess.run(run_args(scene, ref), capture_output=True, text=True)
    assert r.returncode == 0, r.stderr[-2000:]
    assert "SIMULATED" in r.stdout  # the simulated sources say what they are
    out = tmp_path / "out"
    # Kill the run twice at different stages: during grouping, then during VASD.
    for marker in ("instance_masks/done.key", "grouping/groups.npz.key"):
        p = subprocess.Popen(run_args(scene, out), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        t0 = time.time()
        while not (out / marker).exists() and p.poll() is None and time.time() - t0 < 300:
            time.sleep(0.05)
        if p.poll() is None:
            p.send_signal(signal.SIGKILL)
        p.wait()
    r = subprocess.run(run_args(scene, out), capture_output=True, text=True)
    assert r.returncode == 0, r.stderr[-2000:]
    a, b = outputs(ref), outputs(out)
    assert a.keys() == b.keys() and len(a) > 10
    assert all(a[k] == b[k] for k in a), [k for k in a if a[k] != b[k]][:5]
    # no temporary files left behind
    assert not [p for p in out.rglob("*.tmp*")]


def test_query_command_and_errors(scene, tmp_path):
    out = tmp_path / "q"
    assert subprocess.run(run_args(scene, out), capture_output=True).returncode == 0
    gt = json.loads((scene / "gt" / "scene.json").read_text())
    cat = gt["object_categories"][0]
    r = subprocess.run([sys.executable, "-m", "gaussdet", "query", str(out), cat, "--segments"], capture_output=True, text=True)
    assert r.returncode == 0 and "Gaussians selected" in r.stdout, r.stderr
    s = np.load(out / "scores" / f"{cat}.npy")
    assert s.max() == pytest.approx(1.0, abs=1e-6) and (out / "segments" / f"{cat}.ply").is_file()
    r = subprocess.run([sys.executable, "-m", "gaussdet", "query", str(tmp_path), cat], capture_output=True, text=True)
    assert r.returncode == 2 and "no run.json" in r.stderr and "Traceback" not in r.stderr


@pytest.mark.parametrize("case", ["unknown_query", "empty_labels", "no_detector", "bad_detections", "unwritable"])
def test_run_bad_input(scene, tmp_path, case, capsys):
    args = run_args(scene, tmp_path / "o")
    if case == "unknown_query":
        args += ["--queries", "purple elephant"]
    elif case == "empty_labels":
        args[args.index("--labels") + 1] = " ; "
    elif case == "no_detector":
        i = args.index("--detector")
        del args[i : i + 2]
    elif case == "bad_detections":
        (tmp_path / "d.json").write_text("{broken")
        i = args.index("--detector")
        args[i : i + 2] = ["--detections", str(tmp_path / "d.json")]
    elif case == "unwritable":
        (tmp_path / "file").write_text("x")
        args[args.index("--out") + 1] = str(tmp_path / "file" / "sub")
    t = time.perf_counter()
    assert main(args[3:]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err and err[-1].startswith("gaussdet: error:")
    assert time.perf_counter() - t < 5  # refused before any heavy stage


def test_query_over_a_run_with_imported_laga_groups(scene, tmp_path):
    import torch


    # A LaGa model folder whose groups are the scene's true instances (one level).
    inst = np.load(scene / "gt" / "gaussians.npz")["instance_ids"]
    ids = np.where(inst >= 0, inst, inst.max() + 1)
    d = tmp_path / "laga" / "point_cloud" / "iteration_30000"
    d.mkdir(parents=True)
    torch.save([torch.nn.functional.one_hot(torch.as_tensor(ids).long()).float()], d / "multi_lvl_seg_scores.pth")
    out = tmp_path / "o"
    r = subprocess.run(run_args(scene, out, ["--groups", str(tmp_path / "laga")]), capture_output=True, text=True)
    assert r.returncode == 0, r.stderr[-2000:]
    gt = json.loads((scene / "gt" / "scene.json").read_text())
    cat = gt["object_categories"][0]
    res = Pipeline.open(out, log=lambda *a: None, progress=False).answer(cat)
    want = np.isin(inst, [o["instance"] for o in gt["objects"] if o["category"] == cat])
    assert res.selected.sum() > 0 and (res.selected & want).sum() / (res.selected | want).sum() > 0.5


def test_single_label_space_answers_each_label_as_a_run_of_that_label_alone(tmp_path):
    """The paper's single-label ablation: a label's VASD from its own boxes against the
    background, as if the run's label space held that label only."""
    from gaussdet import DetectorConfig, RunConfig, open_scene
    from gaussdet.grouping.build import GroupingConfig
    from gaussdet.vasd.stats import VASDConfig
    from tests.helpers import tiny_synth_scene

    sc, gt, ids = tiny_synth_scene(tmp_path, seed=3)
    labels = gt["object_categories"]
    base = RunConfig(labels=labels, queries=labels, detector=DetectorConfig(name="simulated"),
                     grouping=GroupingConfig(given=str(ids)), vasd=VASDConfig(label_space="single"))
    single = Pipeline(open_scene(sc), base, tmp_path / "single", progress=False, log=lambda *a: None)
    results = single.answer_queries()
    everything = Pipeline(open_scene(sc), replace(base, vasd=VASDConfig()), tmp_path / "all", progress=False,
                          log=lambda *a: None).answer_queries()
    differ = 0
    for q in labels:
        alone = Pipeline(open_scene(sc), replace(base, labels=(q,), queries=(q,), vasd=VASDConfig()),
                         tmp_path / "all", progress=False, log=lambda *a: None)
        np.testing.assert_allclose(results[q].scores, alone.answer(q).scores, atol=1e-6)
        np.testing.assert_allclose(single.answer(q).scores, results[q].scores, atol=1e-6)
        differ += not np.allclose(everything[q].scores, results[q].scores)
    assert differ > 0  # the other labels' boxes painted over this one's change some answer
    with pytest.raises(Exception, match="label_space"):
        VASDConfig(label_space="one")


def test_masks_made_another_way_are_made_again_and_kept_while_only_the_detector_changes(tmp_path):
    from gaussdet import DetectorConfig, MaskConfig, RunConfig, open_scene
    from gaussdet.utils.atomic import write_json
    from tests.helpers import tiny_synth_scene

    sc, gt, _ = tiny_synth_scene(tmp_path, seed=4)
    cfg = RunConfig(labels=gt["object_categories"], masks=MaskConfig(source="simulated"),
                    detector=DetectorConfig(name="simulated"))

    def masks():
        d = Pipeline(open_scene(sc), cfg, tmp_path / "out", progress=False, log=lambda *a: None).masks()
        return {f.name: (f.stat().st_mtime_ns, np.load(f)) for f in sorted(d.glob("*_s.npy"))}

    first = masks()
    p = sc / "gt" / "scene.json"
    write_json(p, {**gt, "detector_noise": {"miss_rate": 0.5}})  # the detectors' noise: the same masks
    assert {k: v[0] for k, v in masks().items()} == {k: v[0] for k, v in first.items()}
    write_json(p, {**gt, "mask_noise": {"surface_cell": 0.2}})  # the masks' own noise: every file again
    again = masks()
    assert again.keys() == first.keys()
    assert sum(not np.array_equal(again[k][1], first[k][1]) for k in first) == len(first)
