"""GaussDet and its ablations on one processed scene, scored with the official protocols.

Variants (paper, section 6 and supplementary D, plus two beyond the paper):
``gaussdet`` (defaults), ``no-sbr`` (background votes discarded), ``topk-<K>`` (one K
instead of the ensemble), ``bbox`` (the "GaussDet + bbox" baseline), ``kmeans``
(OpenGaussian-style k-means groups), ``occlusion-aware`` (significance from the full
scene render), ``sum-norm`` (group scores from sum-normalised distributions instead of
max-relative ones); and the bilateral filter: ``no-filter``, ``sigma-<f>`` (spatial sigma
f times the scene's median 16-NN distance).
"""

from __future__ import annotations

import copy
import time
from dataclasses import replace
from pathlib import Path

from gaussdet.eval.lerf_ovs import evaluate_lerf_ovs
from gaussdet.eval.ref_lerf import evaluate_ref_lerf
from gaussdet.vasd.stats import DEFAULT_KS

DEFAULT_VARIANTS = ("gaussdet", "no-sbr", "topk-20", "topk-0", "bbox", "kmeans", "occlusion-aware", "sum-norm")
FILTER_VARIANTS = ("no-filter", "sigma-0.5", "sigma-2", "sigma-4")
# Every single K of the paper's ensemble (0 = all views): the synthetic benchmark's full table.
BENCHMARK_VARIANTS = ("gaussdet", "no-sbr", *(f"topk-{k}" for k in DEFAULT_KS), "bbox", "kmeans", "occlusion-aware",
                      "sum-norm")


def run_variants(pipe, views: list[str], out_root: str | Path, lerf_labels: str | Path | None,
                 ref_annotations: str | Path | None, variants=DEFAULT_VARIANTS, kmeans_k: int | None = None) -> dict:
    from gaussdet.pipeline import Pipeline, render_query_masks

    out_root = Path(out_root)
    c = pipe.cfg
    groups = pipe.groups()
    base_v = c.vasd_config()
    det = pipe.detections("labels", c.labels)
    rdet = pipe.detections("referring", c.referring) if c.referring else None
    index = pipe.neighbor_index()
    report = {}
    for name in variants:
        t = time.perf_counter()
        qcfg = c.query_config()
        vcfg = base_v
        assign = "vasd"
        g = groups
        tag = ""
        p = pipe
        if name == "no-sbr":
            vcfg = replace(base_v, sbr=False)
        elif name.startswith("topk-"):
            qcfg = replace(qcfg, topk=int(name[5:]))
        elif name == "bbox":
            assign = "bbox"
        elif name == "sum-norm":
            qcfg = replace(qcfg, score_norm="sum")
        elif name == "no-filter":
            qcfg = replace(qcfg, bilateral=False)
        elif name.startswith("sigma-"):
            qcfg = replace(qcfg, sigma_spatial_scale=float(name[6:]))
        elif name == "occlusion-aware":
            vcfg = replace(base_v, occlusion_aware=True)
            tag = "_occl"
        elif name == "kmeans":
            kc = copy.deepcopy(c)
            kc.grouping = "kmeans"
            kc.kmeans_k = kmeans_k or max(8, 2 * max(groups.num_groups(lv) for lv in groups.levels))
            p = Pipeline(kc, pipe.out, progress=pipe.progress, log=pipe.log, record=False)
            p._st = pipe._st
            g = p.groups()
            tag = "_kmeans"
        stats = p.view_stats(g, vcfg, tag=tag)
        results = {}
        vasds = p.vasd(stats, det, vcfg, assign)
        for q in c.queries:
            results[q] = p._score(q, g, vasds, 1 + c.labels.index(q), index, qcfg)
        for s in c.referring:
            rv = p.vasd(stats, rdet.subset([s]), vcfg, assign)
            results[s] = p._score(s, g, rv, 1, index, qcfg)
        mdir = out_root / name / "masks"
        render_query_masks(pipe, results, views, mdir, overlays=None)
        entry = {"seconds": round(time.perf_counter() - t, 2)}
        if lerf_labels is not None:
            entry["lerf_ovs_miou"] = evaluate_lerf_ovs(mdir, lerf_labels)["miou"]
        if ref_annotations is not None and c.referring:
            r = evaluate_ref_lerf(mdir, ref_annotations, frames=views)
            entry["ref_lerf_miou"] = r["miou"]
            entry["ref_lerf_miou_refersplat"] = r["miou_refersplat"]
        report[name] = entry
        pipe.log(f"variant {name}: " + ", ".join(f"{k} {v:.3f}" for k, v in entry.items()))
    return report
