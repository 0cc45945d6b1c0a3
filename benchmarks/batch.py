"""Many scenes: `gaussdet batch` one after another vs `--ray local`, same run, same machine.

4 small synthetic scenes (simulated masks and detector), each a full `gaussdet run`.
Prints one JSON object: wall time of each engine, per-scene seconds, and Ray's start-up
cost (ray.init plus one empty task on a fresh worker), so the speed-up is read against it.

    python benchmarks/batch.py [--preset small] [--scenes 4] [--cpus-per-scene 1]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import emit, machine  # noqa: E402

from gaussdet.synth.scene import make_scene  # noqa: E402
from gaussdet.synth.write import write_scene  # noqa: E402


def ray_startup() -> dict:
    code = ("import time, ray; t = time.perf_counter(); ray.init(include_dashboard=False, log_to_driver=False); "
            "a = time.perf_counter(); ray.get(ray.remote(lambda: 0).remote()); b = time.perf_counter(); "
            "print(a - t, b - a); ray.shutdown()")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.split()
    return {"ray_init_s": round(float(out[-2]), 2), "first_task_s": round(float(out[-1]), 2)}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--preset", default="small")
    ap.add_argument("--scenes", type=int, default=4)
    ap.add_argument("--cpus-per-scene", type=float, default=1.0)
    args = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="gaussdet-batch-bench-"))
    entries = []
    for i in range(args.scenes):
        d = tmp / f"scene{i}"
        write_scene(make_scene(args.preset, seed=i), d, progress=False)
        gt = json.loads((d / "gt" / "scene.json").read_text())
        entries.append({"name": f"s{i}", "scene": str(d), "labels": gt["object_categories"],
                        "referring": list(dict.fromkeys(e["sentence"] for e in gt["referring"]))[:6],
                        "views": gt["eval_frames"], "lerf_labels": str(d / "gt" / "lerf_ovs")})
    manifest = tmp / "manifest.json"
    manifest.write_text(json.dumps({"defaults": {"mask_source": "simulated", "detector": "simulated"},
                                    "scenes": entries}))
    result = {"benchmark": "batch", "preset": args.preset, "scenes": args.scenes, "machine": machine(),
              "cpus_per_scene": args.cpus_per_scene}
    for engine, extra in (("sequential", []), ("ray_local", ["--ray", "local", "--cpus-per-scene",
                                                            str(args.cpus_per_scene)])):
        out = tmp / engine
        t = time.perf_counter()
        subprocess.run([sys.executable, "-m", "gaussdet", "batch", str(manifest), "--out", str(out), *extra],
                       check=True, capture_output=True)
        wall = time.perf_counter() - t
        s = json.loads((out / "summary.json").read_text())
        result[engine] = {"wall_s": round(wall, 2),
                          "scene_s": [r["seconds"] for r in s["scenes"]],
                          "lerf_ovs_miou_mean": s["mean"].get("lerf_ovs_miou", {}).get("mean")}
        t = time.perf_counter()
        subprocess.run([sys.executable, "-m", "gaussdet", "batch", str(manifest), "--out", str(out), *extra],
                       check=True, capture_output=True)
        result[engine]["rerun_all_skipped_s"] = round(time.perf_counter() - t, 2)
    result["ray_startup"] = ray_startup()
    result["speedup_ray_vs_sequential"] = round(result["sequential"]["wall_s"] / result["ray_local"]["wall_s"], 2)
    result["note"] = ("each engine is one 'gaussdet batch' process (its Python, torch and Ray start-up included); "
                      "with --cpus-per-scene 1 each Ray scene computes with 1 thread, the sequential one with all")
    emit(result)


if __name__ == "__main__":
    main()
