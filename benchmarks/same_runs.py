"""Two codes, the same runs: make reference runs with one checkout and compare them with
another's, byte for byte (a refactor's behaviour check).

    python benchmarks/same_runs.py make DEST [--only cluttered,donut]
    python benchmarks/same_runs.py compare A B

``make`` writes, with whatever ``gaussdet`` is importable (put another checkout first on
PYTHONPATH to make a reference with its code):

* ``DEST/cluttered_0``: the cluttered preset, seed 0, the defaults, every stage and every
  output (simulated masks and detector: the synthetic benchmark's instruments);
* ``DEST/donut``: the real donut PLY without cameras: 8 generated views (160x120), the
  classical masks on their images, detections given as a COCO file (the rendered alpha's
  box as "donut", its upper half as "icing"), the defaults.

The scenes they read live in ``DEST/../same_runs_scenes`` (shared, so both codes read
the same files and the same paths enter run.json). ``compare`` walks both OUT folders and
prints one JSON object: every file present in one and not the other, and every file
whose bytes differ (``.npz``: whose arrays differ), each folder's own path read as
``<OUT>`` (``fingerprints.json``, a cache of paths and mtimes, is skipped). ``same`` is
true when nothing differs.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import zipfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from benchmarks._common import FIXTURES, emit, machine  # noqa: E402

SKIP = {"fingerprints.json"}


def make_cluttered(dest: Path, scenes: Path) -> dict:
    from gaussdet import DetectorConfig, MaskConfig, Pipeline, RunConfig, open_scene
    from gaussdet.synth.scene import make_scene
    from gaussdet.synth.write import write_scene

    sd = scenes / "cluttered_0"
    if not (sd / "gt" / "scene.json").is_file():
        write_scene(make_scene("cluttered", 0), sd, progress=False)
    gt = json.loads((sd / "gt" / "scene.json").read_text())
    sents = list(dict.fromkeys(e["sentence"] for e in gt["referring"]))
    cfg = RunConfig(labels=gt["object_categories"], queries=gt["object_categories"], referring=sents,
                    masks=MaskConfig(source="simulated"), detector=DetectorConfig(name="simulated"),
                    views=gt["eval_frames"], seed=0)
    res = Pipeline(open_scene(sd), cfg, dest / "cluttered_0", progress=False).run()
    return {q: int(r.selected.sum()) for q, r in res.results.items()}


def make_donut(dest: Path, scenes: Path) -> dict:
    from gaussdet import DetectorConfig, MaskConfig, Pipeline, RunConfig, open_scene
    from gaussdet.io.scene import SceneConfig
    from gaussdet.render.view import render_view, scene_tensors
    from gaussdet.views import GenerateConfig, generate_views

    donut = scenes / "donut.ply"  # a copy: both codes read the same path
    if not donut.is_file():
        scenes.mkdir(parents=True, exist_ok=True)
        shutil.copy(FIXTURES / "donut_3dgs" / "fused.ply", donut)
    gen = GenerateConfig(count=8, size=(160, 120))
    dets = scenes / "donut_detections.json"
    if not dets.is_file():  # boxes on the views the run will generate (same rule, same names)
        scene = open_scene(SceneConfig(str(donut)))
        st = scene_tensors(scene.gaussians)
        gv = generate_views(st, gen, None, progress=False)
        images, anns = [], []
        for i, cam in enumerate(sorted(gv.cameras, key=lambda c: c.name)):
            a = render_view(st, cam).alphas.cpu().numpy().reshape(cam.height, cam.width) > 0.5
            ys, xs = np.nonzero(a)
            images.append({"id": i, "file_name": f"{cam.name}.png", "width": cam.width, "height": cam.height})
            if len(xs):
                x0, y0, x1, y1 = int(xs.min()), int(ys.min()), int(xs.max()) + 1, int(ys.max()) + 1
                anns.append({"id": len(anns), "image_id": i, "category_id": 0, "bbox": [x0, y0, x1 - x0, y1 - y0],
                             "score": 1.0})
                anns.append({"id": len(anns), "image_id": i, "category_id": 1,
                             "bbox": [x0, y0, x1 - x0, (y1 - y0) // 2], "score": 0.5})
        scenes.mkdir(parents=True, exist_ok=True)
        dets.write_text(json.dumps({"images": images, "annotations": anns,
                                    "categories": [{"id": 0, "name": "donut"}, {"id": 1, "name": "icing"}]}))
    cfg = RunConfig(labels=("donut", "icing"), masks=MaskConfig(source="classical"),
                    detector=DetectorConfig(detections=str(dets)), generated_views=gen, seed=0)
    res = Pipeline(open_scene(SceneConfig(str(donut))), cfg, dest / "donut", progress=False).run()
    return {q: int(r.selected.sum()) for q, r in res.results.items()}


def _same(a: Path, b: Path, roots: tuple[str, str]) -> bool:
    """Equal bytes, or equal arrays (``.npz``), once each OUT folder's own path is read as
    ``<OUT>`` (a run records where its masks were)."""
    if a.suffix == ".npz":
        try:
            za, zb = np.load(a), np.load(b)
            return sorted(za.files) == sorted(zb.files) and all(
                _same_array(za[k], zb[k], roots) for k in za.files)
        except (OSError, ValueError, zipfile.BadZipFile):
            pass
    return (a.read_bytes().replace(roots[0].encode(), b"<OUT>")
            == b.read_bytes().replace(roots[1].encode(), b"<OUT>"))


def _same_array(x: np.ndarray, y: np.ndarray, roots: tuple[str, str]) -> bool:
    if x.dtype.kind == "U" and y.dtype.kind == "U" and x.shape == y.shape == ():
        return str(x).replace(roots[0], "<OUT>") == str(y).replace(roots[1], "<OUT>")
    return x.dtype == y.dtype and np.array_equal(x, y, equal_nan=x.dtype.kind == "f")


def compare(a: Path, b: Path) -> dict:
    fa = {p.relative_to(a) for p in a.rglob("*") if p.is_file() and p.name not in SKIP}
    fb = {p.relative_to(b) for p in b.rglob("*") if p.is_file() and p.name not in SKIP}
    roots = (str(a.resolve()), str(b.resolve()))
    differ = sorted(str(p) for p in fa & fb if not _same(a / p, b / p, roots))
    return {"a": str(a), "b": str(b), "files": len(fa | fb), "only_in_a": sorted(map(str, fa - fb)),
            "only_in_b": sorted(map(str, fb - fa)), "differ": differ,
            "same": not differ and fa == fb}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    m = sub.add_parser("make")
    m.add_argument("dest")
    m.add_argument("--only", default="cluttered,donut")
    c = sub.add_parser("compare")
    c.add_argument("a")
    c.add_argument("b")
    args = ap.parse_args()
    if args.cmd == "compare":
        emit(compare(Path(args.a), Path(args.b)))
        return
    import gaussdet

    dest = Path(args.dest)
    scenes = dest.parent / "same_runs_scenes"
    made = {"machine": machine(), "code": str(Path(gaussdet.__file__).parent)}
    for name in args.only.split(","):
        made[name] = {"cluttered": make_cluttered, "donut": make_donut}[name](dest, scenes)
    emit(made)


if __name__ == "__main__":
    main()
