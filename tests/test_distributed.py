"""`gaussdet detect --ray` and `gaussdet masks --ray`: the images spread over a local Ray
actor pool give the files of a run in one process, through the same resumable cache."""

import subprocess
import sys

import numpy as np
import pytest

from gaussdet.synth.scene import make_scene
from gaussdet.synth.write import write_scene

pytest.importorskip("ray")


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    out = tmp_path_factory.mktemp("dist") / "scene"
    write_scene(make_scene("tiny", seed=5), out, progress=False)
    return out


def gaussdet(*args):
    r = subprocess.run([sys.executable, "-m", "gaussdet", *map(str, args)], capture_output=True, text=True,
                       timeout=600, start_new_session=True)
    assert r.returncode == 0, r.stderr[-2000:]
    return r


def test_detect_on_a_ray_pool_equals_one_process_and_resumes(scene, tmp_path):
    prompts = "bottle;vase;candle"
    gaussdet("detect", scene, "--detector", "simulated", "--prompts", prompts, "--out", tmp_path / "one" / "d.json")
    out = tmp_path / "ray" / "d.json"
    r = gaussdet("detect", scene, "--detector", "simulated", "--prompts", prompts, "--out", out, "--ray", "local",
                 "--workers", "2", "--batch-size", "3")
    assert "SIMULATED" in r.stdout  # said on the Ray path too
    assert out.read_bytes() == (tmp_path / "one" / "d.json").read_bytes()
    cache = sorted((tmp_path / "ray" / ".gaussdet_detect_cache").rglob("*.json"))
    assert len(cache) == 12 * 3  # one entry per (prompt, image): the simulated detector is per prompt
    # Resume: a lost entry is recomputed, finished ones are not touched.
    cache[0].unlink()
    before = {p: p.stat().st_mtime_ns for p in cache[1:]}
    gaussdet("detect", scene, "--detector", "simulated", "--prompts", prompts, "--out", out, "--ray", "local")
    assert cache[0].is_file() and before == {p: p.stat().st_mtime_ns for p in cache[1:]}
    assert out.read_bytes() == (tmp_path / "one" / "d.json").read_bytes()


def test_masks_on_a_ray_pool_equal_one_process(scene, tmp_path):
    gaussdet("masks", scene, "--source", "classical", "--out", tmp_path / "one")
    gaussdet("masks", scene, "--source", "classical", "--out", tmp_path / "ray", "--ray", "local", "--workers", "2")
    one = sorted((tmp_path / "one").glob("*_s.npy"))
    assert len(one) == 12
    for p in one:
        np.testing.assert_array_equal(np.load(p), np.load(tmp_path / "ray" / p.name))


def test_ray_errors_are_one_line(scene, tmp_path):
    r = subprocess.run([sys.executable, "-m", "gaussdet", "masks", str(scene), "--source", "simulated", "--out",
                        str(tmp_path / "m"), "--ray", "local"], capture_output=True, text=True)
    assert r.returncode == 2 and "--ray spreads the sam, sam2 and classical mask sources" in r.stderr
    r = subprocess.run([sys.executable, "-m", "gaussdet", "detect", str(scene), "--detector", "simulated",
                        "--prompts", "bottle", "--out", str(tmp_path / "d.json"), "--ray", "local", "--workers", "0"],
                       capture_output=True, text=True)
    assert r.returncode == 2 and "--workers must be >= 1" in r.stderr and "Traceback" not in r.stderr
