"""``gaussdet demo``: the whole pipeline on a built-in synthetic scene, with a report.

The detector and the 2D masks are the synthetic benchmark's SIMULATED sources (noisy
boxes and SAM-like masks made from the ground truth): the demo needs no network and no
model weights, and says so in its output and report.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import cv2
import matplotlib
import numpy as np

from gaussdet.config import DetectorConfig, MaskConfig, RunConfig
from gaussdet.contact import contact_sheet
from gaussdet.errors import GaussDetError
from gaussdet.eval.ablations import DEFAULT_VARIANTS, run_variants
from gaussdet.eval.groups import group_quality
from gaussdet.io.scene import open_scene, read_image
from gaussdet.pipeline import Pipeline
from gaussdet.synth.scene import PRESETS, make_scene
from gaussdet.synth.sources import instance_mask
from gaussdet.synth.write import write_scene
from gaussdet.utils.atomic import save_png, write_json, write_text

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402  (after choosing the file backend)


def run_demo(out: str | Path, preset: str = "small", seed: int = 0, variants=None) -> Path:
    if preset not in PRESETS:
        raise GaussDetError(f"unknown preset '{preset}' (choose from {', '.join(PRESETS)})")
    out = Path(out)
    t0 = time.perf_counter()
    timings = {}
    print("gaussdet demo: detector and masks are SIMULATED from the synthetic ground truth "
          "(no network, no model weights)")
    scene_dir = out / "scene"
    t = time.perf_counter()
    if not (scene_dir / "gt" / "scene.json").is_file():
        print(f"making synthetic scene '{preset}' (seed {seed}) -> {scene_dir}")
        write_scene(make_scene(preset, seed), scene_dir)
    timings["synthetic scene"] = time.perf_counter() - t
    gt = json.loads((scene_dir / "gt" / "scene.json").read_text())
    cats = gt["object_categories"]
    sents = list(dict.fromkeys(e["sentence"] for e in gt["referring"]))
    cfg = RunConfig(labels=cats, queries=cats, referring=sents, masks=MaskConfig(source="simulated"),
                    detector=DetectorConfig(name="simulated"), views=gt["eval_frames"], seed=seed)
    pipe = Pipeline(open_scene(scene_dir), cfg, out / "run")
    res = pipe.run()
    timings.update({f"pipeline: {k}": v for k, v in res.timings.items()})
    t = time.perf_counter()
    table = run_variants(pipe, gt["eval_frames"], out / "ablations", scene_dir / "gt" / "lerf_ovs",
                         scene_dir / "gt" / "ref_lerf", variants or DEFAULT_VARIANTS)
    timings["evaluation and ablations"] = time.perf_counter() - t
    groups = group_report(pipe, scene_dir)
    for lv, q in groups.items():
        b, a = q["before"], q.get("after", q["before"])
        print(f"instance groups (level {lv}): {b['groups']} -> {a['groups']} with repair; object-group purity "
              f"{_num(b['median_object_group_purity'])} -> {_num(a['median_object_group_purity'])}; best-match IoU "
              f"{_num(b['mean_object_best_match_iou'])} -> {_num(a['mean_object_best_match_iou'])}")
    report = write_report(out, pipe, res, table, timings, gt, preset, seed, groups)
    print(f"demo finished in {time.perf_counter() - t0:.0f} s: report {report}")
    g = table["gaussdet"]
    print(f"GaussDet on the simulated benchmark: LeRF-OVS mIoU {g['lerf_ovs_miou']:.3f}, "
          f"Ref-LeRF mIoU {g.get('ref_lerf_miou', float('nan')):.3f}")
    return out


def _num(v) -> str:
    return "-" if v is None else f"{v:.3f}"


def group_report(pipe: Pipeline, scene_dir: Path) -> dict:
    """Per level: the instance groups against the ground truth before and after group
    repair (:func:`gaussdet.eval.group_quality`), so a regression shows without the
    evaluators."""
    inst = np.load(scene_dir / "gt" / "gaussians.npz")["instance_ids"]
    before, after = pipe.view_stats(), pipe.vasd_stats()
    out = {}
    for lv in before:
        out[lv] = {"before": group_quality(before[lv].group_ids, inst)}
        if after is not before:
            out[lv]["after"] = group_quality(after[lv].group_ids, inst)
    return out


def write_report(out: Path, pipe: Pipeline, res, table, timings, gt, preset, seed, groups: dict | None = None) -> Path:
    fig = out / "figures"
    fig.mkdir(parents=True, exist_ok=True)
    # 1. overlays: the first eval frame, every category query
    frame = gt["eval_frames"][0]
    cam = pipe.scene.camera(frame)
    rgb = pipe.scene.load_image(cam)
    inst = instance_mask(pipe.scene.root, frame)
    cat_of = {o["instance"]: o["category"] for o in gt["objects"]}
    tiles, labels = [rgb], ["image"]
    for q in pipe.config.query_texts:
        m = read_image(pipe.store.mask_path(frame, q))[..., 0] > 127
        want = np.isin(inst, [i for i, c in cat_of.items() if c == q])
        tiles.append(highlight(rgb, m, want))
        labels.append(f"{q}: IoU {mask_iou(m, want):.2f}")
    save_png(fig / "queries.png", contact_sheet(tiles, labels, thumb_width=240))
    ref_tiles, ref_labels = [], []
    for e in [e for e in gt["referring"] if e["frame"] == frame][:8]:
        p = pipe.store.mask_path(frame, e["sentence"])
        if p.is_file():
            m, want = read_image(p)[..., 0] > 127, inst == e["instance"]
            ref_tiles.append(highlight(rgb, m, want))
            ref_labels.append(f"{e['sentence']}: IoU {mask_iou(m, want):.2f}")
    if ref_tiles:
        save_png(fig / "referring.png", contact_sheet(ref_tiles, ref_labels, thumb_width=240))
    vasd_plot(fig / "vasd.png", res, pipe)
    rows = [(k, v.get("lerf_ovs_miou", float("nan")), v.get("ref_lerf_miou", float("nan")),
             v.get("ref_lerf_miou_refersplat", float("nan"))) for k, v in table.items()]
    names = {"gaussdet": "GaussDet (defaults: the best measured setting)", "paper": "GaussDet, the paper's setting (--paper)",
             "repair": "paper + group repair", "no-sbr": "no SBR", "topk-20": "single K = 20", "topk-0": "single K = all views",
             "bbox": "GaussDet + bbox", "kmeans": "k-means groups", "occlusion-aware": "paper + occlusion-aware significance",
             "sum-norm": "sum-normalised group scores"}
    md = ["# GaussDet demo report", "",
          f"Synthetic scene `{preset}` (seed {seed}): {len(pipe.scene.gaussians):,} Gaussians, "
          f"{len(gt['objects'])} objects of {len(gt['object_categories'])} categories, {len(pipe.scene.cameras)} views, "
          f"{len(gt['eval_frames'])} evaluation frames, {len(pipe.config.referring)} referring expressions.", "",
          "**The detector and the 2D masks are SIMULATED** from the scene's ground truth (noisy boxes with misses, "
          "false positives and class confusion; SAM-like masks with over- and under-segmentation). These numbers "
          "measure GaussDet's 3D lifting on synthetic data, not a real detector on real scenes.", "",
          "## Segmentation quality", "",
          "**Defaults and the paper.** GaussDet's defaults are the best setting measured on the project's "
          "benchmarks, beyond the paper: each Gaussian's group chosen from its two nearest cluster centres by "
          "the masks under its projected centre, occlusion-aware significance, instance groups repaired from their "
          "Gaussians' label votes, a referring sentence's groups gated by its head category's label score, and "
          "view-dependent sentences ('the leftmost mug') answered in each view from the views around it, each of "
          "whose answers is carried to the view by its rank among the head category's groups, left to right. "
          "'the paper's setting (--paper)' is the paper exactly; its ablations (no SBR, single K, bbox, k-means) "
          "depart from that setting, as in the paper.", "",
          "**SBR** (Semantic Background Regulariser, paper section 6.2) keeps the detector's background votes in "
          "every group's VASD: a group made mostly of table, floor or floaters then scores as background instead of "
          "being forced onto a label, which is why removing it ('no SBR') collapses both benchmarks. **Ref-LeRF "
          "(ReferSplat-compatible)** scores only the last sentence of each (frame, category), as ReferSplat's "
          "evaluation ends up doing (its renderer names files by category, so later sentences overwrite earlier "
          "ones); the plain Ref-LeRF column scores every sentence.", "", "| variant | LeRF-OVS mIoU | Ref-LeRF mIoU | Ref-LeRF (ReferSplat-compatible) |",
          "|---|---|---|---|"]
    md += [f"| {names.get(k, k)} | {a:.3f} | {b:.3f} | {c:.3f} |" for k, a, b, c in rows]
    if groups:
        md += ["", "## Instance groups against the ground truth", "",
               "Before and after group repair (the defaults split a group whose Gaussians' label votes disagree): "
               "the median purity of the object groups (share of a group's Gaussians from its majority object) and "
               "the mean over objects of their best-match IoU (largest IoU, as Gaussian sets, with any one group).",
               "", "| level | groups | object-group purity | best-match IoU |", "|---|---|---|---|"]
        for lv, q in groups.items():
            b, a = q["before"], q.get("after", q["before"])
            md.append(f"| {lv} | {b['groups']} -> {a['groups']} | {_num(b['median_object_group_purity'])} -> "
                      f"{_num(a['median_object_group_purity'])} | {_num(b['mean_object_best_match_iou'])} -> "
                      f"{_num(a['mean_object_best_match_iou'])} |")
        md += ["", "(- : no group there has an object for its majority: the objects are merged into larger groups.)"]
    md += ["", "## Queries on one view", "",
           "The selection keeps the image's own colours with a yellow outline; everything else is dimmed; the "
           "ground truth is outlined in cyan. Titles give each mask's IoU with the ground truth in this view.", "",
           "![queries](figures/queries.png)", ""]
    if ref_tiles:
        md += ["## Referring expressions (zero-shot)", "", "![referring](figures/referring.png)", ""]
    md += ["## VASD of some instance groups (level m)", "", "![vasd](figures/vasd.png)", "",
           "## Timing (2-core CPU)", "", "| stage | seconds |", "|---|---|"]
    md += [f"| {k} | {v:.1f} |" for k, v in timings.items()]
    md += ["", "Outputs: `run/scores/`, `run/segments/` (PLY, opens in any 3DGS viewer), `run/masks/`, `run/overlays/`."]
    write_text(out / "report.md", "\n".join(md) + "\n")
    write_json(out / "report.json", {"variants": table, "timings": timings, "preset": preset, "seed": seed,
                                     "groups": groups or {}, "simulated_sources": True})
    return out / "report.md"


def vasd_plot(path: Path, res, pipe, n_groups: int = 6) -> None:
    """Bar charts of the VASD of the largest groups (background first)."""
    lv = "m" if "m" in res.vasd else next(iter(res.vasd))
    v = res.vasd[lv]
    ids = res.stats[lv].group_ids  # the groups the answers used (repaired, if so)
    sizes = np.bincount(ids[ids >= 0], minlength=v.ensemble.shape[0])
    fg = 1.0 - v.ensemble[:, 0]
    objects = [g for g in np.argsort(-(fg * np.log1p(sizes))) if fg[g] > 0.3][: n_groups - 2]
    backgrounds = [g for g in np.argsort(-sizes) if g not in objects][:2]
    top = list(objects) + backgrounds
    names = ["background"] + v.prompts
    inst = np.load(pipe.scene.root / "gt" / "gaussians.npz")["instance_ids"]
    cat_of = {o["instance"]: o["category"] for o in json.loads((pipe.scene.root / "gt" / "scene.json").read_text())["objects"]}
    fig, axes = plt.subplots(2, (len(top) + 1) // 2, figsize=(4 * ((len(top) + 1) // 2), 6), squeeze=False)
    for ax, g in zip(axes.flat, top):
        d = v.ensemble[g]
        ax.bar(range(len(names)), d, color=["#888888"] + ["#1A6566"] * len(v.prompts))
        ax.set_xticks(range(len(names)))
        ax.set_xticklabels(names, rotation=60, ha="right", fontsize=7)
        ax.set_ylim(0, 1)
        what, share = covered_object(inst[ids == g], cat_of)
        ax.set_title(f"group {g}: {what} ({share:.0%} of {sizes[g]} Gaussians)", fontsize=9)
    for ax in list(axes.flat)[len(top):]:
        ax.axis("off")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def highlight(rgb: np.ndarray, pred: np.ndarray, truth: np.ndarray | None = None) -> np.ndarray:
    """The selection in its own colours (visible whatever its colour), outlined in yellow;
    the rest dimmed; the ground truth outlined in cyan."""
    out = rgb.astype(np.float32)
    out[~pred] = 0.3 * out[~pred] + 0.7 * 40.0
    k = np.ones((3, 3), np.uint8)
    if truth is not None:
        out[cv2.morphologyEx(truth.astype(np.uint8), cv2.MORPH_GRADIENT, k).astype(bool)] = (0, 230, 255)
    out[cv2.morphologyEx(pred.astype(np.uint8), cv2.MORPH_GRADIENT, k).astype(bool)] = (255, 215, 0)
    return out.astype(np.uint8)


def mask_iou(a: np.ndarray, b: np.ndarray) -> float:
    union = np.logical_or(a, b).sum()
    return float(np.logical_and(a, b).sum() / union) if union else 0.0


def covered_object(instances: np.ndarray, category_of: dict) -> tuple[str, float]:
    """The majority ground-truth object of a group's Gaussians (synthetic scenes) and its share."""
    if len(instances) == 0:
        return "empty", 0.0
    vals, counts = np.unique(instances, return_counts=True)
    top = vals[np.argmax(counts)]
    name = category_of.get(int(top), "background") if top >= 0 else "background"
    return (f"{name} #{int(top)}" if top >= 0 else name), float(counts.max() / counts.sum())
