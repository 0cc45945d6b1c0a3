"""`gaussdet batch`: a manifest of scenes, in this process or on a local Ray, with the
worker and the driver killed mid-run."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numba
import pytest
import torch

from gaussdet.batch import BatchScene, load_manifest, point_classes
from gaussdet.cli import main
from gaussdet.errors import GaussDetError
from gaussdet.synth.scene import make_scene
from gaussdet.synth.write import write_scene

SEEDS = (5, 6, 7)


@pytest.fixture(scope="module")
def scenes(tmp_path_factory):
    """Three tiny synthetic scenes, a manifest over them, and each one run alone with
    `gaussdet run --threads 1` (the reference every batch must reproduce bit for bit)."""
    root = tmp_path_factory.mktemp("batch")
    entries = []
    for i, seed in enumerate(SEEDS):
        write_scene(make_scene("tiny", seed=seed), root / f"scene{i}", progress=False)
        gt = json.loads((root / f"scene{i}" / "gt" / "scene.json").read_text())
        entries.append({"name": f"s{i}", "scene": f"scene{i}", "labels": gt["object_categories"],
                        "referring": list(dict.fromkeys(e["sentence"] for e in gt["referring"][:3])),
                        "views": gt["eval_frames"], "lerf_labels": f"scene{i}/gt/lerf_ovs",
                        "ref_annotations": f"scene{i}/gt/ref_lerf"})
    manifest = root / "manifest.json"
    manifest.write_text(json.dumps({"defaults": {"mask_source": "simulated", "detector": "simulated",
                                                 "iterations": 40, "threads": 1}, "scenes": entries}))
    before = torch.get_num_threads(), numba.get_num_threads()
    try:
        for s in load_manifest(manifest):
            assert main(s.run_argv(root / "alone" / s.name)) == 0
    finally:
        torch.set_num_threads(before[0])
        numba.set_num_threads(before[1])
    return root, manifest


def scores(out: Path) -> dict:
    files = sorted(p for d in ("scores", "masks") for p in (out / d).rglob("*") if p.is_file())
    assert files
    return {str(p.relative_to(out)): p.read_bytes() for p in files}


def assert_same_as_alone(root: Path, batch_root: Path):
    for i in range(len(SEEDS)):
        a, b = scores(root / "alone" / f"s{i}"), scores(batch_root / f"s{i}")
        assert a.keys() == b.keys(), sorted(set(a) ^ set(b))[:5]
        assert [k for k in a if a[k] != b[k]] == []


def batch(manifest, out, *extra, **kw):
    return subprocess.run([sys.executable, "-m", "gaussdet", "batch", str(manifest), "--out", str(out), *extra],
                          capture_output=True, text=True, timeout=600, **kw)


def test_manifest_options_become_the_run_command_line(tmp_path):
    m = tmp_path / "m.json"
    m.write_text(json.dumps([{"name": "a", "scene": "sc", "labels": ["x", "y z"], "views": ["f1", "f2"],
                              "no_sbr": True, "occlusion_aware": False, "scannet_gt": "gt.ply"}]))
    (s,) = load_manifest(m)
    assert s.run_argv("R/a") == ["run", str(tmp_path / "sc"), "--out", "R/a", "--labels", "x;y z",
                                 "--views", "f1,f2", "--no-sbr"]
    assert s.truth == {"scannet_gt": str(tmp_path / "gt.ply")}  # ground truth is not a run option


@pytest.mark.parametrize("body,msg", [
    ("[", "not a JSON manifest"),
    ("[]", "lists no scenes"),
    ('[{"scene": "x"}]', "'name' must be a folder name"),
    ('[{"name": "../up", "scene": "x"}]', "'name' must be a folder name"),
    ('[{"name": "a", "scene": "x"}, {"name": "a", "scene": "y"}]', "used twice"),
    ('[{"name": "a"}]', "'scene' (a scene folder or PLY) is missing"),
    ('[{"name": "a", "scene": "x", "out": "elsewhere"}]', "'out' is not an option"),
    ('[{"name": "a", "scene": "x", "labels": {"a": 1}}]', "must be a string"),
    ('{"defaults": {"name": "a"}, "scenes": [{"name": "b", "scene": "x"}]}', "belong to each scene"),
    ('{"scene": []}', "a manifest is a list of scenes"),
])
def test_bad_manifest_is_one_line(tmp_path, body, msg):
    m = tmp_path / "m.json"
    m.write_text(body)
    with pytest.raises(GaussDetError) as e:
        load_manifest(m)
    assert msg in str(e.value) and str(m) in str(e.value)


def test_bad_scene_options_name_the_scene(tmp_path, capsys):
    m = tmp_path / "m.json"
    for entry, msg in [({"labels": "a", "lables": "b"}, "scene 'a': 'lables' is not an option of gaussdet run"),
                       ({"labels": "a", "topk": "many"}, "scene 'a': argument --topk: invalid int value"),
                       ({"mask_source": "simulated"}, "scene 'a': the following arguments are required: --labels"),
                       ({"labels": "a"}, "scene 'a': give --masks DIR")]:
        m.write_text(json.dumps([{"name": "a", "scene": "x", **entry}]))
        assert main(["batch", str(m), "--out", str(tmp_path / "R")]) == 2
        err = capsys.readouterr().err
        assert msg in err and str(m) in err and err.count("\n") == 1
    assert not (tmp_path / "R").exists()  # nothing ran


def test_without_ray_installed_the_flag_is_one_line(scenes, tmp_path, monkeypatch, capsys):
    _, manifest = scenes
    monkeypatch.setitem(sys.modules, "ray", None)  # import ray raises ImportError
    assert main(["batch", str(manifest), "--out", str(tmp_path / "R"), "--ray", "local"]) == 2
    assert "pip install 'gaussdet[ray]'" in capsys.readouterr().err
    assert not (tmp_path / "R").exists()


def test_ray_is_imported_only_when_asked_for():
    code = "import sys, gaussdet.cli, gaussdet.batch, gaussdet.distributed; assert 'ray' not in sys.modules"
    subprocess.run([sys.executable, "-c", code], check=True)


def test_point_classes_for_the_scannet_protocol():
    import numpy as np

    sc = [np.array([0.9, 0.2, 0.6, 0.0]), np.array([0.5, 0.8, 0.7, 0.1])]
    sel = [np.array([True, False, False, False]), np.array([True, True, True, False])]
    assert point_classes(sc, sel).tolist() == [1, 2, 2, 0]


def test_sequential_batch_equals_each_scene_alone_and_resumes(scenes, tmp_path):
    root, manifest = scenes
    out = tmp_path / "R"
    r = batch(manifest, out)
    assert r.returncode == 0, r.stderr[-2000:]
    assert_same_as_alone(root, out)
    summary = json.loads((out / "summary.json").read_text())
    assert [s["name"] for s in summary["scenes"]] == ["s0", "s1", "s2"]
    assert all(s["status"] == "done" and s["selected"] and s["threads"] == 1 for s in summary["scenes"])
    assert summary["mean"]["lerf_ovs_miou"]["scenes"] == 3 and 0.5 < summary["mean"]["lerf_ovs_miou"]["mean"] <= 1
    assert "| **mean** |" in (out / "summary.md").read_text()
    r = batch(manifest, out)
    assert r.returncode == 0 and r.stdout.count("skipped (finished)") == 3
    # A broken scene is reported and retried; it does not hide the others.
    data = json.loads(manifest.read_text())
    data["scenes"].append({"name": "broken", "scene": "no-such-scene", "labels": ["x"]})
    m2 = tmp_path / "m2.json"
    m2.write_text(json.dumps(data).replace('"scene0', f'"{root}/scene0').replace('"scene1', f'"{root}/scene1')
                  .replace('"scene2', f'"{root}/scene2'))
    r = batch(m2, out, "--retries", "1")
    assert r.returncode == 2 and "1 of 4 scenes failed: broken" in r.stderr and "Traceback" not in r.stderr
    rows = {s["name"]: s for s in json.loads((out / "summary.json").read_text())["scenes"]}
    assert rows["broken"]["status"] == "failed" and rows["broken"]["attempts"] == 2
    assert "no-such-scene" in rows["broken"]["error"]
    assert all(rows[f"s{i}"]["status"] == "skipped (finished)" for i in range(3))


def _ray_procs(title: str) -> list[int]:
    r = subprocess.run(["pgrep", "-f", title], capture_output=True, text=True)
    return [int(x) for x in r.stdout.split()]


def test_ray_batch_survives_a_killed_worker(scenes, tmp_path):
    pytest.importorskip("ray")
    root, manifest = scenes
    out = tmp_path / "R"
    p = subprocess.Popen([sys.executable, "-m", "gaussdet", "batch", str(manifest), "--out", str(out),
                          "--ray", "local", "--retries", "2"], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                         text=True, start_new_session=True)
    try:
        killed, t0 = [], time.time()
        # Kill the worker running s1 once it is mid-task (its masks written, its groups not yet).
        while not killed and p.poll() is None and time.time() - t0 < 300:
            pids = _ray_procs("ray::gaussdet:s1")
            if pids and (out / "s1" / "instance_masks").is_dir():
                os.kill(pids[0], signal.SIGKILL)
                killed = pids
            time.sleep(0.05)
        stdout, stderr = p.communicate(timeout=600)
    finally:
        _kill_group(p)
    assert killed, "the s1 task was never seen running"
    assert p.returncode == 0, stderr[-2000:]
    assert_same_as_alone(root, out)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["engine"] == "ray (local)" and all(s["status"] == "done" for s in summary["scenes"])


def _kill_marked(token: str) -> None:
    """Kill every process carrying ``token`` in its environment (the killed driver's Ray
    processes, whatever their process group) and wait until none is left."""
    for _ in range(100):
        pids = []
        for env in Path("/proc").glob("[0-9]*/environ"):
            try:
                if token.encode() in env.read_bytes():
                    pids.append(int(env.parent.name))
            except OSError:
                continue
        pids = [q for q in pids if q != os.getpid()]
        if not pids:
            return
        for q in pids:
            try:
                os.kill(q, signal.SIGKILL)
            except (ProcessLookupError, PermissionError):
                pass
        time.sleep(0.1)


@pytest.mark.skipif(not Path("/proc/self/environ").exists(), reason="finds the killed driver's processes in /proc")
def test_killed_driver_reruns_skipping_finished_scenes(scenes, tmp_path):
    pytest.importorskip("ray")
    root, manifest = scenes
    out = tmp_path / "R"
    token = f"GAUSSDET_KILLED_DRIVER_TEST={os.getpid()}-{time.time_ns()}"
    env = {**os.environ, token.split("=")[0]: token.split("=")[1]}
    p = subprocess.Popen([sys.executable, "-m", "gaussdet", "batch", str(manifest), "--out", str(out),
                          "--ray", "local"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                         start_new_session=True, env=env)
    try:
        t0 = time.time()
        while p.poll() is None and time.time() - t0 < 300 and not list(out.glob("*/.gaussdet/batch.json")):
            time.sleep(0.05)
        p.send_signal(signal.SIGKILL)  # the driver
        p.wait()
    finally:
        _kill_group(p)
        # Its Ray workers may outlive it and finish the scene in flight (a user's rerun would then
        # skip that one too); here they are stopped, so that what finished is known.
        _kill_marked(token)
    finished = sorted(d.parent.parent.name for d in out.glob("*/.gaussdet/batch.json"))
    assert finished and not (out / "summary.json").exists()
    r = batch(manifest, out, "--ray", "local", start_new_session=True)
    assert r.returncode == 0, r.stderr[-2000:]
    rows = {s["name"]: s for s in json.loads((out / "summary.json").read_text())["scenes"]}
    assert sorted(n for n, s in rows.items() if s["status"] == "skipped (finished)") == finished
    assert all(s["status"] in ("done", "skipped (finished)") for s in rows.values())
    assert_same_as_alone(root, out)


def _kill_group(p):
    """Ray's helper processes live in the driver's session: leave none behind."""
    try:
        os.killpg(p.pid, signal.SIGKILL)
    except (ProcessLookupError, PermissionError):
        pass
    p.wait()


def test_batch_scene_argv_keeps_numbers_and_lists():
    s = BatchScene("a", {"scene": "/x", "topk": 3, "queries": ["a", "b"], "threshold": 0.2})
    assert s.run_argv("o") == ["run", "/x", "--out", "o", "--topk", "3", "--queries", "a;b", "--threshold", "0.2"]


def _free_port(lo=20000, hi=30000):
    import random
    import socket

    for port in random.Random(os.getpid()).sample(range(lo, hi), 200):
        with socket.socket() as s:
            try:
                s.bind(("127.0.0.1", port))
            except OSError:
                continue
            return port
    raise RuntimeError("no free port")


def test_batch_joins_a_running_cluster(scenes, tmp_path):
    """`ray start --head`, then the batch joins it by the head's address (as a driver on a
    cluster node does; the README's ray:// client form goes through Ray's client server)."""
    pytest.importorskip("ray")
    root, manifest = scenes
    ray_bin = Path(sys.executable).with_name("ray")
    gcs = _free_port()
    env = {**os.environ, "RAY_USAGE_STATS_ENABLED": "0"}
    subprocess.run([str(ray_bin), "start", "--head", "--port", str(gcs), "--num-cpus", "2", "--include-dashboard",
                    "false"], check=True, capture_output=True, env=env, timeout=120)
    try:
        r = batch(manifest, tmp_path / "R", "--ray", f"127.0.0.1:{gcs}")
    finally:
        subprocess.run([str(ray_bin), "stop", "--force"], capture_output=True, env=env, timeout=120)
    assert r.returncode == 0, r.stderr[-2000:]
    assert_same_as_alone(root, tmp_path / "R")
    assert json.loads((tmp_path / "R" / "summary.json").read_text())["engine"] == f"ray (127.0.0.1:{gcs})"
