"""Detections and masks of one scene spread over a Ray actor pool.

Each actor opens the scene and loads its model once (one actor per GPU, or per
``cpus`` CPU slots), then takes batches of images: the detector's ``detect_many`` for
detection, the mask source for masks. The driver writes every finished batch into the
same cache as :func:`~gaussdet.detect.detect_scene` (one JSON per (config, prompt group,
image)) and the masks are the same ``<view>_s.npy`` files, so an interrupted job resumes
and a finished image is never recomputed. Ray is optional (``gaussdet[ray]``).
"""

from __future__ import annotations

import contextlib
import dataclasses
from pathlib import Path

from tqdm import tqdm

from gaussdet.batch import import_ray, init_ray
from gaussdet.config import DetectorConfig, MaskConfig
from gaussdet.detect.cache import assemble, plan, prompt_groups, save_entry
from gaussdet.errors import GaussDetError
from gaussdet.io.detections import Detections
from gaussdet.io.scene import Scene, SceneConfig, open_scene
from gaussdet.masks.classical import classical_masks
from gaussdet.masks.langsplat import write_mask_files
from gaussdet.masks.sam import sam_segmenter
from gaussdet.masks.sam2 import sam2_segmenter
from gaussdet.sources import build_detector, check_mask_source
from gaussdet.utils.threads import set_threads


class DetectWorker:
    """One model, loaded once, answering batches of images of one scene."""

    def __init__(self, scene: SceneConfig, detector: DetectorConfig, seed: int, threads: int | None):
        set_threads(threads)
        self.error = None
        try:  # a model that cannot load is reported by describe(), in one line
            self.scene = open_scene(scene)
            self.detector = build_detector(detector, self.scene, seed)
        except GaussDetError as e:
            self.error = str(e)

    def describe(self, prompts: list[str]) -> dict:
        if self.error:
            return {"error": self.error}
        d = self.detector
        try:
            d.check_prompts(prompts)
        except GaussDetError as e:
            return {"error": str(e)}
        groups = prompt_groups(d, prompts)
        return {"groups": groups, "keys": [d.cache_key("\x1f".join(g)) for g in groups],
                "info": {"detector": d.name, "config": d.config, "simulated": d.simulated},
                "batch_size": int(getattr(d, "batch_size", 1) or 1)}

    def detect(self, gi: int, names: list[str], prompts: list[str]):
        items = [(self.scene.load_image(self.scene.camera(n)), n) for n in names]
        return gi, names, self.detector.detect_many(items, prompts)


class MaskWorker:
    """One mask model (SAM, SAM 2, or the classical segmenter), loaded once, writing ``_s.npy``."""

    def __init__(self, scene: SceneConfig, masks: MaskConfig, seed: int, threads: int | None):
        set_threads(threads)
        self.error = None
        try:
            self.scene = open_scene(scene)
            check_mask_source(self.scene, masks, images=False)  # the driver checked the images; the weights load here
            if masks.source == "sam":
                self.segment_image = sam_segmenter(masks.checkpoint, masks.model_type, masks.device)
            elif masks.source == "sam2":
                self.segment_image = sam2_segmenter(masks.checkpoint, masks.device)
            else:
                self.segment_image = lambda img: (classical_masks(img), img.shape[:2])
        except GaussDetError as e:
            self.error = str(e)

    def ready(self) -> str | None:
        return self.error

    def segment(self, names: list[str], out_dir: str) -> list[str]:
        sub = dataclasses.replace(self.scene, cameras=[self.scene.camera(n) for n in names])
        write_mask_files(sub, out_dir, self.segment_image, "masks", progress=False)
        return names


def _resources(device: str | None, cpus: float) -> dict:
    gpu = bool(device) and str(device).startswith("cuda")
    return {"num_gpus": 1, "num_cpus": 0} if gpu else {"num_cpus": cpus}


def _check_workers(workers: int, cpus: float) -> None:
    if workers < 1:
        raise GaussDetError(f"--workers must be >= 1, got {workers}")
    if cpus <= 0:
        raise GaussDetError(f"--cpus-per-worker must be > 0, got {cpus}")


def _pool(ray, cls, workers: int, device: str | None, cpus: float, *args):
    actor = ray.remote(cls).options(**_resources(device, cpus), max_restarts=2, max_task_retries=2)
    return [actor.remote(*args, max(1, int(cpus))) for _ in range(workers)]


def _worker_failed(e: Exception, then: str = "") -> GaussDetError:
    """Ray's errors (RayActorError, RayTaskError, ...) as one line: their text ends with the cause."""
    last = [ln for ln in str(e).splitlines() if ln.strip()]
    return GaussDetError(f"a Ray worker failed ({type(e).__name__}: {last[-1] if last else e}){then}")


