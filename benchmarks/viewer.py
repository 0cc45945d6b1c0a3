"""Viewer cost for a 1M-Gaussian scene, server side (viser): building and sending the
splats (covariances included) and one query highlight (recolouring every splat in place).
The browser's own drawing time depends on its GPU and is not measured here.

    python benchmarks/viewer.py [--n 1000000]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from benchmarks._common import emit, machine  # noqa: E402


def main() -> None:
    import viser

    from gaussdet.viewer.app import HIGHLIGHT, covariances, port_free

    ap = argparse.ArgumentParser()
    ap.add_argument("--n", type=int, default=1_000_000)
    args = ap.parse_args()
    rng = np.random.default_rng(0)
    n = args.n
    means = rng.normal(size=(n, 3)).astype(np.float32)
    scales = rng.uniform(0.002, 0.02, (n, 3)).astype(np.float32)
    quats = rng.normal(size=(n, 4)).astype(np.float32)
    rgb = rng.uniform(0, 1, (n, 3)).astype(np.float32)
    op = rng.uniform(0.2, 1, (n, 1)).astype(np.float32)
    port = next(p for p in range(8300, 8400) if port_free("127.0.0.1", p))
    import contextlib

    with contextlib.redirect_stdout(sys.stderr):  # viser prints a banner; stdout is the JSON
        server = viser.ViserServer(host="127.0.0.1", port=port, verbose=False)
    t = time.perf_counter()
    cov = covariances(scales, quats)
    h = server.scene.add_gaussian_splats("/scene", centers=means, covariances=cov, rgbs=rgb, opacities=op)
    t_load = time.perf_counter() - t
    sel = rng.random(n) < 0.02
    times = []
    for _ in range(5):
        t = time.perf_counter()
        c = rgb * 0.35
        c[sel] = 0.35 * rgb[sel] + 0.65 * HIGHLIGHT
        h.rgbs = c
        times.append(time.perf_counter() - t)
    with contextlib.redirect_stdout(sys.stderr):
        server.stop()
    emit({"benchmark": "viewer", "machine": machine(), "gaussians": n,
          "splats_build_and_send_s": round(t_load, 2), "highlight_update_s_median": round(float(np.median(times)), 3),
          "note": "server side only; add the query itself (benchmarks/vasd.py --part latency)",
          "targets": {"load_s": 10, "highlight_s": 1}})


if __name__ == "__main__":
    main()
