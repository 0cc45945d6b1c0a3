"""The views the models see (#23): LeRF-OVS and Ref-LeRF mIoU against the number of model
views, and what each costs in model calls.

    python benchmarks/views.py --part budget [--preset cluttered --seeds 0,1,2 --fractions 1,2,4,8]
        [--keep DIR] > benchmarks/results/views_budget_cluttered.json

budget: per seed, the whole pipeline with the SIMULATED detector and masks (default
noise, default configuration) on every view and on 1/2, 1/4, 1/8 of them chosen by the
views stage; output masks are rendered at the scene's evaluation frames in every case
(whether or not the models saw them). ``calls``: SAM images (one per model view) and
Qwen2.5-VL calls (one per model view and prompt: labels and referring sentences). With
``--keep`` finished (seed, budget) pairs are not redone.

    python benchmarks/views.py --part split --keep DIR [--fractions 4]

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


def budget(preset: str, seeds: list[int], fractions: list[int], keep: str | None) -> dict:
    from gaussdet import DetectorConfig, MaskConfig, Pipeline, RunConfig, open_scene
    from gaussdet.eval.ablations import run_variants
    from gaussdet.synth.scene import make_scene
    from gaussdet.synth.write import write_scene

    per_seed: dict = {}
    for seed in seeds:
        root = Path(keep) / f"{preset}_{seed}" if keep else Path(tempfile.mkdtemp())
        sd = root / "scene"
        if not (sd / "gt" / "scene.json").is_file():
            write_scene(make_scene(preset, seed), sd, progress=False)
        gt = json.loads((sd / "gt" / "scene.json").read_text())
        sents = list(dict.fromkeys(e["sentence"] for e in gt["referring"]))
        scene = open_scene(sd)
        n_views = len(scene.cameras)
        base = RunConfig(labels=gt["object_categories"], queries=gt["object_categories"], referring=sents,
                         masks=MaskConfig(source="simulated"), detector=DetectorConfig(name="simulated"),
                         views=gt["eval_frames"], seed=seed)
        rows = {}
        for f in fractions:
            count = None if f == 1 else max(2, n_views // f)
            name = "all" if count is None else f"1/{f}"
            done = root / f"result_{f}.json"
            if keep and done.is_file():
                rows[name] = json.loads(done.read_text())
                continue
            t = time.perf_counter()
            pipe = Pipeline(scene, replace(base, model_views=count), root / f"run_{f}", progress=False,
                            log=lambda *a: None)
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
            rows[name] = row
            if keep:
                tmp = done.with_suffix(".tmp")
                tmp.write_text(json.dumps(row, indent=1))
                tmp.replace(done)
        per_seed[seed] = {"views": n_views, "objects": len(gt["objects"]), "gaussians": len(scene.gaussians),
                          "budgets": rows}
    names = list(next(iter(per_seed.values()))["budgets"])
    mean = {n: {k: round(float(np.mean([per_seed[s]["budgets"][n][k] for s in seeds])), 4)
                for k in ("lerf_ovs_miou", "ref_lerf_miou")} for n in names}
    for n in names:
        if "all" in mean:
            mean[n]["delta_vs_all"] = {k: round(mean[n][k] - mean["all"][k], 4) for k in ("lerf_ovs_miou", "ref_lerf_miou")}
    return {"preset": preset, "seeds": seeds, "mean": mean, "per_seed": per_seed,
            "note": "simulated detector and masks at default noise (synthetic benchmark); masks scored at the "
                    "evaluation frames whether or not the models saw them"}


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


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--part", choices=["budget", "split"], default="budget")
    ap.add_argument("--preset", default="cluttered")
    ap.add_argument("--seeds", default="0,1,2")
    ap.add_argument("--fractions", default="1,2,4,8", help="1 = all views, k = 1/k of them")
    ap.add_argument("--keep", help="keep the runs here (and resume)")
    a = ap.parse_args()
    seeds = [int(s) for s in a.seeds.split(",")]
    fr = [int(f) for f in a.fractions.split(",")]
    if a.part == "split":
        if not a.keep:
            ap.error("--part split reads a kept budget run: give --keep DIR")
        res = {"benchmark": "views", "part": "split", "machine": machine(),
               **split(a.keep, [f for f in fr if f > 1], a.preset, seeds)}
    else:
        res = {"benchmark": "views", "part": a.part, "machine": machine(), **budget(a.preset, seeds, fr, a.keep)}
    emit(res)


if __name__ == "__main__":
    main()
