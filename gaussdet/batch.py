"""Many scenes: one ``gaussdet run`` per manifest entry, here or as Ray tasks.

A manifest is a JSON list of scenes, or ``{"defaults": {...}, "scenes": [...]}``. Each
scene is an object with ``name``, ``scene`` and any ``gaussdet run`` long option as a key
(hyphens as underscores), plus optional ground truth for the summary: ``lerf_labels``,
``ref_annotations``, ``scannet_gt`` (with ``scannet_classes``, default ``"19"``). Relative
paths are read from the manifest's folder.

Every scene runs through the same :class:`~gaussdet.pipeline.Pipeline` call as ``gaussdet
run`` into ``ROOT/<name>``, so its artifacts are those of running it alone (the run store
resumes a scene that was interrupted). A finished scene leaves
``ROOT/<name>/.gaussdet/batch.json``; a rerun with the same configuration skips it. A
scene that fails is retried and reported, and never stops the others. Ray is optional
(``gaussdet[ray]``) and imported only when asked for.
"""

from __future__ import annotations

import json
import os
import re
import time
import traceback
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from tqdm import tqdm

from gaussdet.config import RunConfig
from gaussdet.errors import GaussDetError
from gaussdet.eval import evaluate_lerf_ovs, evaluate_ref_lerf, evaluate_scannet
from gaussdet.io.scene import open_scene
from gaussdet.pipeline import Pipeline
from gaussdet.pipeline.checks import check_sources
from gaussdet.store import digest
from gaussdet.utils.atomic import save_npy, write_json, write_text
from gaussdet.utils.log import Messages
from gaussdet.utils.threads import set_threads

TRUTH_KEYS = ("lerf_labels", "ref_annotations", "scannet_gt", "scannet_classes")
# Options whose values are paths: read relative to the manifest's folder.
PATH_KEYS = {"scene", "images", "ply", "dataparser_transforms", "masks", "checkpoint", "groups", "detections",
             "referring_detections", "lerf_labels", "ref_annotations", "scannet_gt"}
# Options whose values may be JSON lists: joined the way the command line takes them.
LIST_SEP = {"labels": ";", "queries": ";", "referring": ";", "views": ","}
DONE = Path(".gaussdet") / "batch.json"
_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,99}$")


@dataclass(frozen=True)
class BatchScene:
    """One manifest entry: ``name`` (its folder under ROOT), ``options`` (``gaussdet run``
    long options, underscores) and ``truth`` (ground-truth paths for the summary)."""

    name: str
    options: dict
    truth: dict = field(default_factory=dict)

    def run_argv(self, out: str | os.PathLike) -> list[str]:
        """The ``gaussdet run`` command line of this scene, writing into ``out``."""
        opts = dict(self.options)
        argv = ["run", str(opts.pop("scene")), "--out", str(out)]
        for k, v in opts.items():
            flag = "--" + k.replace("_", "-")
            if v is True:
                argv.append(flag)
            elif v is False or v is None:
                continue
            else:
                argv += [flag, LIST_SEP.get(k, ";").join(map(str, v)) if isinstance(v, list) else str(v)]
        return argv


