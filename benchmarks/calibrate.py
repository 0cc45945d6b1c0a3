"""The calibrated preset against the paper's own ablations (#39): does the paper setting, on
SIMULATED sources, lose what the paper's table says it loses on real LeRF?

    python benchmarks/calibrate.py [--preset calibrated] [--seeds 3,4,5] [--keep DIR]
                                   [--set errors.misread=0.3 --set mask_noise.over_segment=0.4 ...]

Per seed: the scene (``gaussdet synth --preset ...``), the paper setting and its ablations
(``no-sbr``, ``bbox``, ``single-label``, every single K of the ensemble), LeRF-OVS and Ref-LeRF;
then the paper's table as ratios and differences over the seeds' means, each with its band
and whether it lands inside:

| band | the paper (real LeRF) | target |
|---|---|---|
| bbox / VASD, LeRF-OVS | 35.5 / 69.9 = 0.51 | 0.51 +- 0.10 |
| bbox / VASD, Ref-LeRF | 29.1 / 45.9 = 0.63 | 0.63 +- 0.10 |
| no SBR / full, LeRF-OVS | 63.3 / 69.9 = 0.91 | 0.91 +- 0.05 |
| single label - full label space | 68.9 - 69.9, 46.3 - 45.9 | within 0.02, both |
| K ensemble - best single K | near the best (K = 80) | within 0.02 (LeRF-OVS) |
| the paper setting, absolute | 69.9 LeRF-OVS, 45.9 Ref-LeRF | 0.70 +- 0.07, 0.46 +- 0.07 |

``--set`` changes one recorded noise parameter of the scenes (``errors.*``: CorrelatedErrors,
``detector_noise.*``, ``referring_noise.*``, ``mask_noise.*``) before the run: how the preset's
numbers were chosen on seeds 0-1. ``--defaults`` adds the defaults (``gaussdet``) and their
margin over the paper setting (#39 asks for 0.10 on both metrics). Runs kept in ``--keep`` are reused: the masks and groups
while only the detectors' noise changes, every finished stage while nothing does. Prints one
JSON object.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from benchmarks._common import emit, machine  # noqa: E402
from benchmarks.vasd import _seed_pipeline  # noqa: E402

KS = (20, 40, 60, 80, 120, 0)  # the paper's ensemble (DEFAULT_KS), each alone
VARIANTS = ("paper", "no-sbr", "bbox", "single-label") + tuple(f"topk-{k}" for k in KS)
METRICS = ("lerf_ovs_miou", "ref_lerf_miou")
NOISE_KEYS = ("errors", "detector_noise", "referring_noise", "mask_noise")


def parse_sets(items: list[str]) -> dict[str, dict]:
    """['errors.misread=0.3', ...] -> {'errors': {'misread': 0.3}}; values as JSON (true, 0.3)."""
    out: dict[str, dict] = {}
    for item in items:
        key, _, value = item.partition("=")
        group, _, name = key.partition(".")
        if group not in NOISE_KEYS or not name or not value:
            raise SystemExit(f"--set {item}: expected GROUP.NAME=VALUE with GROUP one of {', '.join(NOISE_KEYS)}")
        out.setdefault(group, {})[name] = json.loads(value)
    return out


def apply_sets(scene_dir: Path, sets: dict[str, dict]) -> None:
    """Write the changed noise parameters into the scene's gt/scene.json (atomic)."""
    from gaussdet.utils.atomic import write_json

    p = scene_dir / "gt" / "scene.json"
    gt = json.loads(p.read_text())
    for group, values in sets.items():
        gt[group] = {**(gt.get(group) or {}), **values}
    write_json(p, gt)


