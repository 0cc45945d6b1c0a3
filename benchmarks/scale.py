"""LeRF scale: every stage of ``gaussdet run`` timed on a 1M-Gaussian scene with 200 views.

The scene: gsplat's garden points densified to 1,006,065 Gaussians in the same extent
(9 jittered copies at half scale), 200 cameras on a ring around it at 986x728 (a LeRF
scene), three grouping levels of 100 / 300 / 600 groups (k-means of the centres), and
simulated detections (a box around the projected centres of 12 random groups per view,
10 labels). No image is rendered for the timing; masks are given (the paper's SAM stage
is excluded) as label maps of the level groups rendered at the mask resolution.

Each stage is run on a sample and extrapolated linearly to the whole run; the JSON says
what each timing covered and how it was scaled (``measured``, ``scale``, ``projected_s``),
and the peak resident memory while the stage ran. Each timing is the best of ``--repeats``
runs (3): on a shared machine single runs moved by 20-40% from one run to the next.
Render-bound stages are measured with both CPU backends in the same run: the numba kernel
(the default) and today's torch compositor (``--baseline``, the reference), so every
speed-up is a ratio measured side by side. Detection is excluded (it is the detector's
time: see benchmarks/detect.py).

    python benchmarks/scale.py [--threads 2] [--views 200] [--sample-views 3] [--repeats 3]
"""

from __future__ import annotations

import argparse
import os
import resource
import sys
import threading
import time
from pathlib import Path

import numba
import numpy as np
import torch
from sklearn.cluster import KMeans

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from benchmarks._common import emit, machine  # noqa: E402
from benchmarks.kernel import scene as kernel_scene  # noqa: E402
from gaussdet.grouping.cluster import hdbscan_labels, level_views  # noqa: E402
from gaussdet.grouping.features import FeatureConfig, prepare_targets, train_instance_features  # noqa: E402
from gaussdet.grouping.weights import view_weights  # noqa: E402
from gaussdet.io.cameras import Camera, intrinsics, look_at  # noqa: E402
from gaussdet.io.detections import Detections, ImageDetections  # noqa: E402
from gaussdet.masks.langsplat import MaskSet  # noqa: E402
from gaussdet.query.knn import NeighborIndex  # noqa: E402
from gaussdet.query.score import QueryConfig, score_query  # noqa: E402
from gaussdet.render.view import render_label_map, render_view  # noqa: E402
from gaussdet.vasd.stats import VASDConfig, compute_levels_view_stats  # noqa: E402
from gaussdet.vasd.vasd import vasd_from_stats  # noqa: E402

LEVELS = {"s": 600, "m": 300, "l": 100}
W, H = 986, 728
MASK_SIDE = 120
ITERATIONS = 400  # gaussdet run's default instance-feature iterations
N_LABELS = 10


class Peak:
    """Peak resident memory (sampled every 5 ms) while a block runs."""

    def __enter__(self):
        self.peak = self._rss()
        self._stop = threading.Event()
        self._th = threading.Thread(target=self._run, daemon=True)
        self._th.start()
        self.t0 = time.perf_counter()
        return self

    def __exit__(self, *a):
        self.seconds = time.perf_counter() - self.t0
        self._stop.set()
        self._th.join()

    def _run(self):
        while not self._stop.is_set():
            self.peak = max(self.peak, self._rss())
            time.sleep(0.005)

    @staticmethod
    def _rss() -> float:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * resource.getpagesize() / 2**20


def ring_cameras(means: np.ndarray, n: int) -> list[Camera]:
    c = np.median(means, 0)
    r = float(np.percentile(np.linalg.norm(means[:, :2] - c[:2], axis=1), 60)) * 2.2
    cams = []
    for i in range(n):
        a = 2 * np.pi * i / n
        eye = c + np.array([r * np.cos(a), r * np.sin(a), 0.35 * r * (1 + 0.3 * np.sin(3 * a))])
        cams.append(Camera(f"view_{i:04d}", look_at(eye, c), intrinsics(0.8 * W, 0.8 * W, W / 2, H / 2), W, H))
    return cams


REPEATS = 3  # every timing is the best of this many (a shared machine's slow spells move single runs by 20-40%)


def timed(fn):
    """(result, best seconds of REPEATS runs, peak resident MB over them)."""
    best, peak = float("inf"), 0.0
    for _ in range(REPEATS):
        with Peak() as p:
            out = fn()
        best, peak = min(best, p.seconds), max(peak, p.peak)
    return out, best, peak


def stage(name, measured, scale, fn, report):
    out, sec, peak = timed(fn)
    report[name] = {"measured": measured + (f", best of {REPEATS}" if REPEATS > 1 else ""), "measured_s": round(sec, 3),
                    "scale": round(scale, 2), "projected_s": round(sec * scale, 1), "peak_rss_mb": round(peak, 1)}
    return out


