"""The run: the checks, then the stages in order, their content keys, and the answers.

``Pipeline(scene, config, out)`` is the one centre. Its parts live beside it, one module
each: :mod:`~gaussdet.pipeline.checks` (before any work), :mod:`~gaussdet.pipeline.views`
(the views the models see), :mod:`~gaussdet.pipeline.stages` (masks, groups, detections,
view statistics, VASD), :mod:`~gaussdet.pipeline.answers` and
:mod:`~gaussdet.pipeline.outputs`; the state they share is set up here, in ``__init__``.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from gaussdet.config import RunConfig
from gaussdet.errors import GaussDetError
from gaussdet.grouping.groups import Groups
from gaussdet.io.detections import Detections
from gaussdet.io.scene import Scene, open_scene
from gaussdet.pipeline.answers import Answers
from gaussdet.pipeline.checks import GivenDetections, check_generated, check_inputs
from gaussdet.pipeline.outputs import Outputs, Selection
from gaussdet.pipeline.stages import Stages
from gaussdet.pipeline.views import ViewsStage
from gaussdet.query.score import QueryResult
from gaussdet.render.alignment import alignment_check
from gaussdet.render.view import SceneTensors, scene_tensors
from gaussdet.sources import resolve_device, simulated_masks_key
from gaussdet.store import RunStore, cameras_key, gaussians_key
from gaussdet.utils.log import Messages
from gaussdet.vasd.stats import ViewStats
from gaussdet.vasd.vasd import VASD


@dataclass
class RunResult:
    """What :meth:`Pipeline.run` returns."""

    groups: Groups
    stats: dict[str, ViewStats]
    vasd: dict[str, VASD]  # the label space's VASD per level
    results: dict[str, QueryResult]  # per query and referring sentence
    timings: dict[str, float]


class Pipeline(ViewsStage, Stages, Answers, Outputs):
    """GaussDet on one scene.

    Args:
        scene: a :class:`Scene` (``open_scene(path)``, or built in memory from a
            :class:`GaussianModel` and cameras).
        config: the :class:`RunConfig`.
        out: the OUT folder (or a :class:`RunStore`).
        groups: instance groups given in memory (a :class:`Groups` or [N] int ids),
            instead of grouping here.
        detections / referring_detections: :class:`Detections` given in memory.
        record: write OUT/run.json (False for variants that share an OUT).
    """

    def __init__(self, scene: Scene, config: RunConfig, out, *, groups: Groups | np.ndarray | None = None,
                 detections: Detections | None = None, referring_detections: Detections | None = None,
                 progress: bool = True, log=None, record: bool = True):
        self.scene = scene
        self.config = config.with_scene(scene.source)
        self.store = out if isinstance(out, RunStore) else RunStore(out, log)
        self.progress = progress
        self.log = log  # None: the 'gaussdet' logger (gaussdet.utils.log)
        self.msg = Messages(log)
        self.device = resolve_device(self.config.device)
        self.timings: dict[str, float] = {}
        self.given = GivenDetections(self.config.detector, detections, referring_detections, self.msg)
        self._groups = _as_groups(groups, len(scene.gaussians)) if groups is not None else None
        # Each stage's result once made or read, for the pipeline's life.
        self._tensors: SceneTensors | None = None
        self._keys: dict[str, str] = {}
        self._model_scene: tuple[Scene, Scene, Scene] | None = None  # any model's, the masks', the detector's views
        self._view_stats: dict[str, ViewStats] | None = None
        self._repaired_stats: dict[str, ViewStats] | None = None
        self._label_vasd: dict[str, VASD] | None = None
        self._sentence_vasd: dict[str, dict[str, VASD]] = {}
        self._label_votes: dict[str, np.ndarray] = {}  # level -> [N, L] label-map votes per Gaussian
        self._centres: dict[tuple, np.ndarray] = {}  # (level, label column) -> [G, 3]
        self._output_visibility: dict[tuple, dict[str, np.ndarray]] = {}  # camera -> level -> [G]
        self._refiner = None  # the box-to-mask refiner, built when first asked for
        self._refined: dict[str, Detections] = {}  # detections digest -> with refined masks
        self._detector = check_inputs(self.config, scene, self.given, self._groups is not None)
        self.scene = self._with_views(scene)
        if not scene.cameras:
            check_generated(self.config, self.scene, self.given)
        if record:
            if not self.store.has_config():  # once per OUT: warn about misaligned cameras
                for w in alignment_check(self.scene)["warnings"]:
                    self.msg.warning(w)
            dropped = self.given.dropped_on_load()
            self.store.save_config(self.config, {"boxes dropped on load": dropped} if dropped else None)

    @classmethod
    def open(cls, out, scene: Scene | None = None, query_overrides: dict | None = None, device: str | None = None,
             **kw) -> "Pipeline":
        """The pipeline of a processed OUT folder, its scene opened again from run.json
        (or given), for answering queries. ``query_overrides``: QueryConfig fields;
        ``device``: where to compute now (default: the run's)."""
        store = out if isinstance(out, RunStore) else RunStore(out, kw.get("log"))
        cfg = store.load_config()
        if device is not None:
            cfg = replace(cfg, device=device)
        if query_overrides:
            cfg = replace(cfg, query=replace(cfg.query, **query_overrides))
        if scene is None:
            if cfg.scene is None:
                raise GaussDetError("this run's scene was given in memory: pass it (Pipeline.open(out, scene=...))",
                                    store.out)
            scene = open_scene(cfg.scene)
        return cls(scene, cfg, store, record=False, **kw)

    @property
    def out(self) -> Path:
        return self.store.out

    @property
    def scene_tensors(self) -> SceneTensors:
        """The scene's activated parameters as tensors (converted once)."""
        if self._tensors is None:
            self._tensors = scene_tensors(self.scene.gaussians, device=self.device)
        return self._tensors

    def _time(self, name: str, t0: float) -> None:
        self.timings[name] = self.timings.get(name, 0.0) + time.perf_counter() - t0

    def _timed(self, name: str, fn):
        """``fn`` with its seconds added to ``timings[name]``."""

        def timed(*args, **kw):
            t = time.perf_counter()
            try:
                return fn(*args, **kw)
            finally:
                self._time(name, t)

        return timed

    def inputs(self) -> set[Path]:
        """The files and folders this run reads (resolved): what an output must not replace."""
        sc, c = self.scene, self.config
        paths = [sc.ply_path, sc.meta.get("camera_source"), c.detector.detections, c.detector.referring_detections,
                 c.grouping.given, c.masks.path, c.masks.checkpoint, sc.images_dir]
        if sc.source is not None:
            paths += [sc.source.path, sc.source.cameras]
        return {Path(p).resolve() for p in paths if p}

    def check_not_an_input(self, path) -> None:
        """Refuse to write ``path`` when it is an input of this run, or a file that exists
        inside an input folder (the images, the masks, the scene folder)."""
        p = Path(path).resolve()
        for q in self.inputs():
            if p == q or (p.exists() and q.is_dir() and q in p.parents):
                raise GaussDetError("refusing to write over an input of this run (give another output file)", path)

    # -- content keys -----------------------------------------------------------------------
    def _key(self, part: str) -> str:
        """Content fingerprints of the inputs, computed once per pipeline."""
        if part not in self._keys:
            sc, fp = self.scene, self.store.fingerprints
            which, _, what = part.rpartition("_")
            if which in ("mask", "detect"):  # what a model stage reads: that model's views
                sc = self.mask_scene if which == "mask" else self.detect_scene
            if part == "gaussians":
                v = gaussians_key(sc, fp)
            elif what == "cameras":
                v = cameras_key(sc.cameras)
            elif what == "images":
                v = fp.files(sc.image_path(c) for c in sc.cameras)
            elif part == "gt":
                v = fp.folder(Path(sc.root) / "gt") if sc.root is not None else "none"
            elif part == "gt_masks":  # what the simulated masks read of it: not the detectors' noise
                v = simulated_masks_key(Path(sc.root), fp) if sc.root is not None else "none"
            else:
                raise KeyError(part)
            self._keys[part] = v
        return self._keys[part]

    # -- the run ----------------------------------------------------------------------------
    def query(self, text: str) -> Selection:
        """The Gaussians ``text`` selects (see :class:`Selection`)."""
        r = self.answer(text)
        return Selection(r.query, r.selected, r.scores, r.group_scores, self, reason=r.reason)

    def answer_queries(self, save_vasd: bool = True) -> dict[str, QueryResult]:
        """Every query and referring sentence of the config."""
        c = self.config
        stats = self.vasd_stats()
        self.neighbor_index()
        det = self.detections("labels", c.labels)
        vasds = self.vasd(stats, det)
        if save_vasd:
            self.save_label_vasd(stats, det, vasds)
        self._label_vasd = vasds
        t = time.perf_counter()
        results = {q: self.label_answer(q, det, vasds) for q in c.query_texts}
        if c.referring:
            rdet = self.detections("referring", c.referring)
            for s in c.referring:
                results[s] = self.score(s, self.vasd(stats, rdet.subset([s])), 1,
                                        prior=self.referring_prior(s))
        self._time("queries", t)
        self.store.fingerprints.flush()  # digests computed this run, also when every stage was reused
        return results

    def run(self, write_outputs: bool = True) -> RunResult:
        """All stages, then scores, segments and masks under OUT."""
        self.msg.info(self.plan())
        results = self.answer_queries()
        if write_outputs:
            self.write_outputs(results)
        return RunResult(self.groups(), self.vasd_stats(), self._label_vasd, results, self.timings)


def _as_groups(groups, n: int) -> Groups:
    if isinstance(groups, Groups):
        g = groups
    else:
        ids = np.asarray(groups)
        if ids.ndim != 1 or not np.issubdtype(ids.dtype, np.integer):
            raise GaussDetError(f"group ids must be a 1-D integer array, got {ids.dtype} {ids.shape}")
        g = Groups({"0": ids.astype(np.int32)}, meta={"method": "given in memory"})
    if g.num_gaussians != n:
        raise GaussDetError(f"groups cover {g.num_gaussians} Gaussians but the scene has {n}")
    return g
