"""VASD quality, cost and query latency.

    python benchmarks/vasd.py --part quality [--preset cluttered --seeds 0,1,2] [--errors correlated]
    python benchmarks/vasd.py --part label-maps [--preset cluttered]   # masks vs boxes, simulated mask detector
    python benchmarks/vasd.py --part timing      # VASD vs the naive per-group loop, 50 and 200 groups
    python benchmarks/vasd.py --part latency     # in-vocabulary query on 1M Gaussians
    python benchmarks/vasd.py --part collect --keep DIR   # score the kept masks of a quality run
    python benchmarks/vasd.py --part bbox-evidence --keep DIR   # the bbox baseline: rendered-mask vs footprint boxes
    python benchmarks/vasd.py --part filter --keep DIR   # bilateral filter off / spatial sigma 0.5x-4x
    python benchmarks/vasd.py --part repair --keep DIR   # group purity and best-match IoU before / after repair
    python benchmarks/vasd.py --part answer --keep DIR --variants a,b [--seeds 3,4,5]   # variants on kept runs

quality: the whole pipeline with the SIMULATED detector and masks at default noise, for
the defaults, the paper's setting and each choice beyond the paper alone and removed,
LeRF-OVS and Ref-LeRF mIoU per seed and their mean.
timing: one isolated-groups render per view for all groups (ours) against rendering
every group alone in every view (the loop the paper describes), same views, same run,
written two ways: each group's Gaussians as a subset, and (as usually written) the full
scene with the other groups' opacities zeroed. All three give the same visibilities.
label-maps: the same with the SIMULATED mask detector (``simulated-masks``: each detection
an instance mask with edge noise, its box the mask's box): the defaults and the paper's
setting (boxes, both), and label maps from masks on each (``label-masks`` on the paper's
setting, ``gaussdet+label-masks``), then with every box without a mask (the sentences')
refined to one by the SIMULATED refiner (``refine-masks``, ``gaussdet+refine-masks``:
``--refine-masks``); ``--variants`` answers only those.
latency: score + threshold + min-max + bilateral filter for one query over 1M Gaussians
with 2,000 groups (70% background-dominated, the rest one dominant class each), median of 20 (the neighbour graph is built once, timed separately).
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from benchmarks._common import emit, machine  # noqa: E402


def _seed_pipeline(root: Path, seed: int, record: bool = True, detector: str = "simulated"):
    """The pipeline of one benchmark seed (scene in ROOT/scene, run in ROOT/run) with the
    simulated sources, every category as a query and every generated referring expression;
    its finished stages are read back from the run folder. Returns (pipeline, ground truth)."""
    from gaussdet import DetectorConfig, MaskConfig, Pipeline, RunConfig, open_scene

    sd = root / "scene"
    gt = json.loads((sd / "gt" / "scene.json").read_text())
    sents = list(dict.fromkeys(e["sentence"] for e in gt["referring"]))
    cfg = RunConfig(labels=gt["object_categories"], queries=gt["object_categories"], referring=sents,
                    masks=MaskConfig(source="simulated"), detector=DetectorConfig(name=detector),
                    views=gt["eval_frames"], seed=seed)
    return Pipeline(open_scene(sd), cfg, root / "run", progress=False, log=lambda *a: None, record=record), gt


def _kept_seeds(keep: str):
    """(root, seed) of every finished seed of a kept quality run."""
    for root in sorted(Path(keep).iterdir()):
        if (root / "result.json").is_file():
            yield root, int(root.name.rsplit("_", 1)[1])


def quality(preset: str, seeds: list[int], keep: str | None, detector: str = "simulated",
            variants: tuple[str, ...] | None = None, errors: str | None = None) -> dict:
    from gaussdet.eval.ablations import BENCHMARK_VARIANTS, run_variants
    from gaussdet.synth.scene import make_scene
    from gaussdet.synth.write import write_scene

    per_seed = {}
    for seed in seeds:
        root = Path(keep) / f"{preset}_{seed}" if keep else Path(tempfile.mkdtemp())
        sd = root / "scene"
        done = root / "result.json"
        if keep and done.is_file():  # a finished seed of an interrupted run is not redone
            per_seed[seed] = json.loads(done.read_text())
            continue
        t = time.perf_counter()
        if not (sd / "gt" / "scene.json").is_file():
            write_scene(make_scene(preset, seed, errors=errors), sd, progress=False)
        pipe, gt = _seed_pipeline(root, seed, detector=detector)
        pipe.run(write_outputs=False)
        table = run_variants(pipe, gt["eval_frames"], root / "ablations", sd / "gt" / "lerf_ovs", sd / "gt" / "ref_lerf",
                             variants or BENCHMARK_VARIANTS)
        per_seed[seed] = {"variants": table, "seconds": round(time.perf_counter() - t, 1),
                          "objects": len(gt["objects"]), "views": len(pipe.scene.cameras),
                          "gaussians": len(pipe.scene.gaussians), "timings": {k: round(v, 1) for k, v in pipe.timings.items()}}
        if keep:
            tmp = done.with_suffix(".tmp")
            tmp.write_text(json.dumps(per_seed[seed], indent=1))
            tmp.replace(done)
    names = list(next(iter(per_seed.values()))["variants"])
    mean = {}
    for n in names:
        mean[n] = {k: round(float(np.mean([per_seed[s]["variants"][n][k] for s in seeds])), 4)
                   for k in ("lerf_ovs_miou", "ref_lerf_miou", "ref_lerf_miou_refersplat")}
    return {"preset": preset, "seeds": seeds, "detector": detector, "errors": errors or "the preset's",
            "mean": mean, "per_seed": per_seed,
            "note": "simulated detector and masks (synthetic benchmark) at the preset's noise (gt/scene.json: "
                    "detector_noise, referring_noise; empty = the defaults)"}


def collect(keep: str) -> dict:
    """Score the ablation masks a (possibly interrupted) quality run kept under ``keep``:
    every seed whose variants all finished."""
    from gaussdet.eval import evaluate_lerf_ovs, evaluate_ref_lerf
    from gaussdet.eval.ablations import BENCHMARK_VARIANTS

    per_seed = {}
    for root in sorted(Path(keep).iterdir()):
        sd, ab = root / "scene", root / "ablations"
        if not all((ab / v / "masks").is_dir() for v in BENCHMARK_VARIANTS) or not (ab / BENCHMARK_VARIANTS[-1]).is_dir():
            continue
        gt = json.loads((sd / "gt" / "scene.json").read_text())
        table = {}
        for v in BENCHMARK_VARIANTS:
            r = evaluate_ref_lerf(ab / v / "masks", sd / "gt" / "ref_lerf", frames=gt["eval_frames"])
            table[v] = {"lerf_ovs_miou": evaluate_lerf_ovs(ab / v / "masks", sd / "gt" / "lerf_ovs")["miou"],
                        "ref_lerf_miou": r["miou"], "ref_lerf_miou_refersplat": r["miou_refersplat"]}
        per_seed[root.name] = {"variants": table, "objects": len(gt["objects"]), "eval_frames": len(gt["eval_frames"])}
    if not per_seed:
        return {"per_seed": {}}
    mean = {v: {k: round(float(np.mean([p["variants"][v][k] for p in per_seed.values()])), 4)
                for k in ("lerf_ovs_miou", "ref_lerf_miou", "ref_lerf_miou_refersplat")} for v in BENCHMARK_VARIANTS}
    return {"seeds_scored": list(per_seed), "mean": mean, "per_seed": per_seed,
            "note": "simulated detector and masks (synthetic benchmark) at the preset's noise (gt/scene.json: "
                    "detector_noise, referring_noise; empty = the defaults)"}


def filter_variants(keep: str) -> dict:
    """The bilateral filter's settings on every finished seed of a kept quality run
    (cached stages; only the queries are redone): off, and spatial sigma 0.5x / 2x / 4x
    the scene's median 16-NN distance, against the default (1x)."""
    from gaussdet.eval.ablations import FILTER_VARIANTS, run_variants

    per_seed = {}
    for root, seed in _kept_seeds(keep):
        sd = root / "scene"
        pipe, gt = _seed_pipeline(root, seed, record=False)
        table = run_variants(pipe, gt["eval_frames"], root / "ablations", sd / "gt" / "lerf_ovs", sd / "gt" / "ref_lerf",
                             FILTER_VARIANTS)
        table["gaussdet"] = json.loads((root / "result.json").read_text())["variants"]["gaussdet"]
        per_seed[root.name] = table
    if not per_seed:
        return {"per_seed": {}}
    names = list(next(iter(per_seed.values())))
    mean = {n: {k: round(float(np.mean([t[n][k] for t in per_seed.values()])), 4) for k in ("lerf_ovs_miou", "ref_lerf_miou")}
            for n in names}
    return {"mean": mean, "per_seed": per_seed,
            "note": "simulated detector and masks (synthetic benchmark) at the preset's noise (gt/scene.json: "
                    "detector_noise, referring_noise; empty = the defaults)"}


