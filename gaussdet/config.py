"""One typed, validated configuration for a run, composed of each stage's own config.

``RunConfig`` holds what a run is asked (labels, queries, referring expressions, views)
and how every stage is done:

* ``scene``: :class:`~gaussdet.io.scene.SceneConfig` (where the scene is and its loader
  options; filled in by the pipeline from the scene it is given),
* ``masks``: :class:`MaskConfig` (2D instance masks: given, or made by SAM, the classical
  segmenter or the synthetic simulation),
* ``grouping``: :class:`~gaussdet.grouping.build.GroupingConfig` (method, k, instance
  features, HDBSCAN parameters, or a given grouping),
* ``detector``: :class:`DetectorConfig` (backend and its options, or given detection
  files),
* ``vasd``: :class:`~gaussdet.vasd.stats.VASDConfig` (view filtering, top-K ensemble, SBR),
* ``query``: :class:`~gaussdet.query.score.QueryConfig` (thresholds, normalisation, filter),
* ``label_assignment``: ``"vasd"`` (the paper), ``"bbox"`` (the GaussDet + bbox baseline: the
  rendered mask's box matched at IoU > 0.5), ``"bbox-overlap"`` (matched at any overlap) or
  ``"bbox-footprint"`` (the valid Gaussians' extent, any overlap): :mod:`gaussdet.vasd.bbox`;
* ``device``: where rendering, the isolated-groups pass and VASD's view statistics run
  (``auto``: CUDA when present). Instance-feature training and clustering stay on the CPU.

Every config checks its values when built and says what is wrong in a
:class:`~gaussdet.errors.ConfigError`. ``to_dict``/``from_dict`` round-trip exactly
(this is ``OUT/run.json``); the API key is never written.
"""

from __future__ import annotations

import dataclasses
import json
import os
import typing
from dataclasses import dataclass, field, fields, replace
from pathlib import Path

from gaussdet.detect.registry import ENDPOINT_DETECTORS, REFINERS, check_detector_name
from gaussdet.errors import ConfigError, GaussDetError
from gaussdet.grouping.build import GroupingConfig
from gaussdet.io.scene import SceneConfig
from gaussdet.io.splats import WRITE_FORMATS
from gaussdet.query.score import QueryConfig
from gaussdet.utils.atomic import write_json
from gaussdet.utils.params import Integer, Real, validate
from gaussdet.vasd.repair import RepairConfig
from gaussdet.vasd.stats import VASDConfig
from gaussdet.views.generate import GenerateConfig

MASK_SOURCES = ("sam", "sam2", "classical", "simulated")
LABEL_ASSIGNMENTS = ("vasd", "bbox", "bbox-overlap", "bbox-footprint")
PRESETS = ("default", "paper")
API_KEY_ENV = "GAUSSDET_API_KEY"
REPORT_KEY = "input_report"  # what the run found in its inputs (run.json only; not configuration)


@dataclass(frozen=True)
class MaskConfig:
    """2D instance masks: ``path`` (a folder of LangSplat ``<view>_s.npy``) or a ``source``
    to make them (``sam`` with ``checkpoint``/``model_type``/``device``, ``sam2`` with
    ``checkpoint`` a transformers model folder or hub name, ``classical``,
    or ``simulated`` from a synthetic scene's ground truth, a measuring instrument)."""

    path: str | None = None
    source: str | None = None
    checkpoint: str | None = None
    model_type: str = "vit_h"
    device: str | None = None

    def __post_init__(self):
        if self.source is not None and self.source not in MASK_SOURCES:
            raise ConfigError(f"unknown mask source '{self.source}' (sam, sam2, classical or simulated)")