def load_manifest(path: str | os.PathLike) -> list[BatchScene]:
    """The scenes of a manifest file, defaults merged and paths resolved (one-line errors)."""
    path = Path(path)
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise GaussDetError("manifest not found", path) from None
    except (OSError, UnicodeDecodeError, ValueError) as e:
        raise GaussDetError(f"not a JSON manifest ({e})", path) from None
    defaults: dict = {}
    if isinstance(data, dict):
        unknown = set(data) - {"defaults", "scenes"}
        if unknown or not isinstance(data.get("scenes"), list) or not isinstance(data.get("defaults", {}), dict):
            raise GaussDetError('a manifest is a list of scenes or {"defaults": {...}, "scenes": [...]}', path)
        defaults, data = data.get("defaults", {}), data["scenes"]
    if not isinstance(data, list) or not data:
        raise GaussDetError("the manifest lists no scenes", path)
    if "name" in defaults or "scene" in defaults:
        raise GaussDetError("'name' and 'scene' belong to each scene, not to defaults", path)
    scenes, seen = [], set()
    for i, entry in enumerate(data):
        if not isinstance(entry, dict):
            raise GaussDetError(f"scene {i + 1} is not an object", path)
        name = entry.get("name")
        where = f"scene {i + 1}" + (f" ('{name}')" if isinstance(name, str) else "")
        if not isinstance(name, str) or not _NAME.match(name):
            raise GaussDetError(f"{where}: 'name' must be a folder name (letters, digits, . _ -)", path)
        if name in seen:
            raise GaussDetError(f"{where}: the name is used twice", path)
        seen.add(name)
        merged = {**defaults, **entry}
        if not isinstance(merged.get("scene"), str):
            raise GaussDetError(f"{where}: 'scene' (a scene folder or PLY) is missing", path)
        opts, truth = {}, {}
        for k, v in merged.items():
            if k == "name":
                continue
            if not isinstance(k, str) or not re.match(r"^[a-z][a-z0-9_]*$", k) or k == "out":
                raise GaussDetError(f"{where}: '{k}' is not an option of gaussdet run (ROOT/<name> is the output)",
                                    path)
            if isinstance(v, dict):
                raise GaussDetError(f"{where}: '{k}' must be a string, number, boolean or list", path)
            if isinstance(v, list) and not all(isinstance(x, (str, int, float)) for x in v):
                raise GaussDetError(f"{where}: '{k}' must be a list of strings", path)
            if k in PATH_KEYS and isinstance(v, str):
                v = str((path.parent / v).resolve()) if not Path(v).is_absolute() else v
            (truth if k in TRUTH_KEYS else opts)[k] = v
        scenes.append(BatchScene(name, opts, truth))
    return scenes


# -- one scene -------------------------------------------------------------------------------
def load_jobs(manifest: str | os.PathLike, root: str | os.PathLike, parser, configure) -> list[BatchJob]:
    """The jobs of a manifest: each scene's options parsed exactly as ``gaussdet run``'s.

    ``parser``: an argparse parser of ``gaussdet run``'s options whose errors raise a
    GaussDetError; ``configure(namespace)``: its RunConfig. An unknown key or a bad value
    is one line naming the manifest and the scene, before any scene runs."""
    known = {o[2:].replace("-", "_") for a in parser._actions for o in a.option_strings}
    jobs = []
    for s in load_manifest(manifest):
        bad = sorted(set(s.options) - known - {"scene"})
        if bad:
            raise GaussDetError(f"scene '{s.name}': '{bad[0]}' is not an option of gaussdet run", manifest)
        try:
            ns = parser.parse_args(s.run_argv(Path(root) / s.name)[1:])
            cfg = configure(ns)
            check_sources(cfg)
            if ns.threads is not None and ns.threads < 1:
                raise GaussDetError(f"threads must be >= 1, got {ns.threads}")
        except GaussDetError as e:
            raise GaussDetError(f"scene '{s.name}': {e}", manifest) from None
        jobs.append(BatchJob(s, cfg, ns.threads))
    return jobs


def run_scene(config: RunConfig, out: str | os.PathLike, truth: dict | None = None) -> dict:
    """Run one scene exactly as ``gaussdet run`` does and score it against ``truth``.
    Returns the summary row (status, seconds, selected Gaussians per query, metrics)
    and records it in ``OUT/.gaussdet/batch.json``."""
    out = Path(out)
    t = time.perf_counter()
    log_path = out / ".gaussdet" / "batch.log"
    log_path.parent.mkdir(parents=True, exist_ok=True)
    with open(log_path, "a", encoding="utf-8") as log:
        res = Pipeline(open_scene(config.scene), config, out, progress=False,
                       log=lambda s: print(s, file=log, flush=True)).run()
    row = {"status": "done", "seconds": round(time.perf_counter() - t, 2),
           "selected": {q: int(r.selected.sum()) for q, r in res.results.items()},
           "metrics": _evaluate(config, out, res.results, truth or {})}
    write_json(out / DONE, {"config": config_key(config, truth), **row})
    return row


def config_key(config: RunConfig, truth: dict | None) -> str:
    return digest([config.to_dict(), truth or {}])


def finished(config: RunConfig, out: Path, truth: dict | None) -> dict | None:
    """The recorded row of a scene finished with this configuration, else None."""
    try:
        rec = json.loads((Path(out) / DONE).read_text())
    except (OSError, ValueError):
        return None
    if not isinstance(rec, dict) or rec.get("config") != config_key(config, truth) or rec.get("status") != "done":
        return None
    return {k: v for k, v in rec.items() if k != "config"}