def answer_variants(keep: str, variants: tuple[str, ...], seeds: list[int] | None = None) -> dict:
    """Variants (eval/ablations.py) answered on every kept seed of a quality, bbox-evidence
    or calibrate run (``ROOT/<preset>_<seed>/scene`` and ``run``; ``seeds``: only these),
    with the defaults (``gaussdet``) beside them: the finished stages are read back, so only
    the stages a variant changes and its answers are made."""
    from gaussdet.eval.ablations import run_variants

    names = tuple(dict.fromkeys(("gaussdet", *variants)))
    per_seed = {}
    for root in sorted(p for p in Path(keep).iterdir() if (p / "scene" / "gt" / "scene.json").is_file()):
        seed = int(root.name.rsplit("_", 1)[1])
        if seeds is not None and seed not in seeds:
            continue
        sd = root / "scene"
        pipe, gt = _seed_pipeline(root, seed, record=False)
        table = run_variants(pipe, gt["eval_frames"], root / "ablations", sd / "gt" / "lerf_ovs", sd / "gt" / "ref_lerf",
                             names)
        per_seed[root.name] = {v: {k: round(table[v][k], 4) for k in ("lerf_ovs_miou", "ref_lerf_miou", "seconds")}
                               for v in names}
    if not per_seed:
        return {"per_seed": {}}
    mean = {n: {k: round(float(np.mean([t[n][k] for t in per_seed.values()])), 4) for k in ("lerf_ovs_miou", "ref_lerf_miou")}
            for n in names}
    return {"mean": mean, "per_seed": per_seed,
            "note": "simulated detector and masks (synthetic benchmark) at the preset's noise (gt/scene.json)"}