@contextlib.contextmanager
def _resumable():
    """A worker lost for good mid-job: one line; what finished is kept for the rerun."""
    try:
        yield
    except GaussDetError:
        raise
    except Exception as e:
        raise _worker_failed(e, "; finished images are kept, run again to resume") from None


def _get(ray, refs):
    """ray.get, with a worker that died on the way as one line."""
    try:
        return ray.get(refs)
    except Exception as e:
        raise _worker_failed(e) from None


def detect_scene_ray(scene: Scene, detector: DetectorConfig, prompts: list[str], cache_dir: str | Path,
                     address: str, workers: int = 2, cpus: float = 1.0, seed: int = 0,
                     batch_size: int | None = None, progress: bool = True) -> Detections:
    """:func:`~gaussdet.detect.detect_scene` on a Ray actor pool of ``workers`` models.

    ``scene`` must have been opened from files (``scene.source``): every actor opens it
    again, on its own node. Returns the same :class:`Detections`, through the same cache.
    """
    if scene.source is None:
        raise GaussDetError("--ray needs a scene opened from files (each worker reads it)")
    _check_workers(workers, cpus)
    ray = import_ray()
    init_ray(ray, address)
    from ray.util import ActorPool  # optional extra

    cache_dir = Path(cache_dir)
    actors = _pool(ray, DetectWorker, workers, detector.device, cpus, scene.source, detector, seed)
    descs = _get(ray, [a.describe.remote(list(prompts)) for a in actors])
    bad = [d["error"] for d in descs if "error" in d]
    if bad:
        raise GaussDetError(f"a Ray worker could not start the detector: {bad[0]}")
    desc = descs[0]
    groups, keys = desc["groups"], desc["keys"]
    results, misses = plan(scene.cameras, groups, keys, cache_dir)
    batch = max(1, int(batch_size or desc["batch_size"]))
    paths = {(gi, cam.name): p for gi, cam, p in misses}
    chunks = []
    for gi in range(len(groups)):
        names = [cam.name for g, cam, _ in misses if g == gi]
        chunks += [(gi, names[s : s + batch]) for s in range(0, len(names), batch)]
    total = len(scene.cameras) * len(groups)
    with tqdm(total=total, initial=total - len(misses), desc=f"detect ({detector.name}, {workers} Ray workers)",
              unit="img x prompt", disable=not progress) as bar:
        pool = ActorPool(actors)
        with _resumable():
            for gi, names, rs in pool.map_unordered(lambda a, c: a.detect.remote(c[0], c[1], groups[c[0]]), chunks):
                for n, r in zip(names, rs):
                    save_entry(paths[gi, n], r)  # saved as it arrives: an interrupted job resumes here
                    results[gi, n] = r
                bar.update(len(names))
    return assemble(scene.cameras, list(prompts), groups, results, desc["info"])


def write_masks_ray(scene: Scene, masks: MaskConfig, out_dir: str | Path, address: str, workers: int = 2,
                    cpus: float = 1.0, seed: int = 0, batch: int = 4, progress: bool = True) -> Path:
    """``<view>_s.npy`` of every view missing one, in batches of ``batch`` views spread
    over ``workers`` Ray actors (``sam`` or ``classical``)."""
    if masks.source not in ("sam", "sam2", "classical"):
        raise GaussDetError(f"--ray spreads the sam, sam2 and classical mask sources, not '{masks.source}'")
    if scene.source is None:
        raise GaussDetError("--ray needs a scene opened from files (each worker reads it)")
    _check_workers(workers, cpus)
    out_dir = Path(out_dir)
    todo = [c.name for c in scene.cameras if not (out_dir / f"{c.name}_s.npy").is_file()]
    ray = import_ray()
    init_ray(ray, address)
    from ray.util import ActorPool  # optional extra

    actors = _pool(ray, MaskWorker, workers, masks.device, cpus, scene.source, masks, seed)
    bad = [e for e in _get(ray, [a.ready.remote() for a in actors]) if e]
    if bad:
        raise GaussDetError(f"a Ray worker could not start the mask source: {bad[0]}")
    chunks = [todo[s : s + batch] for s in range(0, len(todo), batch)]
    with tqdm(total=len(scene.cameras), initial=len(scene.cameras) - len(todo),
              desc=f"masks ({masks.source}, {workers} Ray workers)", unit="image", disable=not progress) as bar:
        with _resumable():
            for names in ActorPool(actors).map_unordered(lambda a, c: a.segment.remote(c, str(out_dir.resolve())),
                                                         chunks):
                bar.update(len(names))
    return out_dir