def _evaluate(config: RunConfig, out: Path, results: dict, truth: dict) -> dict:
    m = {}
    if truth.get("lerf_labels"):
        r = evaluate_lerf_ovs(out / "masks", truth["lerf_labels"])
        m["lerf_ovs_miou"] = r["miou"]
    if truth.get("ref_annotations") and config.referring:
        r = evaluate_ref_lerf(out / "masks", truth["ref_annotations"], frames=list(config.views or []) or None)
        m["ref_lerf_miou"], m["ref_lerf_miou_refersplat"] = r["miou"], r["miou_refersplat"]
    if truth.get("scannet_gt"):
        pred = point_classes([results[q].scores if q in results else None for q in config.labels],
                             [results[q].selected for q in config.labels if q in results])
        save_npy(out / "eval" / "scannet_pred.npy", pred)
        r = evaluate_scannet(out / "eval" / "scannet_pred.npy", truth["scannet_gt"],
                             str(truth.get("scannet_classes", "19")))
        m["scannet_miou"], m["scannet_macc"] = r["miou"], r["macc"]
    return m


def point_classes(scores: list, selected: list) -> np.ndarray:
    """[N] class per Gaussian for the ScanNet protocol: 1 + the label (in label order)
    with the highest score among those that select it, 0 where none does."""
    s = np.stack([np.where(sel, sc, -1.0) for sc, sel in zip(scores, selected)], 1)
    best = s.argmax(1)
    return np.where(s.max(1) >= 0, best + 1, 0).astype(np.int32)


# -- many scenes -----------------------------------------------------------------------------
@dataclass
class BatchJob:
    """A manifest scene with the configuration its options build."""

    scene: BatchScene
    config: RunConfig
    threads: int | None = None  # CPU threads (``--threads``); a Ray task's default: its CPUs


def run_batch(jobs: list[BatchJob], root: str | os.PathLike, ray_address: str | None = None, retries: int = 1,
              cpus_per_scene: float = 1.0, progress: bool = True, log=None) -> dict:
    """Run every job into ``root/<name>`` (skipping finished ones) and write the summary.

    ``ray_address``: None runs the scenes one after another here; ``"local"`` starts a
    local Ray; anything else is passed to ``ray.init(address=...)``. Each scene is one Ray
    task declaring ``num_gpus=1`` when its device is CUDA, else ``cpus_per_scene`` CPUs.
    ``retries``: further tries of a failed scene (a worker that dies is retried by Ray, a
    scene that raises by us). Returns the summary (also ``root/summary.json`` and ``.md``).
    """
    if retries < 0:
        raise GaussDetError(f"--retries must be >= 0, got {retries}")
    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    rows: dict[str, dict] = {}
    todo = []
    for j in jobs:
        rec = finished(j.config, root / j.scene.name, j.scene.truth)
        if rec is not None:
            rows[j.scene.name] = {**rec, "status": "skipped (finished)"}
        else:
            todo.append(j)
    if todo:
        Messages(log).info(f"batch: {len(todo)} of {len(jobs)} scenes to run"
            + (f" ({len(jobs) - len(todo)} finished before)" if len(todo) < len(jobs) else "")
            + (f", on Ray ({ray_address})" if ray_address else ", one after another"))
    if ray_address and todo:
        rows.update(_run_ray(todo, root, ray_address, retries, cpus_per_scene, progress))
    else:
        for j in tqdm(todo, desc="batch", unit="scene", disable=not progress):
            rows[j.scene.name] = _with_retries(j, root, retries)
    summary = {"root": str(root), "engine": f"ray ({ray_address})" if ray_address else "sequential",
               "scenes": [{"name": j.scene.name, **rows[j.scene.name]} for j in jobs]}
    summary["mean"] = _means(summary["scenes"])
    write_json(root / "summary.json", summary)
    write_text(root / "summary.md", summary_markdown(summary))
    return summary


def _with_retries(job: BatchJob, root: Path, retries: int) -> dict:
    row = {}
    for attempt in range(retries + 1):
        row = _task_body(job.config, str(root / job.scene.name), job.scene.truth, job.threads)
        if row["status"] == "done":
            break
    row["attempts"] = attempt + 1
    return row