def repair_purity(keep: str) -> dict:
    """Group repair measured on the groups themselves, per seed of a kept quality run and
    level: groups before and after, median purity of the object groups (share of a group's
    Gaussians from its majority object) and the mean over objects of their best-match IoU
    (the largest IoU, as Gaussian sets, of the object with any one group). Cached stages."""
    from gaussdet.eval import group_quality

    out = {}
    for root, seed in _kept_seeds(keep):
        sd = root / "scene"
        pipe, gt = _seed_pipeline(root, seed, record=False)
        inst = np.load(sd / "gt" / "gaussians.npz")["instance_ids"]
        objects = [o["instance"] for o in gt["objects"]]
        before = pipe.view_stats()
        after = pipe.vasd_stats()
        per_level = {}
        for lv in before:
            row = {tag: group_quality(ids, inst, objects)
                   for tag, ids in (("before", before[lv].group_ids), ("after", after[lv].group_ids))}
            per_level[lv] = row
        out[root.name] = per_level
    return {"repair_purity": out}


def bbox_evidence(keep: str) -> dict:
    """Why the "GaussDet + bbox" baseline fails on the synthetic scenes (#39): per seed of a
    kept run (ROOT/scene, ROOT/run: a quality or generalized run's folder), the baseline with
    the rendered mask's box (``bbox``, the paper's definition, matched at IoU > 0.5;
    ``bbox-overlap`` at any overlap) and with the valid Gaussians' footprint box
    (``bbox-footprint``), each as LeRF-OVS / Ref-LeRF beside the paper's setting; and for the
    object groups of each level (majority ground-truth instance an object): their purity, the
    IoU of each box with the majority object's true box in the group's top view (highest
    s_iv), and how often the best-IoU detection there carries the right label. Reads the run's cached stages; each seed's numbers kept in ROOT/bbox.json."""
    from gaussdet.boxes import box_iou
    from gaussdet.eval.ablations import run_variants
    from gaussdet.synth.sources import _bbox, instance_mask
    from gaussdet.vasd.bbox import rendered_boxes

    out = {}
    for root in sorted(p for p in Path(keep).iterdir() if (p / "scene" / "gt" / "scene.json").is_file()):
        done = root / "bbox.json"
        if done.is_file():
            out[root.name] = json.loads(done.read_text())
            continue
        seed = int(root.name.rsplit("_", 1)[1])
        sd = root / "scene"
        pipe, gt = _seed_pipeline(root, seed, record=False)
        pipe.run(write_outputs=False)
        table = run_variants(pipe, gt["eval_frames"], root / "ablations", sd / "gt" / "lerf_ovs", sd / "gt" / "ref_lerf",
                             ("paper", "bbox", "bbox-overlap", "bbox-footprint"))
        groups, stats = pipe.groups(), pipe.view_stats()
        det = pipe.detections("labels", pipe.config.labels)
        inst = np.load(sd / "gt" / "gaussians.npz")["instance_ids"]
        cat = {o["instance"]: o["category"] for o in gt["objects"]}
        masks, per_level = {}, {}
        for lv, ids in groups.levels.items():
            st = stats[lv]
            cams = [pipe.detect_scene.camera(n) for n in st.view_names]
            kinds = {"rendered": rendered_boxes(pipe.scene_tensors, cams, st.group_ids), "footprint": st.boxes}
            purity, iou_gt, right = [], {k: [] for k in kinds}, {k: [] for k in kinds}
            for g in range(int(ids.max()) + 1):
                u, c = np.unique(inst[ids == g], return_counts=True)
                if len(u) == 0 or cat.get(int(u[c.argmax()])) is None:
                    continue
                maj = int(u[c.argmax()])
                purity.append(c.max() / c.sum())
                v = int(st.visibility[:, g].argmax())
                name = st.view_names[v]
                if name not in masks:
                    masks[name] = instance_mask(sd, name)
                gb, d = _bbox(masks[name] == maj), det.images.get(name)
                for k, boxes in kinds.items():
                    fb = boxes[v, g].astype(np.float64)
                    ok = np.isfinite(fb).all()
                    iou_gt[k].append(float(box_iou(fb[None], gb[None])[0, 0]) if gb is not None and ok else 0.0)
                    if d is not None and len(d) and ok:
                        b = int(box_iou(fb[None], d.boxes.astype(np.float64))[0].argmax())
                        right[k].append(det.prompts[int(d.labels[b])] == cat[maj])
                    else:
                        right[k].append(False)
            per_level[lv] = {"object_groups": len(purity), "median_purity": round(float(np.median(purity)), 3),
                             **{f"median_{k}_box_iou_with_true_box": round(float(np.median(iou_gt[k])), 3)
                                for k in kinds},
                             **{f"{k}_best_iou_detection_label_right": round(float(np.mean(right[k])), 3)
                                for k in kinds}}
        out[root.name] = {"variants": table, "groups": per_level}
        tmp = done.with_suffix(".tmp")
        tmp.write_text(json.dumps(out[root.name], indent=1))
        tmp.replace(done)
    ratios = {}
    for k in ("bbox", "bbox-overlap", "bbox-footprint"):
        for m in ("lerf_ovs_miou", "ref_lerf_miou"):
            ratios[f"{k}/paper {m}"] = round(float(np.mean([r["variants"][k][m] / r["variants"]["paper"][m]
                                                             for r in out.values()])), 3)
    return {"bbox_evidence": out, "mean_ratios": ratios,
            "note": "SIMULATED detector and masks (synthetic benchmark); the paper's ratios on real LeRF: "
                    "bbox / VASD 0.51 LeRF-OVS, 0.63 Ref-LeRF"}


