"""The views the models see (#23): LeRF-OVS and Ref-LeRF mIoU against the number of model
views, and what each costs in model calls.

    python benchmarks/views.py --part budget [--preset cluttered --seeds 0,1,2 --fractions 1,2,4,8]
        [--keep DIR] > benchmarks/results/views_budget_cluttered.json

budget: per seed, the whole pipeline with the SIMULATED detector and masks (default
noise, default configuration) on every view and on 1/2, 1/4, 1/8 of them chosen by the
views stage; output masks are rendered at the scene's evaluation frames in every case
(whether or not the models saw them). ``calls``: SAM images (one per model view) and
Qwen2.5-VL calls (one per model view and prompt: labels and referring sentences). With
``--keep`` finished (seed, budget) pairs are not redone. ``--variants no-transfer,...``: the
same runs answered again with those ablation variants (eval/ablations.py), reported beside the
default under ``variants``; on a kept run only the answers are made.

    python benchmarks/views.py --part split --keep DIR [--fractions 4]

    python benchmarks/views.py --part generated --keep DIR [--counts same,30]

generated: the same scenes with cameras.json and images/ removed, run from generated
views, scored at the original evaluation cameras, against the captured all-views run;
with the share of object Gaussians seen in >= 3 views against a dense reference (every
candidate and every captured view).

    python benchmarks/views.py --part detect --keep DIR [--fractions 1,2,4] > benchmarks/results/views_detect_cluttered.json

detect (#41): masks on every view, the detector on 1/k of them (``--detect-views``), against
all views; each budgeted run starts from a copy of the all-views run's masks, groups and
per-image detection cache (``--keep``: the budget part's ``run_1``, made here when missing),
so only the detector's views' statistics, VASD and the answers are new.

    python benchmarks/views.py --part grid --keep DIR --fractions 1,2,4 --detect-fractions 1,2,4 \
        > benchmarks/results/views_grid_cluttered.json

grid (#41): masks on 1/m of the views (``--fractions``) x the detector on 1/d (``--detect-fractions``),
every cell's LeRF-OVS, Ref-LeRF and calls of each model.

split (after a kept budget run): where a budget loses. The budgeted run again with the
instance groups of the all-views run given (grouping from every view's masks, detections
and VASD from the model views only), against both runs.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from benchmarks._common import emit, machine  # noqa: E402


def _write(path: Path, row: dict) -> None:
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(row, indent=1))
    tmp.replace(path)


def _seed_run(root: Path, preset: str, seed: int):
    """A seed's synthetic scene under ``root/scene`` (made when missing), its ground truth,
    referring sentences, the opened scene and the benchmark's default run configuration."""
    from gaussdet import DetectorConfig, MaskConfig, RunConfig, open_scene
    from gaussdet.synth.scene import make_scene
    from gaussdet.synth.write import write_scene

    sd = root / "scene"
    if not (sd / "gt" / "scene.json").is_file():
        write_scene(make_scene(preset, seed), sd, progress=False)
    gt = json.loads((sd / "gt" / "scene.json").read_text())
    sents = list(dict.fromkeys(e["sentence"] for e in gt["referring"]))
    base = RunConfig(labels=gt["object_categories"], queries=gt["object_categories"], referring=sents,
                     masks=MaskConfig(source="simulated"), detector=DetectorConfig(name="simulated"),
                     views=gt["eval_frames"], seed=seed)
    return sd, gt, sents, open_scene(sd), base


