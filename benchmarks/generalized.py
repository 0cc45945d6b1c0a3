"""Zero- and multi-target queries on the synthetic presets (#38): the "not here" rule.

For every seed: the whole pipeline with the SIMULATED detector and masks (it answers every
prompt as a detector would: false boxes for absent ones, ``AbsentNoise``), then each
variant answers the scene's categories (LeRF-OVS), its one-target sentences (Ref-LeRF) and
its zero- and multi-target queries (gt/scene.json ``generalized``, scored as GRES:
``gaussdet.eval.generalized``). Variants: the defaults, the paper's setting (its rule: the
0.5 threshold alone), the defaults with the presence threshold at each value of
``--presence``, and each ``--variants`` (default ``no-count-objects``: a sentence keeps
every object it selects, not as many as it names). Per variant: LeRF-OVS, Ref-LeRF, gIoU / N-acc / T-acc, the share of absent
queries answered "not here" and of present queries (categories, sentences, multi-target)
wrongly answered so: a text's 3D answer empty, or, for a view-dependent sentence (answered in
each view from its near views), its mask empty in every evaluation frame. Prints one JSON
object.

    python benchmarks/generalized.py --preset cluttered --seeds 0,1,2 [--keep DIR]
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
import torch
from PIL import Image

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from benchmarks._common import emit, machine  # noqa: E402
from benchmarks.vasd import _seed_pipeline  # noqa: E402


def variant(cfg, name: str):
    from gaussdet.eval.ablations import variant_config

    if name.startswith("presence-"):
        return replace(cfg, query=replace(cfg.query, presence_threshold=float(name[9:])))
    return variant_config(cfg, name)


def one_seed(preset: str, seed: int, root: Path, variants: list[str]) -> dict:
    from gaussdet.eval import evaluate_lerf_ovs, evaluate_ref_lerf
    from gaussdet.eval.generalized import evaluate_generalized
    from gaussdet.pipeline import Pipeline
    from gaussdet.synth.scene import make_scene
    from gaussdet.synth.write import write_scene
    from gaussdet.utils.names import query_filename

    sd = root / "scene"
    if not (sd / "gt" / "scene.json").is_file():
        write_scene(make_scene(preset, seed), sd, progress=False)
    pipe, gt = _seed_pipeline(root, seed)
    pipe.run(write_outputs=False)
    frames, gen = gt["eval_frames"], gt["generalized"]
    out = {}
    for name in variants:
        t = time.perf_counter()
        p = Pipeline(pipe.scene, variant(pipe.config, name), pipe.store, progress=False, log=pipe.log, record=False)
        present = p.answer_queries(save_vasd=False)
        asked = {g["sentence"]: p.answer(g["sentence"]) for g in gen}
        mdir = root / "generalized" / name / "masks"
        p.render_masks({**present, **asked}, frames, mdir, overlays=False)
        absent = [g["sentence"] for g in gen if not g["instances"]]
        here = list(present) + [g["sentence"] for g in gen if g["instances"]]
        res = {**present, **asked}
        shown = {q: any(np.asarray(Image.open(mdir / f / f"{query_filename(q)}.png")).any() for f in frames)
                 for q in res}  # a view-dependent sentence is answered per view: judged by its masks
        nothing = {q: res[q].empty if not p.is_view_dependent(q) else not shown[q] for q in res}
        out[name] = {
            "lerf_ovs_miou": evaluate_lerf_ovs(mdir, sd / "gt" / "lerf_ovs")["miou"],
            "ref_lerf_miou": evaluate_ref_lerf(mdir, sd / "gt" / "ref_lerf", frames=frames)["miou"],
            **evaluate_generalized(mdir, sd, gen, frames),
            "not_here": round(float(np.mean([nothing[q] for q in absent])), 4),
            "false_not_here": round(float(np.mean([nothing[q] for q in here])), 4),
            "false_not_here_queries": sorted(q for q in here if nothing[q]),
            "absent_queries": len(absent), "present_queries": len(here),
            "best_absent": sorted(round(res[q].best, 3) for q in absent),
            "best_present": sorted(round(res[q].best, 3) for q in here),
            "seconds": round(time.perf_counter() - t, 1)}
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--preset", default="cluttered")
    ap.add_argument("--seeds", default="0,1,2")
    ap.add_argument("--presence", default="0.7,0.85,1.0", help="presence thresholds to try on the defaults")
    ap.add_argument("--variants", default="no-count-objects",
                    help="more variants of gaussdet.eval.ablations to answer (comma-separated; '' for none)")
    ap.add_argument("--keep", help="keep the scenes and runs under this folder")
    args = ap.parse_args()
    torch.set_num_threads(2)
    seeds = [int(s) for s in args.seeds.split(",")]
    variants = (["gaussdet", "paper"] + [f"presence-{v}" for v in args.presence.split(",") if v]
                + [v for v in args.variants.split(",") if v])
    per_seed = {}
    for seed in seeds:
        root = Path(args.keep) / f"{args.preset}_{seed}" if args.keep else Path(tempfile.mkdtemp())
        done = root / "generalized.json"
        if done.is_file():
            per_seed[seed] = json.loads(done.read_text())
            continue
        per_seed[seed] = one_seed(args.preset, seed, root, variants)
        tmp = done.with_suffix(".tmp")
        tmp.write_text(json.dumps(per_seed[seed], indent=1))
        tmp.replace(done)
    keys = ("lerf_ovs_miou", "ref_lerf_miou", "giou", "n_acc", "t_acc", "giou_absent-category", "giou_absent-sentence",
            "giou_multi", "not_here", "false_not_here")
    mean = {v: {k: round(float(np.mean([per_seed[s][v][k] for s in seeds if per_seed[s][v].get(k) is not None])), 4)
                for k in keys} for v in variants}
    emit({"benchmark": "generalized", "machine": machine(), "preset": args.preset, "seeds": seeds, "mean": mean,
          "per_seed": per_seed,
          "note": "SIMULATED detector and masks (synthetic benchmark); absent prompts answered with the "
                  "simulation's false boxes (gaussdet.synth.sources.AbsentNoise)"})


if __name__ == "__main__":
    main()
