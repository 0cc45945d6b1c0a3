"""The one-line compile notice (gaussdet/utils/jit.py): once for a kernel set that must
compile, never once it is cached; the mask-scoring kernels announce their compile too."""

import logging
import os
import subprocess
import sys
from pathlib import Path

from gaussdet.utils import jit

ROOT = Path(__file__).resolve().parents[2]

MASKS = r"""
import numpy as np
from gaussdet.masks import _upscale_kernels as uk
low = np.random.default_rng(0).normal(size=(2, 16, 16)).astype(np.float32)
taps = uk.composite_taps(16, 64, 60, 30)
counts, _ = uk.mask_stats(low, taps, taps, 0.0)
print("counted", int(counts[:, 2].sum()) == int(uk.mask_bitmaps(low, taps, taps, 0.0).sum()))
"""


def _run(cache: Path) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if k != "NUMBA_CACHE_DIR"}
    env.update(NUMBA_CACHE_DIR=str(cache), PYTHONPATH=str(ROOT) + os.pathsep + env.get("PYTHONPATH", ""))
    return subprocess.run([sys.executable, "-c", MASKS], env=env, capture_output=True, text=True, timeout=600)


def test_mask_kernels_announce_their_compile_once_and_not_when_cached(tmp_path):
    fresh = _run(tmp_path / "nb")
    assert fresh.returncode == 0, fresh.stderr[-3000:]
    assert "counted True" in fresh.stdout
    notices = [ln for ln in fresh.stderr.splitlines() if "compiling the mask-scoring kernels" in ln]
    assert len(notices) == 1, fresh.stderr[-3000:]
    assert "first use, about" in notices[0] and str(tmp_path / "nb") in notices[0]
    warm = _run(tmp_path / "nb")
    assert warm.returncode == 0, warm.stderr[-3000:]
    assert "compiling" not in warm.stderr, warm.stderr[-3000:]


def test_announce_compile_names_only_what_must_compile(monkeypatch):
    monkeypatch.setattr(jit, "_ANNOUNCED", set())
    monkeypatch.setattr(jit, "kernel_cached", lambda compiled: compiled)  # a kernel here: compiled or not
    lines = []
    handler = logging.Handler()
    handler.emit = lambda record: lines.append(record.getMessage())
    jit.logger.addHandler(handler)
    try:
        jit.announce_compile("the test kernels", {"a": True, "b": True}, {"a": 5.0})
        assert not lines  # every kernel compiled already: no line
        jit.announce_compile("other kernels", {"a": False, "b": True, "c": False},
                             {"a": 2.6, "b": 9.0})
        jit.announce_compile("other kernels", {"a": False}, {"a": 2.6})  # once a process
    finally:
        jit.logger.removeHandler(handler)
    assert len(lines) == 1
    assert lines[0].startswith("compiling other kernels (first use, about 4 s")  # 2.6 + 1 for c, not b's 9