def budget(preset: str, seeds: list[int], fractions: list[int], keep: str | None, variants=()) -> dict:
    from gaussdet import Pipeline
    from gaussdet.eval.ablations import run_variants

    per_seed: dict = {}
    for seed in seeds:
        root = Path(keep) / f"{preset}_{seed}" if keep else Path(tempfile.mkdtemp())
        sd, gt, sents, scene, base = _seed_run(root, preset, seed)
        n_views = len(scene.cameras)
        rows = {}
        for f in fractions:
            count = None if f == 1 else max(2, n_views // f)
            name = "all" if count is None else f"1/{f}"
            done = root / f"result_{f}.json"

            def opened():  # the run of this budget (its finished stages are read back)
                return Pipeline(scene, replace(base, model_views=count), root / f"run_{f}", progress=False,
                                log=lambda *a: None)

            def answered(pipe, names):  # the same run answered with other variants
                tab = run_variants(pipe, gt["eval_frames"], root / f"eval_{f}", sd / "gt" / "lerf_ovs",
                                   sd / "gt" / "ref_lerf", tuple(names))
                return {v: {k: round(tab[v][k], 4) for k in ("lerf_ovs_miou", "ref_lerf_miou")} for v in names}

            if keep and done.is_file():
                row = json.loads(done.read_text())
                missing = [v for v in variants if v not in row.get("variants", {})]
                if missing:  # every stage resumes from the kept run; only the answers are new
                    pipe = opened()
                    pipe.run(write_outputs=False)
                    row.setdefault("variants", {}).update(answered(pipe, missing))
                    _write(done, row)
                rows[name] = row
                continue
            t = time.perf_counter()
            pipe = opened()
            pipe.run(write_outputs=False)
            table = run_variants(pipe, gt["eval_frames"], root / f"eval_{f}", sd / "gt" / "lerf_ovs",
                                 sd / "gt" / "ref_lerf", ("gaussdet",))["gaussdet"]
            n = len(pipe.model_scene.cameras)
            sel = pipe.view_selection()
            row = {"model_views": n, "lerf_ovs_miou": round(table["lerf_ovs_miou"], 4),
                   "ref_lerf_miou": round(table["ref_lerf_miou"], 4),
                   "calls": {"sam_images": n, "qwen_calls": n * (len(base.labels) + len(sents))},
                   "coverage": sel.coverage if sel is not None else None,
                   "seconds": round(time.perf_counter() - t, 1),
                   "timings": {k: round(v, 1) for k, v in pipe.timings.items()}}
            if variants:
                row["variants"] = answered(pipe, variants)
            rows[name] = row
            if keep:
                _write(done, row)
        per_seed[seed] = {"views": n_views, "objects": len(gt["objects"]), "gaussians": len(scene.gaussians),
                          "budgets": rows}
    names = list(next(iter(per_seed.values()))["budgets"])
    mean = {n: {k: round(float(np.mean([per_seed[s]["budgets"][n][k] for s in seeds])), 4)
                for k in ("lerf_ovs_miou", "ref_lerf_miou")} for n in names}
    for n in names:
        for v in variants:
            mean[n][v] = {k: round(float(np.mean([per_seed[s]["budgets"][n]["variants"][v][k] for s in seeds])), 4)
                          for k in ("lerf_ovs_miou", "ref_lerf_miou")}
        if "all" in mean:
            mean[n]["delta_vs_all"] = {k: round(mean[n][k] - mean["all"][k], 4) for k in ("lerf_ovs_miou", "ref_lerf_miou")}
    return {"preset": preset, "seeds": seeds, "mean": mean, "per_seed": per_seed,
            "note": "simulated detector and masks at default noise (synthetic benchmark); masks scored at the "
                    "evaluation frames whether or not the models saw them"}


def _budgeted(root: Path, seed_run, out_name: str, source: str | None, mask_count, detect_count) -> dict:
    """One run with the two budgets, scored at the evaluation frames. ``source``: a finished run
    whose masks, groups and per-image detection cache this one starts from (so only the
    detector's views' statistics, VASD and the answers are new), or None for a run from scratch."""
    import shutil

    from gaussdet import Pipeline
    from gaussdet.eval.ablations import run_variants

    sd, gt, sents, scene, base = seed_run
    out = root / out_name
    if source is not None and not out.exists():
        shutil.copytree(root / source, out, ignore=shutil.ignore_patterns(
            "vasd", "scores", "segments", "masks", "overlays", "query"))
    t = time.perf_counter()
    pipe = Pipeline(scene, replace(base, mask_views=mask_count, detect_views=detect_count), out, progress=False,
                    log=lambda *a: None)
    pipe.run(write_outputs=False)
    table = run_variants(pipe, gt["eval_frames"], root / f"eval_{out_name}", sd / "gt" / "lerf_ovs",
                         sd / "gt" / "ref_lerf", ("gaussdet",))["gaussdet"]
    nm, nd = len(pipe.mask_scene.cameras), len(pipe.detect_scene.cameras)
    return {"mask_views": nm, "detect_views": nd, "lerf_ovs_miou": round(table["lerf_ovs_miou"], 4),
            "ref_lerf_miou": round(table["ref_lerf_miou"], 4),
            "calls": {"sam_images": nm, "qwen_calls": nd * (len(base.labels) + len(sents))},
            "seconds": round(time.perf_counter() - t, 1)}


def _answered(root: Path, seed_run, out_name: str, mask_count, detect_count, names) -> dict:
    """A kept budgeted run answered again with other variants (eval/ablations.py)."""
    from gaussdet import Pipeline
    from gaussdet.eval.ablations import run_variants

    sd, gt, sents, scene, base = seed_run
    pipe = Pipeline(scene, replace(base, mask_views=mask_count, detect_views=detect_count), root / out_name,
                    progress=False, log=lambda *a: None)
    pipe.run(write_outputs=False)
    tab = run_variants(pipe, gt["eval_frames"], root / f"eval_{out_name}", sd / "gt" / "lerf_ovs", sd / "gt" / "ref_lerf",
                       tuple(names))
    return {v: {k: round(tab[v][k], 4) for k in ("lerf_ovs_miou", "ref_lerf_miou")} for v in names}


def _means(per_seed: dict, seeds: list[int], base_name: str) -> dict:
    names = list(next(iter(per_seed.values()))["budgets"])
    mean = {n: {k: round(float(np.mean([per_seed[s]["budgets"][n][k] for s in seeds])), 4)
                for k in ("lerf_ovs_miou", "ref_lerf_miou")} for n in names}
    for n in names:
        for v in per_seed[seeds[0]]["budgets"][n].get("variants", {}):
            mean[n][v] = {k: round(float(np.mean([per_seed[s]["budgets"][n]["variants"][v][k] for s in seeds])), 4)
                          for k in ("lerf_ovs_miou", "ref_lerf_miou")}
        if base_name in mean:
            mean[n]["delta_vs_all"] = {k: round(mean[n][k] - mean[base_name][k], 4)
                                       for k in ("lerf_ovs_miou", "ref_lerf_miou")}
    return mean


def detect(preset: str, seeds: list[int], fractions: list[int], keep: str) -> dict:
    per_seed: dict = {}
    for seed in seeds:
        root = Path(keep) / f"{preset}_{seed}"
        seed_run = _seed_run(root, preset, seed)
        n_views = len(seed_run[3].cameras)
        rows = {}
        for f in fractions:
            count = None if f == 1 else max(2, n_views // f)
            rows["all" if count is None else f"1/{f}"] = _budgeted(
                root, seed_run, "run_1" if f == 1 else f"run_det_{f}", None if f == 1 else "run_1", None, count)
        per_seed[seed] = {"views": n_views, "budgets": rows}
    return {"preset": preset, "seeds": seeds, "mean": _means(per_seed, seeds, "all"), "per_seed": per_seed,
            "note": "simulated detector and masks at default noise; masks on every view, the detector on the "
                    "budget's views (the first of the views stage's coverage order); masks scored at the "
                    "evaluation frames"}


def grid(preset: str, seeds: list[int], mask_fractions: list[int], detect_fractions: list[int], keep: str,
         variants=()) -> dict:
    """Masks on 1/m of the views x the detector on 1/d of them (#41's table). Both budgets take
    the first views of one coverage order, so the smaller set lies inside the larger. Per mask
    budget one run from scratch (its detector on the first budget of ``detect_fractions``); the
    other detector budgets start from its masks, groups and detection cache. Finished cells are
    kept as ``grid_m{m}_d{d}.json`` and not redone; ``variants`` (e.g. ``presence-0.5``) are
    answered from each kept cell's run and kept beside it."""
    per_seed: dict = {}
    for seed in seeds:
        root = Path(keep) / f"{preset}_{seed}"
        seed_run = _seed_run(root, preset, seed)
        n_views = len(seed_run[3].cameras)

        def count(f):
            return None if f == 1 else max(2, n_views // f)

        rows = {}
        for m in mask_fractions:
            first = None
            for d in detect_fractions:
                name = f"grid_m{m}_d{d}"
                done = root / f"{name}.json"
                if done.is_file():
                    row = json.loads(done.read_text())
                else:
                    row = _budgeted(root, seed_run, name, first, count(m), count(d))
                    _write(done, row)
                missing = [v for v in variants if v not in row.get("variants", {})]
                if missing:  # every stage resumes from the kept run; only the answers are new
                    row.setdefault("variants", {}).update(_answered(root, seed_run, name, count(m), count(d), missing))
                    _write(done, row)
                first = first or name
                rows[f"masks {'all' if m == 1 else f'1/{m}'}, detector {'all' if d == 1 else f'1/{d}'}"] = row
        per_seed[seed] = {"views": n_views, "budgets": rows}
    return {"preset": preset, "seeds": seeds, "mean": _means(per_seed, seeds, "masks all, detector all"),
            "per_seed": per_seed,
            "note": f"simulated detector and masks at the preset's noise ({_noise(preset)}); each budget "
                    "takes the first views of the views stage's coverage order; masks scored at the evaluation "
                    "frames whether or not the models saw them; calls: SAM images and Qwen2.5-VL calls (one a "
                    "view and prompt)"}


def _noise(preset: str) -> str:
    """What a preset's simulated errors are like, for a result's note."""
    from gaussdet.synth.scene import PRESETS

    return ("errors that persist across views, gt/scene.json" if PRESETS[preset].errors is not None else
            "errors independent across views")


def split(keep: str, fractions: list[int], preset: str, seeds: list[int]) -> dict:
    """Per kept seed: the budget run with the all-views groups given (see the docstring)."""
    from gaussdet import Pipeline
    from gaussdet.eval.ablations import run_variants

    out: dict = {}
    for seed in seeds:
        root = Path(keep) / f"{preset}_{seed}"
        sd = root / "scene"
        if not (root / "result_1.json").is_file():
            continue
        gt = json.loads((sd / "gt" / "scene.json").read_text())
        rows = {"all": json.loads((root / "result_1.json").read_text())}
        for f in fractions:
            if not (root / f"result_{f}.json").is_file():
                continue
            src = Pipeline.open(root / f"run_{f}", progress=False, log=lambda *a: None)
            cfg = replace(src.config, grouping=replace(src.config.grouping,
                                                       given=str(root / "run_1" / "grouping" / "groups.npz")))
            run = root / f"split_{f}"
            p = Pipeline(src.scene, cfg, run, progress=False, log=lambda *a: None)
            p.run(write_outputs=False)
            t = run_variants(p, gt["eval_frames"], run / "eval", sd / "gt" / "lerf_ovs", sd / "gt" / "ref_lerf",
                             ("gaussdet",))["gaussdet"]
            rows[f"1/{f}"] = json.loads((root / f"result_{f}.json").read_text())
            rows[f"1/{f} with all-view groups"] = {"lerf_ovs_miou": round(t["lerf_ovs_miou"], 4),
                                                  "ref_lerf_miou": round(t["ref_lerf_miou"], 4)}
        out[root.name] = {k: {m: v[m] for m in ("lerf_ovs_miou", "ref_lerf_miou")} for k, v in rows.items()}
    return {"per_seed": out}


def _seen_counts(st, cameras, objects: np.ndarray, max_side: int = 256) -> np.ndarray:
    """[N] in how many of ``cameras`` each object Gaussian is seen (blending weight >= 0.1,
    the views stage's rule), rendered at most ``max_side`` pixels."""
    import torch

    from gaussdet.render.view import render_view

    c = np.zeros(len(objects), np.int32)
    for cam in cameras:
        s = min(1.0, max_side / max(cam.width, cam.height))
        with torch.no_grad():
            w = render_view(st, cam.scaled(s) if s < 1 else cam).max_weight.cpu().numpy()
        c += (w >= 0.1) & objects
    return c


def generated(preset: str, seeds: list[int], keep: str, counts: list[int | None]) -> dict:
    """Per seed: the scene with cameras.json and images/ removed, run from generated
    views (the same number as the captured views unless ``counts``), scored at the
    original evaluation cameras, against the captured all-views run of --part budget."""
    import shutil

    from gaussdet import DetectorConfig, MaskConfig, Pipeline, RunConfig, open_scene
    from gaussdet.eval.ablations import run_variants
    from gaussdet.io.cameras import load_cameras
    from gaussdet.synth.scene import make_scene
    from gaussdet.synth.write import write_scene
    from gaussdet.views import GenerateConfig, candidate_cameras, frame_scene

    out: dict = {}
    for seed in seeds:
        root = Path(keep) / f"{preset}_{seed}"
        sd = root / "scene"
        if not (sd / "gt" / "scene.json").is_file():
            write_scene(make_scene(preset, seed), sd, progress=False)
        gt = json.loads((sd / "gt" / "scene.json").read_text())
        sents = list(dict.fromkeys(e["sentence"] for e in gt["referring"]))
        captured = sorted(load_cameras(sd / "cameras.json"), key=lambda c: c.name)
        eval_cams = [c for c in captured if c.name in set(gt["eval_frames"])]
        bare = root / "bare"  # the same Gaussians and ground truth, no cameras, no images
        if not bare.is_dir():
            shutil.copytree(sd / "point_cloud", bare / "point_cloud")
            shutil.copytree(sd / "gt", bare / "gt", ignore=shutil.ignore_patterns("instance_masks"))
        c0 = captured[0]
        fov = float(np.degrees(2 * np.arctan(c0.width / 2 / c0.K[0, 0])))
        rows = {}
        if (root / "result_1.json").is_file():
            rows["captured (all views)"] = json.loads((root / "result_1.json").read_text())
        objects = None
        for count in counts:
            n = len(captured) if count is None else count
            name = f"generated {n}"
            done = root / f"generated_{n}.json"
            if done.is_file():
                rows[name] = json.loads(done.read_text())
                continue
            gcfg = GenerateConfig(count=n, size=(c0.width, c0.height), fov=round(fov, 2))
            base = RunConfig(labels=gt["object_categories"], queries=gt["object_categories"], referring=sents,
                             masks=MaskConfig(source="simulated"), detector=DetectorConfig(name="simulated"),
                             seed=seed, generated_views=gcfg)
            t = time.perf_counter()
            pipe = Pipeline(open_scene(bare), base, root / f"gen_{n}", progress=False, log=lambda *a: None)
            pipe.run(write_outputs=False)
            table = run_variants(pipe, eval_cams, root / f"gen_eval_{n}", sd / "gt" / "lerf_ovs",
                                 sd / "gt" / "ref_lerf", ("gaussdet",))["gaussdet"]
            seconds = round(time.perf_counter() - t, 1)
            sel = json.loads((root / f"gen_{n}" / "views" / "views.json").read_text())
            # coverage against a dense reference: every candidate and every captured view
            st = pipe.scene_tensors
            if objects is None:
                inst = np.load(sd / "gt" / "gaussians.npz")["instance_ids"]
                objects = (inst >= 0) & (st.opacities.cpu().numpy() >= 0.5)
            fr = frame_scene(st.means.cpu().numpy(), st.opacities.cpu().numpy(), gcfg, st.scales.cpu().numpy())
            reference = candidate_cameras(fr, gcfg)[0] + captured
            ref = _seen_counts(st, reference, objects)
            gen = _seen_counts(st, pipe.scene.cameras, objects)
            cap = _seen_counts(st, captured, objects)
            ref3 = ref >= 3
            row = {"model_views": len(pipe.scene.cameras), "lerf_ovs_miou": round(table["lerf_ovs_miou"], 4),
                   "ref_lerf_miou": round(table["ref_lerf_miou"], 4),
                   "calls": {"sam_images": len(pipe.scene.cameras),
                             "qwen_calls": len(pipe.scene.cameras) * (len(base.labels) + len(sents))},
                   "kept_families": sel["generated"]["kept_families"], "candidates": len(sel["candidates"]),
                   "coverage": sel["coverage"],
                   "object_gaussians_seen_ge3_vs_dense_reference": {
                       "generated": round(float((gen[ref3] >= 3).mean()), 4),
                       "captured": round(float((cap[ref3] >= 3).mean()), 4),
                       "reference_views": len(reference),
                       "reference_sees_ge3": round(float(ref3.sum() / max(objects.sum(), 1)), 4)},
                   "seconds": seconds, "timings": {k: round(v, 1) for k, v in pipe.timings.items()}}
            done.write_text(json.dumps(row, indent=1))
            rows[name] = row
        out[root.name] = rows
    return {"preset": preset, "seeds": seeds, "per_seed": out,
            "note": "simulated detector and masks at default noise, rendered at the generated cameras; masks scored "
                    "at the original evaluation cameras (never seen by the models in the generated runs); captured "
                    "numbers from --part budget's kept all-views run"}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--part", choices=["budget", "split", "generated", "detect", "grid"], default="budget")
    ap.add_argument("--counts", default="same", help="--part generated: views to generate ('same' = as captured)")
    ap.add_argument("--preset", default="cluttered")
    ap.add_argument("--seeds", default="0,1,2")
    ap.add_argument("--fractions", default="1,2,4,8", help="1 = all views, k = 1/k of them")
    ap.add_argument("--keep", help="keep the runs here (and resume)")
    ap.add_argument("--detect-fractions", default="1,2,4", help="--part grid: the detector's budgets (1/k)")
    ap.add_argument("--variants", default="", help="--part budget and grid: ablation variants answered from the same runs "
                    "(e.g. no-transfer), each reported beside the default")
    a = ap.parse_args()
    seeds = [int(s) for s in a.seeds.split(",")]
    fr = [int(f) for f in a.fractions.split(",")]
    if a.part == "generated":
        if not a.keep:
            ap.error("--part generated keeps its runs: give --keep DIR")
        counts = [None if c == "same" else int(c) for c in a.counts.split(",")]
        res = {"benchmark": "views", "part": "generated", "machine": machine(),
               **generated(a.preset, seeds, a.keep, counts)}
    elif a.part == "detect":
        if not a.keep:
            ap.error("--part detect starts from a kept all-views run: give --keep DIR")
        res = {"benchmark": "views", "part": "detect", "machine": machine(), **detect(a.preset, seeds, fr, a.keep)}
    elif a.part == "grid":
        if not a.keep:
            ap.error("--part grid keeps its runs: give --keep DIR")
        res = {"benchmark": "views", "part": "grid", "machine": machine(),
               **grid(a.preset, seeds, fr, [int(f) for f in a.detect_fractions.split(",")], a.keep,
                      [v for v in a.variants.split(",") if v])}
    elif a.part == "split":
        if not a.keep:
            ap.error("--part split reads a kept budget run: give --keep DIR")
        res = {"benchmark": "views", "part": "split", "machine": machine(),
               **split(a.keep, [f for f in fr if f > 1], a.preset, seeds)}
    else:
        res = {"benchmark": "views", "part": a.part, "machine": machine(), **budget(a.preset, seeds, fr, a.keep,
                                                                             [v for v in a.variants.split(",") if v])}
    emit(res)


if __name__ == "__main__":
    main()