def _task_body(config: RunConfig, out: str, truth: dict, threads: int | None = None) -> dict:
    """One try of one scene; a failure becomes the row's error (one line, the reason).
    ``threads``: CPU threads for the scene (a Ray task keeps to the CPUs it declared:
    scenes sharing a machine with more threads than cores each slow down several times)."""
    threads = set_threads(threads)
    t = time.perf_counter()
    try:
        return {**run_scene(config, out, truth), "threads": threads}
    except GaussDetError as e:
        err = str(e)
    except Exception as e:  # a bug in one scene must not hide the others: report it whole
        err = f"{type(e).__name__}: {e}"
        tb = traceback.format_exc()
        try:
            Path(out, ".gaussdet").mkdir(parents=True, exist_ok=True)
            with open(Path(out, ".gaussdet", "batch.log"), "a", encoding="utf-8") as f:
                f.write(tb)
        except OSError:
            pass
    return {"status": "failed", "seconds": round(time.perf_counter() - t, 2), "error": " ".join(err.split())}


def _run_ray(todo: list[BatchJob], root: Path, address: str, retries: int, cpus: float, progress: bool) -> dict:
    ray = import_ray()
    init_ray(ray, address)
    task = ray.remote(_task_body)
    pending = {}

    def submit(j: BatchJob, attempt: int):
        gpu = j.config.device.startswith("cuda")
        threads = j.threads or max(1, int(cpus))
        ref = task.options(num_cpus=threads if j.threads else cpus, num_gpus=1 if gpu else 0, max_retries=retries,
                           name=f"gaussdet:{j.scene.name}").remote(j.config, str(root / j.scene.name), j.scene.truth,
                                                                  threads)
        pending[ref] = (j, attempt)

    for j in todo:
        submit(j, 1)
    rows = {}
    with tqdm(total=len(todo), desc="batch (ray)", unit="scene", disable=not progress) as bar:
        while pending:
            ready, _ = ray.wait(list(pending), num_returns=1)
            j, attempt = pending.pop(ready[0])
            try:
                row = ray.get(ready[0])
            except Exception as e:  # its worker died more often than Ray retries it, or Ray failed
                row = {"status": "failed", "error": " ".join(f"{type(e).__name__}: {e}".split())[:500]}
            else:
                if row["status"] != "done" and attempt <= retries:
                    submit(j, attempt + 1)  # the scene raised: our retry (a dead worker is Ray's)
                    continue
            rows[j.scene.name] = {**row, "attempts": attempt}
            bar.update(1)
    return rows


def import_ray():
    try:
        import ray  # optional extra
    except ImportError:
        raise GaussDetError("--ray needs Ray: pip install 'gaussdet[ray]'") from None
    return ray


def init_ray(ray, address: str) -> None:
    """``local``: a Ray on this machine (its CPUs and GPUs); else join ``address``."""
    if ray.is_initialized():
        return
    try:
        if address == "local":
            ray.init(include_dashboard=False, log_to_driver=False, configure_logging=False,
                     object_store_memory=256 * 2**20)
        else:
            ray.init(address=address, log_to_driver=False, configure_logging=False)
    except (ConnectionError, RuntimeError, ValueError) as e:
        raise GaussDetError(f"--ray {address}: cannot start or join Ray ({e})") from None


def _means(rows: list[dict]) -> dict:
    """Mean of each metric over the scenes that have it (as the benchmarks report it)."""
    keys = sorted({k for r in rows for k in r.get("metrics", {})})
    out = {}
    for k in keys:
        v = [r["metrics"][k] for r in rows if k in r.get("metrics", {})]
        out[k] = {"mean": round(float(np.mean(v)), 4), "scenes": len(v)}
    return out


def summary_markdown(summary: dict) -> str:
    """The summary as a Markdown table: one row per scene, then the multi-scene means."""
    metrics = list(summary["mean"])
    head = ["scene", "status", "seconds", "selected Gaussians per query", *metrics]
    lines = [f"# Batch summary ({summary['engine']})", "", "| " + " | ".join(head) + " |",
             "|" + "---|" * len(head)]
    for r in summary["scenes"]:
        sel = ", ".join(f"{q}: {n}" for q, n in r.get("selected", {}).items()) or r.get("error", "")
        m = r.get("metrics", {})
        cells = [r["name"], r["status"], f"{r.get('seconds', 0):.1f}", sel.replace("|", "/"),
                 *[f"{m[k]:.4f}" if k in m else "" for k in metrics]]
        lines.append("| " + " | ".join(cells) + " |")
    if metrics:
        lines.append("| **mean** | | | | " + " | ".join(f"**{summary['mean'][k]['mean']:.4f}** "
                                                      f"({summary['mean'][k]['scenes']} scenes)" for k in metrics)
                     + " |")
    return "\n".join(lines) + "\n"