@dataclass(frozen=True)
class DetectorConfig:
    """The 2D detector (``name``, see ``gaussdet.detect.registry``) and its options, or
    detection files made elsewhere (``detections`` for the labels,
    ``referring_detections`` for the sentences; COCO-style).

    Options left None take the backend's default. ``timeout``/``retries`` bound every
    request to an endpoint; ``batch_size`` images go to the detector at once.
    ``api_key`` is not saved in run.json; it may also come from $GAUSSDET_API_KEY.
    """

    name: str | None = None
    model: str | None = None
    endpoint: str | None = None
    api_key: str | None = field(default=None, repr=False)
    threshold: float | None = None
    text_threshold: float | None = None
    nms_iou: float | None = None
    device: str | None = None
    concurrency: int | None = None
    max_new_tokens: int | None = None
    timeout: float = 60.0
    retries: int = 2
    batch_size: int | None = None
    detections: str | None = None
    referring_detections: str | None = None
    refine_masks: str = "off"  # boxes without masks made masks by a promptable segmenter (gaussdet.detect.refine)
    refine_model: str | None = None  # its model folder or hub name (None: the refiner's default)

    _constraints = {"timeout": Real(0, closed="neither", unit="seconds"), "retries": Integer(0),
                    "concurrency": Integer(1, none="None (the backend's)"),
                    "batch_size": Integer(1, none="None (the backend's)"),
                    "max_new_tokens": Integer(1, none="None (the backend's)")}

    def __post_init__(self):
        if self.name is not None:
            check_detector_name(self.name)
        validate(self, self._constraints)
        if self.refine_masks not in REFINERS:
            raise ConfigError(f"refine_masks must be one of {', '.join(REFINERS)}, got '{self.refine_masks}'")

    def options(self) -> dict:
        """Keyword options for ``make_detector`` (the backend's defaults where None)."""
        keys = ("model", "endpoint", "threshold", "text_threshold", "nms_iou", "device", "concurrency",
                "max_new_tokens")
        opts = {k: getattr(self, k) for k in keys if getattr(self, k) is not None}
        if self.name in ENDPOINT_DETECTORS:
            opts.update(timeout=self.timeout, retries=self.retries)
            key = self.api_key or os.environ.get(API_KEY_ENV)
            if key:
                opts["api_key"] = key
        return opts