def timing(n_views: int = 8) -> dict:
    from gaussdet.grouping.cluster import kmeans_groups
    from gaussdet.render.rasterize import isolated_group_weights, rasterize
    from gaussdet.render.view import camera_tensors, scene_tensors
    from gaussdet.synth.scene import make_scene
    from gaussdet.vasd import VASDConfig, compute_view_stats

    s = make_scene("medium", 0)
    st = scene_tensors(s.gaussians)
    cams = s.cameras[:: max(1, len(s.cameras) // n_views)][:n_views]
    out = {"scene": f"synthetic medium, {len(st)} Gaussians, {len(cams)} views at {cams[0].width}x{cams[0].height}"}
    feats = np.random.default_rng(0).normal(size=(len(st), 32)).astype(np.float32)
    for G in (50, 200):
        gids = kmeans_groups(feats, s.gaussians.means, G, pos_weight=20.0, single_level=True).levels["0"]
        t = time.perf_counter()
        # the isolated-groups significance (the paper's), which the loops below compute one group at a time
        ours = compute_view_stats(st, cams, gids, "0", VASDConfig(occlusion_aware=False), progress=False)
        t_ours = time.perf_counter() - t
        # The isolated-groups pass alone, exact vs stopping pixels at the significance threshold.
        gt = torch.as_tensor(gids)
        t_pass = {}
        same_valid = True
        for mw in (0.0, 0.2):
            t = time.perf_counter()
            w = [isolated_group_weights(st.means, st.quats, st.scales, st.opacities, gt, *camera_tensors(c), c.width,
                                        c.height, min_weight=mw).max_weight for c in cams]
            t_pass[mw] = time.perf_counter() - t
            if mw == 0.0:
                exact = w
            else:
                same_valid = all(bool(((a > 0.2) == (b > 0.2)).all()) for a, b in zip(exact, w))
        t = time.perf_counter()
        naive_sig = np.zeros(len(st), np.float32)
        vis = np.zeros((len(cams), G))
        for v, cam in enumerate(cams):
            vm, K = camera_tensors(cam)
            for g in range(G):
                sel = torch.as_tensor(np.nonzero(gids == g)[0])
                r = rasterize(st.means[sel], st.quats[sel], st.scales[sel], st.opacities[sel], None, vm, K,
                              cam.width, cam.height)
                m2 = r.means2d.numpy()
                inside = (m2[:, 0] >= 0) & (m2[:, 0] < cam.width) & (m2[:, 1] >= 0) & (m2[:, 1] < cam.height)
                valid = (r.max_weight.numpy() > 0.2) & inside & (st.opacities[sel].numpy() > 0.1)
                vis[v, g] = valid.mean()
                if v == 0:
                    naive_sig[sel.numpy()] = r.max_weight.numpy()
        t_naive = time.perf_counter() - t
        same = float(np.abs(vis - ours.visibility).max())
        # The loop as usually written: the full scene each time, other groups' opacity zeroed.
        t = time.perf_counter()
        vis_m = np.zeros((len(cams), G))
        for v, cam in enumerate(cams):
            vm, K = camera_tensors(cam)
            for g in range(G):
                mine = torch.as_tensor(gids == g)
                op = torch.where(mine, st.opacities, torch.zeros_like(st.opacities))
                r = rasterize(st.means, st.quats, st.scales, op, None, vm, K, cam.width, cam.height)
                m2 = r.means2d.numpy()
                inside = (m2[:, 0] >= 0) & (m2[:, 0] < cam.width) & (m2[:, 1] >= 0) & (m2[:, 1] < cam.height)
                valid = (r.max_weight.numpy() > 0.2) & inside & (op.numpy() > 0.1)
                vis_m[v, g] = valid[mine.numpy()].mean()
        t_masked = time.perf_counter() - t
        out[f"{G}_groups"] = {"ours_s": round(t_ours, 2), "naive_subset_s": round(t_naive, 2),
                              "naive_masked_s": round(t_masked, 2),
                              "speedup_vs_subset_loop": round(t_naive / t_ours, 1),
                              "speedup_vs_masked_loop": round(t_masked / t_ours, 1),
                              "max_visibility_difference": max(same, float(np.abs(vis_m - ours.visibility).max())),
                              "isolated_pass_exact_s": round(t_pass[0.0], 2),
                              "isolated_pass_significance_stop_s": round(t_pass[0.2], 2),
                              "significance_stop_speedup": round(t_pass[0.0] / t_pass[0.2], 2),
                              "significance_stop_same_valid_gaussians": same_valid}
    out["target"] = "speedup >= 20 at 200 groups"
    return out


def latency(n: int = 1_000_000, groups: int = 2000, classes: int = 20) -> dict:
    from gaussdet.query import NeighborIndex, QueryConfig, score_query

    rng = np.random.default_rng(0)
    centers = rng.uniform(-5, 5, (groups, 3))
    gid = rng.integers(0, groups, n)
    means = centers[gid] + rng.normal(0, 0.15, (n, 3))
    t = time.perf_counter()
    index = NeighborIndex.build(means, 16)
    t_index = time.perf_counter() - t
    levels = {lv: gid.astype(np.int32) for lv in ("s", "m", "l")}
    # Realistic VASDs: most groups are background, the others have one dominant class.
    dist = rng.dirichlet(np.full(classes + 1, 0.3), groups) * 0.3
    dominant = np.where(rng.random(groups) < 0.7, 0, rng.integers(1, classes + 1, groups))
    dist[np.arange(groups), dominant] += 0.7
    dists = {lv: dist for lv in levels}
    times = []
    sel = []
    for i in range(20):
        t = time.perf_counter()
        r = score_query("q", levels, dists, 1 + (i % classes), index, QueryConfig())
        times.append(time.perf_counter() - t)
        sel.append(int(r.selected.sum()))
    return {"gaussians": n, "groups": groups, "levels": 3, "neighbour_graph_build_s": round(t_index, 2),
            "query_ms_median": round(1000 * float(np.median(times)), 1),
            "query_ms_max": round(1000 * float(np.max(times)), 1), "mean_selected": int(np.mean(sel)),
            "target_ms": 100}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--part", choices=["quality", "label-maps", "collect", "bbox-evidence", "filter", "repair", "answer",
                                       "timing", "latency"], required=True)
    ap.add_argument("--preset", default="cluttered")
    ap.add_argument("--seeds", help="default 0,1,2; --part answer: every kept seed")
    ap.add_argument("--keep", help="keep the scenes and runs under this folder")
    ap.add_argument("--errors", choices=["correlated", "independent"],
                    help="the simulated detectors' errors (gaussdet synth --errors; default: the preset's)")
    ap.add_argument("--variants", help="comma-separated variants for --part quality (default: the benchmark's table)")
    args = ap.parse_args()
    torch.set_num_threads(2)
    res = {"benchmark": f"vasd-{args.part}", "machine": machine()}
    seeds = [int(s) for s in (args.seeds or "0,1,2").split(",")]
    if args.part == "quality":
        res.update(quality(args.preset, seeds, args.keep, errors=args.errors,
                           variants=tuple(args.variants.split(",")) if args.variants else None))
    elif args.part == "label-maps":
        from gaussdet.eval.ablations import LABEL_MAP_VARIANTS

        res.update(quality(args.preset, seeds, args.keep, "simulated-masks",
                           tuple(args.variants.split(",")) if args.variants else LABEL_MAP_VARIANTS))
    elif args.part == "collect":
        if not args.keep:
            raise SystemExit("--part collect needs --keep DIR (the quality run's folder)")
        res.update(collect(args.keep))
    elif args.part == "filter":
        if not args.keep:
            raise SystemExit("--part filter needs --keep DIR (the quality run's folder)")
        res.update(filter_variants(args.keep))
    elif args.part == "bbox-evidence":
        if not args.keep:
            raise SystemExit("--part bbox-evidence needs --keep DIR (a quality or generalized run's folder)")
        res.update(bbox_evidence(args.keep))
    elif args.part == "repair":
        if not args.keep:
            raise SystemExit("--part repair needs --keep DIR (the quality run's folder)")
        res.update(repair_purity(args.keep))
    elif args.part == "answer":
        if not args.keep or not args.variants:
            raise SystemExit("--part answer needs --keep DIR (kept runs) and --variants")
        res.update(answer_variants(args.keep, tuple(args.variants.split(",")), seeds if args.seeds else None))
    elif args.part == "timing":
        res.update(timing())
    else:
        res.update(latency())
    emit(res)


if __name__ == "__main__":
    main()