def main() -> None:
    global REPEATS
    ap = argparse.ArgumentParser()
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--views", type=int, default=200)
    ap.add_argument("--sample-views", type=int, default=3)
    ap.add_argument("--repeats", type=int, default=REPEATS, help="each timing is the best of this many runs")
    ap.add_argument("--train-iterations", type=int, default=16,
                    help="instance-feature iterations timed (and half as many, for the one-off part)")
    args = ap.parse_args()
    REPEATS = max(1, args.repeats)
    torch.set_num_threads(args.threads)
    numba.set_num_threads(args.threads)
    t_all = time.perf_counter()
    st, _, _ = kernel_scene("lerf")
    n = len(st)
    means = st.means.numpy()
    cams = ring_cameras(means, args.views)
    V, S = len(cams), args.sample_views
    sample = [cams[i * V // S] for i in range(S)]
    sub = np.random.default_rng(0).choice(n, 30000, replace=False)
    levels = {lv: KMeans(k, n_init=1, random_state=0).fit(means[sub]).predict(means).astype(np.int32)
              for lv, k in LEVELS.items()}
    rep: dict = {}

    # grouping: view weights at the mask resolution, instance-feature training, clustering
    small = [c.scaled(MASK_SIDE / W) for c in sample]
    maps = {}
    for c in small:
        lm = [render_label_map(st, c, torch.as_tensor(levels[lv]), LEVELS[lv])[0].numpy() for lv in ("s", "m", "l")]
        maps[c.name] = np.stack([lm[1]] + lm).astype(np.int32)
    ms = MaskSet(maps, small[0].width, small[0].height, "rendered level groups")
    fcfg = FeatureConfig(iterations=args.train_iterations)
    for be in ("torch", "numba"):  # the sparse pixel weights, both backends; numba's are used below
        os.environ["GAUSSDET_CPU_BACKEND"] = be
        weights = stage(f"grouping: view weights ({be})", f"{S} views", V / S,
                        lambda: view_weights(st, small, progress=False), rep)
    targets, lv_names = prepare_targets(ms, small, fcfg)
    # Training: timed at two lengths, so the one-off work (initialisation, the optimiser's
    # final catch-up) is not multiplied with the iterations; the reference (torch's dense
    # Adam over all Gaussians, the trainer before #25) in the same run.
    def train(name, sparse):
        times = {}
        for it in (args.train_iterations // 2, args.train_iterations):
            out, sec, peak = timed(lambda: train_instance_features(
                st, weights, targets, lv_names, FeatureConfig(iterations=it, sparse_step=sparse), progress=False)[0])
            times[it] = (sec, peak)
        (i1, (t1, _)), (i2, (t2, _)) = sorted(times.items())
        per_it = (t2 - t1) / (i2 - i1)
        once = max(t1 - i1 * per_it, 0.0)
        rep[name] = {"measured": f"{i1} and {i2} iterations (one-off + per iteration), best of {REPEATS} each",
                     "measured_s": round(t2, 3),
                     "scale": round((once + ITERATIONS * per_it) / t2, 2),
                     "projected_s": round(once + ITERATIONS * per_it, 1), "per_iteration_s": round(per_it, 4),
                     "one_off_s": round(once, 2), "peak_rss_mb": round(max(p for _, p in times.values()), 1)}
        return out

    feats = train("grouping: instance features", True)
    train("grouping: instance features (reference: dense Adam, all Gaussians)", False)
    # Prototypes and back-projected features of all levels (one render a view): timed over
    # the sample views and over them twice, so the one-off work on all Gaussians (the
    # normalisations, the accumulators) is not multiplied with the views.
    group_t, _ = prepare_targets(ms, small, fcfg, dedup=False)  # what clustering reads, as in the run
    times = {}
    level_views(feats, weights[:1], group_t[:1], lv_names, False)  # warm-up: first-use costs are not the stage's
    for k in (1, 2):
        _, sec, peak = timed(lambda: level_views(feats, weights * k, group_t * k, lv_names, False))
        times[k * S] = (sec, peak)
    per_view = max(times[2 * S][0] - times[S][0], 0.0) / S
    once = max(times[S][0] - S * per_view, 0.0)
    rep["grouping: mask prototypes + assignment"] = {
        "measured": f"{S} and {2 * S} views (one-off + per view), best of {REPEATS} each",
        "measured_s": round(times[2 * S][0], 3),
        "scale": round((once + V * per_view) / times[2 * S][0], 2), "projected_s": round(once + V * per_view, 1),
        "per_view_s": round(per_view, 4), "one_off_s": round(once, 2),
        "peak_rss_mb": round(max(p for _, p in times.values()), 1)}
    protos = np.random.default_rng(0).normal(size=(V * 60, 24)).astype(np.float64)
    protos /= np.linalg.norm(protos, axis=1, keepdims=True)
    stage("grouping: HDBSCAN", f"{len(protos)} prototypes x 1 level", 3,
          lambda: hdbscan_labels(protos, 5, 0.2), rep)

    # VASD view statistics, both backends. The default (occlusion-aware significance) renders
    # each view once for all three levels; the paper's isolated-groups significance takes one
    # pass per view and level (its numba cost: the per-level lines).
    cfg = VASDConfig()
    stats = {}
    for be in ("numba", "torch"):
        os.environ["GAUSSDET_CPU_BACKEND"] = be
        got = stage(f"VASD views ({be}, levels s, m, l)", f"{S} views", V / S,
                    lambda: compute_levels_view_stats(st, sample, levels, cfg, progress=False), rep)
        stats.update({(be, lv): vs for lv, vs in got.items()})
    os.environ["GAUSSDET_CPU_BACKEND"] = "numba"
    for lv in ("s", "m", "l"):
        stage(f"VASD views, paper setting (isolated groups; numba, level {lv})", f"{S} views", V / S,
              lambda: compute_levels_view_stats(st, sample, {lv: levels[lv]}, cfg.paper(), progress=False), rep)

    # label maps + VASD: simulated boxes around the projected centres of random groups
    rng = np.random.default_rng(1)
    det = Detections([f"label {i}" for i in range(N_LABELS)], {})
    for c in sample:
        vs = stats["numba", "m"]
        i = vs.view_names.index(c.name)
        boxes, labs = [], []
        for gr in rng.choice(LEVELS["m"], 12, replace=False):
            b = vs.boxes[i, gr]
            if np.isfinite(b).all():
                boxes.append(b)
                labs.append(int(rng.integers(N_LABELS)))
        det.images[c.name] = ImageDetections(np.asarray(boxes, np.float32).reshape(-1, 4), np.asarray(labs, np.int64),
                                             np.full(len(labs), np.nan, np.float32), W, H)
    vasds = stage("label maps + VASD (3 levels)", f"{S} views", V / S,
                  lambda: {lv: vasd_from_stats(stats["numba", lv], det, cfg) for lv in ("s", "m", "l")}, rep)
    index = stage("kNN graph", "all Gaussians", 1, lambda: NeighborIndex.build(means, 16), rep)
    ids = {lv: levels[lv] for lv in ("s", "m", "l")}
    dists = {lv: v.ensemble for lv, v in vasds.items()}

    def queries():
        out = []
        for q in range(N_LABELS):
            try:
                out.append(score_query(f"label {q}", ids, dists, 1 + q, index, QueryConfig()))
            except Exception:  # a label no group supports: its selection is empty (as in the pipeline)
                pass
        return out

    res = stage("queries (10)", "all 10", 1, queries, rep)
    sel = torch.as_tensor(np.stack([r.selected for r in res] or [np.zeros(n, bool)], 1).astype(np.float32))
    for be in ("numba", "torch"):
        stage(f"output masks ({be}, 10 views)", "2 views", 5,
              lambda: [render_view(st, c, features=sel, backend=be) for c in sample[:2]], rep)

    def total(be):
        return sum(v["projected_s"] for k, v in rep.items() if "(reference" not in k and "paper setting" not in k
                   and not ((be == "numba" and "torch" in k) or (be == "torch" and "numba" in k)))

    emit({
        "benchmark": "scale",
        "machine": {**machine(), "numba": numba.__version__},
        "scene": {"gaussians": n, "views": V, "size": [W, H], "levels": LEVELS, "mask_side": MASK_SIDE,
                  "labels": N_LABELS, "masks": "given (SAM excluded)", "detection": "excluded (simulated boxes)"},
        "stages": rep,
        "projected_run_minus_detection_s": {"numba": round(total("numba"), 1), "torch": round(total("torch"), 1)},
        "speedup_vasd_views_numba_over_torch": round(
            rep["VASD views (torch, levels s, m, l)"]["projected_s"] / rep["VASD views (numba, levels s, m, l)"]["projected_s"], 2),
        "projected_paper_setting_vasd_views_s": round(sum(
            rep[f"VASD views, paper setting (isolated groups; numba, level {lv})"]["projected_s"] for lv in "sml"), 1),
        "speedup_instance_features_over_reference": round(
            rep["grouping: instance features (reference: dense Adam, all Gaussians)"]["projected_s"]
            / rep["grouping: instance features"]["projected_s"], 2),
        "benchmark_seconds": round(time.perf_counter() - t_all, 1),
        "targets": {"projected_run_minus_detection_s_cpu": 3600, "projected_run_minus_detection_s_issue_25": 360,
                    "instance_features_projected_s": 120},
    })


if __name__ == "__main__":
    main()
