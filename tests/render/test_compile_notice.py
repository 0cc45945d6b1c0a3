"""The kernels' compile is announced once on a fresh install and never on a warm one, and
the kernels are cached in a user cache folder (or $NUMBA_CACHE_DIR), not inside the
package, so a read-only install compiles once (#25)."""

import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]

RENDER = r"""
import numpy as np, torch
from gaussdet.render import rasterize
rng = np.random.default_rng(0)
n = 200
means = torch.as_tensor(rng.uniform(-1, 1, (n, 3)) + [0, 0, 4], dtype=torch.float32)
quats = torch.nn.functional.normalize(torch.as_tensor(rng.normal(size=(n, 4)), dtype=torch.float32), dim=1)
scales = torch.full((n, 3), 0.05)
opac = torch.full((n,), 0.8)
colors = torch.rand(n, 3)
K = torch.tensor([[60.0, 0, 32], [0, 60.0, 24], [0, 0, 1]])
out = rasterize(means, quats, scales, opac, colors, torch.eye(4), K, 64, 48)
print("alpha", float(out.alphas.sum()) > 0)
"""


def _run(env_extra: dict, code: str) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if k not in ("NUMBA_CACHE_DIR", "GAUSSDET_CPU_BACKEND")}
    env.update(env_extra)
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    return subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=900)


def test_notice_once_on_a_fresh_cache_and_never_on_a_warm_one(tmp_path):
    env = {"NUMBA_CACHE_DIR": str(tmp_path / "nb")}
    fresh = _run(env, RENDER)
    assert fresh.returncode == 0, fresh.stderr[-3000:]
    assert "alpha True" in fresh.stdout
    notices = [ln for ln in fresh.stderr.splitlines() if "compiling the CPU renderer" in ln]
    assert len(notices) == 1, fresh.stderr[-3000:]
    assert "first use, about" in notices[0] and str(tmp_path / "nb") in notices[0]
    assert any((tmp_path / "nb").rglob("*.nbi")), "nothing was cached"
    warm = _run(env, RENDER)
    assert warm.returncode == 0, warm.stderr[-3000:]
    assert "compiling" not in warm.stderr, warm.stderr[-3000:]


def test_kernels_are_cached_in_the_user_cache_folder(tmp_path):
    """Without $NUMBA_CACHE_DIR: $XDG_CACHE_HOME/gaussdet/numba, whatever the package
    folder's permissions; other numba users keep numba's own setting."""
    code = ("import numba; from gaussdet.render import _numba; from gaussdet.grouping import features; "
            "print(_numba.kernel_cache_dir()); print(_numba._project_rows._cache._cache_path); "
            "print(features._adam_rows._cache._cache_path); print(repr(numba.config.CACHE_DIR))")
    p = _run({"XDG_CACHE_HOME": str(tmp_path)}, code)
    assert p.returncode == 0, p.stderr[-3000:]
    cache_dir, project_path, training_path, restored = p.stdout.splitlines()
    assert cache_dir == str(tmp_path / "gaussdet" / "numba")
    assert project_path.startswith(cache_dir)
    assert training_path.startswith(cache_dir)  # every kernel of the package, the training's too
    assert restored == "''"
    p = _run({"NUMBA_CACHE_DIR": str(tmp_path / "mine")}, code)
    assert p.stdout.splitlines()[0] == str(tmp_path / "mine")