def bands(mean: dict) -> dict:
    """The paper's table as ratios and differences of the seeds' means, each in or out of its band."""
    p, lerf, ref = mean["paper"], "lerf_ovs_miou", "ref_lerf_miou"
    best_k = max((f"topk-{k}" for k in KS), key=lambda v: mean[v][lerf])
    rows = {
        "bbox_over_vasd_lerf": (mean["bbox"][lerf] / max(p[lerf], 1e-9), 0.51, 0.10),
        "bbox_over_vasd_ref": (mean["bbox"][ref] / max(p[ref], 1e-9), 0.63, 0.10),
        "no_sbr_over_full_lerf": (mean["no-sbr"][lerf] / max(p[lerf], 1e-9), 0.91, 0.05),
        "single_label_minus_full_lerf": (mean["single-label"][lerf] - p[lerf], 0.0, 0.02),
        "single_label_minus_full_ref": (mean["single-label"][ref] - p[ref], 0.0, 0.02),
        "ensemble_minus_best_k_lerf": (p[lerf] - mean[best_k][lerf], 0.0, 0.02),
        "paper_lerf": (p[lerf], 0.70, 0.07),
        "paper_ref": (p[ref], 0.46, 0.07),
    }
    out = {k: {"value": round(v, 4), "target": t, "band": b, "inside": bool(abs(v - t) <= b)}
           for k, (v, t, b) in rows.items()}
    out["ensemble_minus_best_k_lerf"]["best_single_k"] = best_k
    return out


def run_seed(preset: str, seed: int, root: Path, sets: dict, variants=VARIANTS) -> dict:
    from gaussdet.eval.ablations import run_variants
    from gaussdet.synth.scene import make_scene
    from gaussdet.synth.write import write_scene

    sd = root / "scene"
    t = time.perf_counter()
    if not (sd / "gt" / "scene.json").is_file():
        write_scene(make_scene(preset, seed), sd, progress=False)
    if sets:
        apply_sets(sd, sets)
    pipe, gt = _seed_pipeline(root, seed)
    table = run_variants(pipe, gt["eval_frames"], root / "ablations", sd / "gt" / "lerf_ovs", sd / "gt" / "ref_lerf",
                         variants, kmeans_k=64)
    return {"variants": table, "seconds": round(time.perf_counter() - t, 1), "objects": len(gt["objects"]),
            "views": len(pipe.scene.cameras), "noise": {k: gt.get(k) for k in NOISE_KEYS},
            "timings": {k: round(v, 1) for k, v in pipe.timings.items()}}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--preset", default="calibrated")
    ap.add_argument("--seeds", default="3,4,5", help="the preset's parameters were chosen on seeds 0-1; 3-5 report them, unseen")
    ap.add_argument("--keep", help="keep each seed's scene and run here (reused when run again)")
    ap.add_argument("--set", action="append", default=[], metavar="GROUP.NAME=VALUE")
    ap.add_argument("--defaults", action="store_true", help="also the defaults (gaussdet), against the paper setting")
    args = ap.parse_args()
    sets = parse_sets(args.set)
    seeds = [int(s) for s in args.seeds.split(",")]
    base = Path(args.keep) if args.keep else Path(tempfile.mkdtemp())
    variants = VARIANTS + (("gaussdet",) if args.defaults else ())
    per_seed = {s: run_seed(args.preset, s, base / f"{args.preset}_{s}", sets, variants) for s in seeds}
    mean = {v: {m: round(float(np.mean([per_seed[s]["variants"][v][m] for s in seeds])), 4) for m in METRICS}
            for v in variants}
    out = bands(mean)
    if args.defaults:  # #39: the defaults beat the paper setting by at least 0.10 on both metrics
        out.update({f"defaults_minus_paper_{m[:3]}": {"value": round(mean["gaussdet"][m] - mean["paper"][m], 4),
                                                       "at_least": 0.10,
                                                       "inside": mean["gaussdet"][m] - mean["paper"][m] >= 0.10}
                    for m in METRICS})
    emit({"benchmark": "calibrate", "machine": machine(), "preset": args.preset, "seeds": seeds,
          "set": sets, "bands": out, "mean": mean, "per_seed": per_seed,
          "note": "SIMULATED detector, referring detector and masks (synthetic benchmark) with the preset's "
                  "recorded noise (per_seed.noise); the paper setting and its ablations, scored as LeRF-OVS and "
                  "Ref-LeRF"})


if __name__ == "__main__":
    main()
