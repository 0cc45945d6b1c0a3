"""Grouping quality and speed on the synthetic scenes (simulated SAM-like masks).

Quality against the ground-truth instances, per level: mean over objects of the
best-matching group's IoU (over Gaussians that some view sees) and the adjusted Rand
index over object Gaussians; for the default assignment ("rendered") and LaGa's
("feature"); and how it degrades as mask noise grows. Speed: training iterations per
second and total grouping time.

    python benchmarks/grouping.py [--presets small,cluttered] [--iterations 400]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from benchmarks._common import emit, machine  # noqa: E402


def quality(groups_levels, gt, seen) -> dict:
    from sklearn.metrics import adjusted_rand_score

    out = {}
    obj = gt >= 0
    for lv, v in groups_levels.items():
        ious = []
        for i in range(gt.max() + 1):
            m = (gt == i) & seen
            if not m.any():
                continue
            best = 0.0
            for j in np.unique(v[m]):
                gj = (v == j) & seen
                best = max(best, (m & gj).sum() / (m | gj).sum())
            ious.append(best)
        out[lv] = {"best_match_iou": round(float(np.mean(ious)), 4),
                   "ari": round(float(adjusted_rand_score(gt[obj], v[obj])), 4), "groups": int(v.max() + 1)}
    return out


def run(preset: str, iterations: int, noise_levels, seed: int = 0, reference: bool = False) -> dict:
    from gaussdet.grouping.cluster import ClusterConfig, group_gaussians
    from gaussdet.grouping.features import FeatureConfig, prepare_targets, train_instance_features
    from gaussdet.grouping.weights import view_weights
    from gaussdet.io.scene import load_scene
    from gaussdet.masks import load_masks
    from gaussdet.render.view import scene_tensors
    from gaussdet.synth.scene import make_scene
    from gaussdet.synth.sources import simulated_masks
    from gaussdet.synth.write import write_scene

    res = {}
    with tempfile.TemporaryDirectory() as td:
        td = Path(td)
        write_scene(make_scene(preset, seed), td / "scene", progress=False)
        s = load_scene(td / "scene")
        gt = np.load(td / "scene" / "gt" / "gaussians.npz")["instance_ids"]
        st = scene_tensors(s.gaussians)
        for name, noise in noise_levels:
            mdir = td / f"masks_{name}"
            simulated_masks(td / "scene", mdir, noise, seed=seed, progress=False)
            t0 = time.perf_counter()
            ms = load_masks(mdir, s.cameras, max_side=120)
            cams = [c.scaled(ms.width / c.width) for c in s.cameras]
            W = view_weights(st, cams, progress=False)
            t_w = time.perf_counter() - t0
            cfg = FeatureConfig(iterations=iterations, seed=seed)
            tt, lv = prepare_targets(ms, s.cameras, cfg)
            t = time.perf_counter()
            f, stats = train_instance_features(st, W, tt, lv, cfg, progress=False)
            t_train = time.perf_counter() - t
            tg, _ = prepare_targets(ms, s.cameras, cfg, dedup=False)
            t = time.perf_counter()
            g = group_gaussians(f, W, tg, lv, False, ClusterConfig(), progress=False)
            t_cluster = time.perf_counter() - t
            gf = group_gaussians(f, W, tg, lv, False, ClusterConfig(group_assignment="feature"), progress=False)
            seen = torch.zeros(len(gt), 1)
            for w in W:
                w.backproject(torch.ones(w.shape[0], 1), seen)
            seen = seen[:, 0].numpy() > 0.05
            ref = None
            if reference:  # the trainer before #25 (dense Adam over all Gaussians), same masks and views
                t = time.perf_counter()
                fr, _ = train_instance_features(st, W, tt, lv, FeatureConfig(iterations=iterations, seed=seed,
                                                                            sparse_step=False), progress=False)
                t_ref = time.perf_counter() - t
                gr = group_gaussians(fr, W, tg, lv, False, ClusterConfig(), progress=False)
                ref = {"assignment_rendered": quality(gr.levels, gt, seen), "training_s": round(t_ref, 1),
                       "max_abs_feature_difference": round(float((fr - f).abs().max()), 6)}
            res[name] = {
                "reference_dense_adam": ref,
                "noise": noise.__dict__,
                "assignment_rendered": quality(g.levels, gt, seen),
                "assignment_feature_laga": quality(gf.levels, gt, seen),
                "seconds": {"view_weights": round(t_w, 1), "training": round(t_train, 1),
                            "clustering": round(t_cluster, 1), "total": round(t_w + t_train + t_cluster, 1)},
                "iterations_per_second": round(iterations / t_train, 1),
            }
        res["scene"] = {"gaussians": len(s.gaussians), "views": len(s.cameras), "objects": int(gt.max() + 1)}
    return res


def main() -> None:
    from gaussdet.synth.sources import MaskNoise

    ap = argparse.ArgumentParser()
    ap.add_argument("--presets", default="small")
    ap.add_argument("--iterations", type=int, default=400)
    ap.add_argument("--seeds", default="0", help="scene seeds, comma-separated")
    ap.add_argument("--reference", action="store_true",
                    help="also train with the reference optimiser (dense Adam over all Gaussians) and compare")
    ap.add_argument("--noise", default="all", choices=["all", "default"])
    args = ap.parse_args()
    torch.set_num_threads(2)
    base = MaskNoise()
    levels = [("default", base),
              ("2x", MaskNoise(over_segment=0.2, under_segment=0.2, drop=0.1, boundary=2)),
              ("4x", MaskNoise(over_segment=0.4, under_segment=0.4, drop=0.2, boundary=3))]
    out = {"benchmark": "grouping", "machine": machine(), "iterations": args.iterations, "presets": {}}
    for i, p in enumerate(args.presets.split(",")):
        for seed in map(int, args.seeds.split(",")):
            lv = levels if i == 0 and args.noise == "all" else levels[:1]
            out["presets"][p if seed == 0 and "," not in args.seeds else f"{p}_{seed}"] = run(
                p, args.iterations, lv, seed=seed, reference=args.reference)
    out["target"] = "best-match IoU >= 0.8 at the object level (m); small preset groups in < 120 s"
    emit(out)


if __name__ == "__main__":
    main()
