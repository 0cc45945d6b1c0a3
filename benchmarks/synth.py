"""Synthetic benchmark self-checks: generation time per preset, ground-truth/label/
evaluator agreement (rendered GT instances scored with the LeRF-OVS evaluator against
the scene's own label files), and the simulated detector's precision and recall.

    python benchmarks/synth.py [--presets small,cluttered] [--seed 0]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from benchmarks._common import emit, machine  # noqa: E402
from gaussdet.eval import evaluate_lerf_ovs  # noqa: E402
from gaussdet.synth.check import detection_precision_recall, write_gt_predictions  # noqa: E402
from gaussdet.synth.scene import make_scene  # noqa: E402
from gaussdet.synth.sources import load_gt, simulated_detections  # noqa: E402
from gaussdet.synth.write import write_scene  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--presets", default="small,cluttered")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    out = {"benchmark": "synth", "machine": machine(), "presets": {}}
    for preset in args.presets.split(","):
        with tempfile.TemporaryDirectory() as td:
            t = time.perf_counter()
            scene = make_scene(preset, args.seed)
            write_scene(scene, td, progress=False)
            t_make = time.perf_counter() - t
            gt = load_gt(td)
            pred = write_gt_predictions(td, Path(td) / "gt_pred")
            ev = evaluate_lerf_ovs(pred, Path(td) / "gt" / "lerf_ovs")
            det = simulated_detections(td, gt["object_categories"], seed=args.seed)
            pr = detection_precision_recall(td, det)
            out["presets"][preset] = {
                "seconds_to_make": round(t_make, 2), "gaussians": len(scene.gaussians), "objects": len(scene.objects),
                "categories": len(gt["object_categories"]), "views": len(scene.cameras),
                "stacked_objects": sum(o.support is not None for o in scene.objects),
                "eval_frames": len(gt["eval_frames"]), "referring_sentences": len(gt["referring"]),
                "gt_render_vs_labels_miou": round(ev["miou"], 4),
                "simulated_detector_default_noise": {k: round(v, 4) if isinstance(v, float) else v for k, v in pr.items()},
            }
    emit(out)


if __name__ == "__main__":
    main()