@dataclass(frozen=True)
class RunConfig:
    """Everything a run is asked and how (see the module docstring)."""

    labels: tuple[str, ...] = ()
    queries: tuple[str, ...] | None = None  # default: every label
    referring: tuple[str, ...] = ()
    views: tuple[str, ...] | None = None  # views for the mask PNGs (default: all)
    scene: SceneConfig | None = None
    masks: MaskConfig = field(default_factory=MaskConfig)
    grouping: GroupingConfig = field(default_factory=GroupingConfig)
    detector: DetectorConfig = field(default_factory=DetectorConfig)
    vasd: VASDConfig = field(default_factory=VASDConfig)
    query: QueryConfig = field(default_factory=QueryConfig)
    label_assignment: str = "vasd"
    seed: int = 0
    device: str = "auto"  # where rendering, the isolated pass and VASD run: auto | cpu | cuda[:N]
    preset: str = "default"  # "paper": built by paper() (recorded in run.json; the sub-configs say what ran)
    model_views: int | None = None  # views SAM and the detector see (None: all; gaussdet.views chooses)
    mask_views: int | None = None  # views the mask source sees (None: model_views)
    detect_views: int | None = None  # views the detector sees (None: model_views)
    generated_views: GenerateConfig = field(default_factory=GenerateConfig)  # a scene without cameras (OUT/views/)
    segment_format: str = "ply"  # OUT/segments/: ply | compressed-ply | spz | sog (an output choice: no stage depends on it)

    def __post_init__(self):
        if not isinstance(self.device, str) or not (self.device in ("auto", "cpu") or self.device.startswith("cuda")):
            raise ConfigError(f"device must be auto, cpu or cuda[:N], got '{self.device}'")
        for name in ("labels", "queries", "referring", "views"):
            v = getattr(self, name)
            if v is None:
                continue
            if isinstance(v, str) or not all(isinstance(x, str) for x in v):
                raise ConfigError(f"{name} must be a list of texts, got {v!r}")
            v = tuple(x.strip() for x in v)
            if any(not x for x in v):
                raise ConfigError(f"{name} has an empty entry")
            if len(set(v)) != len(v):
                dup = next(x for x in v if v.count(x) > 1)
                raise ConfigError(f"{name} has '{dup}' twice")
            object.__setattr__(self, name, v)
        if not self.labels:
            raise ConfigError('the label space is empty (give --labels "a;b;c")')
        unknown = [q for q in self.query_texts if q not in self.labels]
        if unknown:
            raise ConfigError(f"query '{unknown[0]}' is not in the label space (--labels); "
                              f"use 'gaussdet query' for new prompts")
        if self.preset not in PRESETS:
            raise ConfigError(f"preset must be {' or '.join(PRESETS)}, got '{self.preset}'")
        validate(self, {k: Integer(1, none="all") for k in ("model_views", "mask_views", "detect_views")})
        if self.segment_format not in WRITE_FORMATS:
            raise ConfigError(f"segment_format must be one of {', '.join(WRITE_FORMATS)}, got '{self.segment_format}'")
        if self.label_assignment not in LABEL_ASSIGNMENTS:
            raise ConfigError(f"label_assignment must be one of {', '.join(LABEL_ASSIGNMENTS)}, "
                              f"got '{self.label_assignment}'")
        if self.detector.refine_masks != "off" and not self.vasd.masks:
            raise ConfigError("--refine-masks makes masks for the label maps: add --label-maps masks")

    @property
    def mask_budget(self) -> int | None:
        """How many views the mask source sees (None: every camera)."""
        return self.model_views if self.mask_views is None else self.mask_views

    @property
    def detect_budget(self) -> int | None:
        """How many views the detector sees (None: every camera)."""
        return self.model_views if self.detect_views is None else self.detect_views

    @property
    def budgeted(self) -> bool:
        """Whether a budget limits the views some model sees."""
        return self.mask_budget is not None or self.detect_budget is not None

    @property
    def query_texts(self) -> tuple[str, ...]:
        """The in-vocabulary queries answered by a run (every label by default)."""
        return self.labels if self.queries is None else self.queries

    def paper(self) -> "RunConfig":
        """Every choice of the paper: each Gaussian in its nearest cluster centre (LaGa),
        isolated-groups significance, its K ensemble and thresholds, groups as clustered,
        referring expressions answered alone, one 3D answer per text. Everything else
        (inputs, labels, detector) kept."""
        grouping = replace(self.grouping, cluster=self.grouping.cluster.paper())
        return replace(self, grouping=grouping, vasd=self.vasd.paper(), query=self.query.paper(), preset="paper")

    def chosen(self, paper: bool = False, *, vote_candidates: int | None = None, occlusion_aware: bool | None = None,
               repair: bool | None = None, repair_coherence: float | None = None, repair_misread: float | None = None,
               referring_prior: str | None = None,
               view_neighbors: int | None = None, view_transfer: bool | None = None,
               label_maps: str | None = None, presence_threshold: float | None = None,
               count_objects: bool | None = None, label_nms: float | None = None) -> "RunConfig":
        """This config under the paper's preset when ``paper`` (:meth:`paper`), then each
        explicit choice that is not None over it: an explicit choice beats the preset.
        The bbox baseline assigns whole groups, so it never repairs them. label_nms: an IoU,
        0 for off."""
        cfg = self.paper() if paper else self
        v, q, g = cfg.vasd, cfg.query, cfg.grouping
        if vote_candidates is not None:
            g = replace(g, cluster=replace(g.cluster, vote_candidates=vote_candidates))
        if occlusion_aware is not None:
            v = replace(v, occlusion_aware=occlusion_aware)
        if repair is not None:
            v = replace(v, repair=RepairConfig() if repair else None)
        if repair_coherence is not None and v.repair is not None:
            v = replace(v, repair=replace(v.repair, min_coherence=repair_coherence))
        if repair_misread is not None and v.repair is not None:
            v = replace(v, repair=replace(v.repair, max_misread=repair_misread))
        if cfg.label_assignment.startswith("bbox"):
            v = replace(v, repair=None)
        if label_maps is not None:
            v = replace(v, label_maps=label_maps)
        if label_nms is not None:
            v = replace(v, label_nms=label_nms or None)
        if referring_prior is not None:
            q = replace(q, referring_prior=referring_prior)
        if view_neighbors is not None:
            q = replace(q, view_neighbors=view_neighbors)
        if view_transfer is not None:
            q = replace(q, view_transfer=view_transfer)
        if presence_threshold is not None:
            q = replace(q, presence_threshold=presence_threshold)
        if count_objects is not None:
            q = replace(q, count_objects=count_objects)
        return replace(cfg, grouping=g, vasd=v, query=q)

    def with_scene(self, scene: SceneConfig | None) -> "RunConfig":
        return self if scene is None or scene == self.scene else replace(self, scene=scene)

    # -- run.json ----------------------------------------------------------------------
    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["detector"]["api_key"] = None  # a secret: never written
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "RunConfig":
        return _build(cls, d, "config")

    def save(self, path: str | os.PathLike, report: dict | None = None) -> None:
        """Write run.json; ``report`` (e.g. boxes dropped on load) is kept beside the config."""
        write_json(path, {**self.to_dict(), **({REPORT_KEY: report} if report else {})})

    @classmethod
    def load(cls, path: str | os.PathLike) -> "RunConfig":
        path = Path(path)
        try:
            d = json.loads(path.read_text())
        except (OSError, ValueError) as e:
            raise GaussDetError(f"not a GaussDet run configuration ({type(e).__name__})", path) from None
        if isinstance(d, dict):
            d = {k: v for k, v in d.items() if k != REPORT_KEY}
            rep = d.get("vasd", {}).get("repair") if isinstance(d.get("vasd"), dict) else None
            if isinstance(rep, dict):  # written before repair's guards: keep what it ran (no guard)
                d["vasd"]["repair"] = {"min_share": 0.0, "min_coherence": 0.0, "max_cross": 1.0, "max_misread": 1.0,
                                         **rep}
            if isinstance(d.get("vasd"), dict):  # written before label maps painted masks: keep what it ran
                d["vasd"] = {"label_maps": "boxes", **d["vasd"]}
            grp = d.get("grouping")
            if isinstance(grp, dict) and isinstance(grp.get("cluster"), dict):
                # written before the masks chose between centres: keep what it ran (the nearest)
                grp["cluster"] = {"vote_candidates": 1, **grp["cluster"]}
            if isinstance(grp, dict):  # written before grouping rendered the views a budget left out
                d["grouping"] = {"feature_views": "model", **grp}
            if isinstance(d.get("query"), dict):
                # written before view-dependent votes were carried by rank, or before a sentence
                # kept as many objects as it names: keep what it ran
                d["query"] = {"view_transfer": False, "count_objects": False, **d["query"]}
            if "preset" not in d:  # written before the defaults went beyond the paper: keep what it ran
                if isinstance(d.get("vasd"), dict):
                    d["vasd"] = {"repair": None, **d["vasd"]}
                if isinstance(d.get("query"), dict):
                    d["query"] = {"referring_prior": "off", "view_neighbors": 0, **d["query"]}
        try:
            return cls.from_dict(d)
        except ConfigError as e:
            raise GaussDetError(f"not a valid run configuration ({e})", path) from None


def _build(cls, d, where: str):
    """``cls(**d)`` with nested dataclasses built from dicts and lists made tuples."""
    if not isinstance(d, dict):
        raise ConfigError(f"{where} must be an object, got {type(d).__name__}")
    names = {f.name for f in fields(cls)}
    unknown = sorted(set(d) - names)
    if unknown:
        raise ConfigError(f"unknown option '{where}.{unknown[0]}'")
    hints = typing.get_type_hints(cls)
    kw = {}
    for k, v in d.items():
        sub = _dataclass_in(hints[k])
        if sub is not None and isinstance(v, dict):
            v = _build(sub, v, f"{where}.{k}")
        else:
            v = _tuples(v)
        kw[k] = v
    try:
        return cls(**kw)
    except TypeError as e:
        raise ConfigError(f"{where}: {e}") from None


def _dataclass_in(t):
    if dataclasses.is_dataclass(t):
        return t
    for a in typing.get_args(t):
        if dataclasses.is_dataclass(a):
            return a
    return None


def _tuples(v):
    return tuple(_tuples(x) for x in v) if isinstance(v, list) else v
