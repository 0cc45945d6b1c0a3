"""The run store: one object owns the OUT folder, its layout, its stage keys, and a typed
save/load pair for every artifact.

Layout (a contract)::

    OUT/run.json                      the run's configuration (RunConfig.to_dict)
    OUT/queries.json                  text -> file stem of every query answered here
    OUT/views.json                    the model views: candidates, chosen views, coverage
                                      (with RunConfig.model_views; gaussdet.views)
    OUT/views/                        views made here (gaussdet.views.generate): for a scene
                                      without cameras, cameras.json + images/ + views.json;
                                      for cameras without images, images/
    OUT/instance_masks/<view>_s.npy   2D masks (when made here)
    OUT/grouping/groups.npz           instance groups (grouping_kmeans/ for k-means;
                                      groups_nearest.npz: LaGa's nearest-centre rule, --paper)
    OUT/grouping/features.npz         trained instance features (a resumable checkpoint)
    OUT/detections/labels.json        COCO detections of the label space
    OUT/detections/referring.json     COCO detections of the referring sentences
    OUT/detections/ondemand/<key>.json  detections of prompts asked after the run
    OUT/detections/cache/             per-image detector cache (views-<key>/ for OUT/views/)
    OUT/vasd/views[_tag]_<level>.npz  per-view validity / significance / visibility
    OUT/vasd/labels_<level>.npz       VASD of the label space
    OUT/query/knn.npz                 16-NN graph for the bilateral filter
    OUT/scores/<query>.npy            per-Gaussian score
    OUT/segments/<query>.ply          the selected Gaussians (opens in any 3DGS viewer; or
                                      .compressed.ply / .spz / .sog: RunConfig.segment_format)
    OUT/masks/<view>/<query>.png      binary masks of the selection
    OUT/overlays/<query>/<view>.png   mask over the image for the first views

Every artifact is written atomically next to a ``.key`` file: the digest of what it was
made from, where every input file enters by a fingerprint of its *bytes* (blake2b,
cached by (path, size, mtime_ns) in ``OUT/.gaussdet/fingerprints.json`` so a rerun
rehashes nothing). A stage whose key matches is reused; a changed input recomputes
exactly the stages that read it; a touched but unchanged file recomputes nothing. An
artifact that cannot be read back (truncated, foreign) is reported and recomputed.
"""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from gaussdet.config import RunConfig
from gaussdet.errors import READ_ERRORS, GaussDetError
from gaussdet.grouping.groups import Groups, load_groups, save_groups
from gaussdet.io.cameras import Camera, load_cameras
from gaussdet.io.detections import Detections, read_coco, write_coco
from gaussdet.io.gaussians import GaussianModel
from gaussdet.io.splats import FORMATS, write_gaussians
from gaussdet.query.knn import NeighborIndex
from gaussdet.utils.atomic import save_npy, save_npz, save_png, write_json, write_text
from gaussdet.utils.log import Messages
from gaussdet.views import ViewSelection
from gaussdet.utils.names import query_filename
from gaussdet.vasd.stats import ViewStats, load_view_stats, save_view_stats
from gaussdet.vasd.vasd import VASD

_CHUNK = 1 << 22


def digest(obj) -> str:
    """A stable digest of a JSON-able description of inputs."""
    return hashlib.sha1(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()


def array_digest(*arrays: np.ndarray) -> str:
    """blake2b of arrays' bytes (with shapes and dtypes): content keys for data in memory."""
    h = hashlib.blake2b(digest_size=16)
    for a in arrays:
        a = np.ascontiguousarray(a)
        h.update(f"{a.dtype.str}{a.shape}".encode())
        h.update(memoryview(a).cast("B"))
    return h.hexdigest()


def gaussians_key(scene, fingerprints: "Fingerprints") -> str:
    """The content key of a scene's Gaussians: its file's bytes (with the loader's option
    that changes what is read), or the arrays of one built in memory."""
    g = scene.gaussians
    if scene.source is not None and scene.ply_path is not None:
        return digest([fingerprints.file(scene.ply_path), scene.source.drop_invalid, len(g)])
    return array_digest(g.means, g.log_scales, g.quats_raw, g.opacity_logits, g.sh)


def cameras_key(cameras) -> str:
    """The content key of cameras: names, sizes, poses and intrinsics."""
    return digest([(c.name, c.width, c.height, array_digest(c.viewmat, c.K)) for c in cameras])


def features_key(gaussians: str, cameras: str, masks: str, grouping) -> str:
    """The key of the trained instance features (``grouping``: a GroupingConfig): what
    ``gaussdet run`` and ``gaussdet group`` both keep in features.npz."""
    return digest({"gaussians": gaussians, "cameras": cameras, "masks": masks,
                   "features": asdict(grouping.features), "side": grouping.mask_side})


class Fingerprints:
    """blake2b of file contents, cached by (path, size, mtime_ns)."""

    def __init__(self, path: Path):
        self.path = path
        self._dirty = False
        try:
            self._cache = json.loads(path.read_text()) if path.is_file() else {}
            if not isinstance(self._cache, dict):
                self._cache = {}
        except (OSError, ValueError):
            self._cache = {}  # a damaged cache only costs a rehash

    def file(self, path: str | os.PathLike) -> str:
        p = Path(path).resolve()
        try:
            st = p.stat()
        except OSError:
            return "missing"
        k = str(p)
        hit = self._cache.get(k)
        if isinstance(hit, list) and len(hit) == 3 and hit[0] == st.st_size and hit[1] == st.st_mtime_ns:
            return hit[2]
        h = hashlib.blake2b(digest_size=16)
        try:
            with open(p, "rb") as f:
                while chunk := f.read(_CHUNK):
                    h.update(chunk)
        except OSError as e:
            raise GaussDetError(f"cannot read ({e.strerror})", p) from None
        self._cache[k] = [st.st_size, st.st_mtime_ns, h.hexdigest()]
        self._dirty = True
        return h.hexdigest()

    def files(self, paths) -> str:
        """One digest for several files (order-independent: sorted by name)."""
        return digest(sorted((Path(p).name, self.file(p)) for p in paths))

    def folder(self, folder: str | os.PathLike, pattern: str = "*") -> str:
        folder = Path(folder)
        return self.files(p for p in folder.rglob(pattern) if p.is_file()) if folder.is_dir() else "missing"

    def flush(self) -> None:
        if self._dirty:
            try:
                write_json(self.path, self._cache, indent=None)
            except GaussDetError:
                pass  # the cache is an optimisation; the run's own writes report a full disk
            self._dirty = False


@dataclass
class Stage:
    """An artifact plus the key of the inputs it was made from."""

    name: str
    path: Path
    key: str

    @property
    def keyfile(self) -> Path:
        return self.path.with_name(self.path.name + ".key")

    def done(self) -> bool:
        try:
            return self.path.exists() and self.keyfile.is_file() and self.keyfile.read_text().strip() == self.key
        except (OSError, UnicodeDecodeError):
            return False

    def mark(self) -> None:
        write_text(self.keyfile, self.key + "\n")


class RunStore:
    """The OUT folder of one run. ``log`` receives warnings (damaged artifacts)."""

    def __init__(self, out: str | os.PathLike, log=None):
        self.out = Path(out)
        self.log = log
        self.msg = Messages(log)
        if self.out.exists() and not self.out.is_dir():
            raise GaussDetError("the output folder is an existing file, not a folder", self.out)
        try:
            self.out.mkdir(parents=True, exist_ok=True)
            probe = self.out / ".write_test"
            probe.write_text("ok")
            probe.unlink()
        except OSError as e:
            raise GaussDetError(f"output folder is not writable ({e.strerror})", self.out) from None
        self.fingerprints = Fingerprints(self.out / ".gaussdet" / "fingerprints.json")
        self.computed: list[str] = []  # stages made (not reused) by this process, in order
        self.sweep_temporary()
        self._names: dict[str, str] | None = None

    def sweep_temporary(self) -> int:
        """Remove what a killed writer left: the atomic writer's temporary files
        (``.<name>.<random>.tmp<suffix>``) are never artifacts. One run per OUT at a time."""
        n = 0
        for p in self.out.rglob(".*.tmp*"):
            if p.is_file() and ".tmp" in p.name:
                try:
                    p.unlink()
                    n += 1
                except OSError:
                    pass
        return n

    # -- stages ----------------------------------------------------------------------------
    def stage(self, name: str, path: Path, inputs: dict) -> Stage:
        return Stage(name, Path(path), digest(inputs))

    def finish(self, stage: Stage) -> None:
        stage.mark()
        self.computed.append(stage.name)
        self.fingerprints.flush()

    def reuse(self, stage: Stage, load):
        """``load()``'s artifact while ``stage``'s key matches, else None (a damaged one
        is reported by ``load`` and returns None, so it is made again)."""
        return load() if stage.done() else None

    def keep(self, stage: Stage, obj, save=None):
        """Save a freshly made artifact (``save(obj)``; None when the maker wrote it) and
        mark ``stage`` done; returns ``obj``."""
        if save is not None:
            save(obj)
        self.finish(stage)
        return obj

    def cached(self, name: str, path: Path, inputs: dict, make, load, save=None):
        """The one cached stage: the artifact at ``path`` made from ``inputs``, read back
        by ``load()`` while its key matches, else ``make()``, saved by ``save`` and marked."""
        st = self.stage(name, path, inputs)
        obj = self.reuse(st, load)
        return self.keep(st, make(), save) if obj is None else obj

    def _damaged(self, path: Path, err) -> None:
        self.msg.warning(f"{path}: damaged or foreign artifact ({err}); recomputing it")

    # -- run.json --------------------------------------------------------------------------
    @property
    def config_path(self) -> Path:
        return self.out / "run.json"

    def has_config(self) -> bool:
        return self.config_path.is_file()

    def save_config(self, cfg: RunConfig, report: dict | None = None) -> None:
        cfg.save(self.config_path, report)

    def load_config(self) -> RunConfig:
        if not self.config_path.is_file():
            raise GaussDetError("not a processed GaussDet folder (no run.json; run 'gaussdet run' first)", self.out)
        return RunConfig.load(self.config_path)

    # -- masks -----------------------------------------------------------------------------
    # -- the model views -------------------------------------------------------------------
    @property
    def view_selection_path(self) -> Path:
        return self.out / "views.json"

    def save_view_selection(self, sel: ViewSelection) -> None:
        sel.save(self.view_selection_path)

    def load_view_selection(self) -> ViewSelection | None:
        try:
            return ViewSelection.load(self.view_selection_path)
        except GaussDetError as e:
            self._damaged(self.view_selection_path, e)
            return None

    @property
    def mask_dir(self) -> Path:
        return self.out / "instance_masks"

    # -- groups ----------------------------------------------------------------------------
    def grouping_dir(self, method: str) -> Path:
        return self.out / ("grouping" if method == "hdbscan" else f"grouping_{method}")

    def groups_path(self, method: str, tag: str = "") -> Path:
        """``tag``: a clustering rule other than the default's keeps its own file, so runs
        of both rules on one OUT (the defaults and --paper) do not remake each other's."""
        return self.grouping_dir(method) / f"groups{tag}.npz"

    @property
    def features_path(self) -> Path:
        """Instance features do not depend on the clustering method: one checkpoint."""
        return self.out / "grouping" / "features.npz"

    def save_groups(self, method: str, groups: Groups, tag: str = "") -> None:
        save_groups(self.groups_path(method, tag), groups)

    def load_groups(self, method: str, num_gaussians: int, tag: str = "") -> Groups | None:
        p = self.groups_path(method, tag)
        try:
            return load_groups(p, num_gaussians)
        except GaussDetError as e:
            self._damaged(p, e)
            return None

    # -- view statistics -------------------------------------------------------------------
    def views_path(self, level: str, tag: str = "") -> Path:
        return self.out / "vasd" / f"views{tag}_{level}.npz"

    def save_view_stats(self, level: str, tag: str, vs: ViewStats) -> None:
        save_view_stats(self.views_path(level, tag), vs)

    def load_view_stats(self, level: str, tag: str = "") -> ViewStats | None:
        p = self.views_path(level, tag)
        try:
            return load_view_stats(p)
        except (GaussDetError, *READ_ERRORS) as e:
            self._damaged(p, e)
            return None

    # -- detections ------------------------------------------------------------------------
    def detections_path(self, kind: str) -> Path:
        return self.out / "detections" / f"{kind}.json"

    @property
    def detection_cache(self) -> Path:
        return self.out / "detections" / "cache"

    def detection_cache_for(self, views_key: str | None) -> Path:
        """The per-image detection cache; images made here (generated or rendered views)
        get one of their own per content key, since their names do not change with it."""
        return self.detection_cache if views_key is None else self.detection_cache / f"views-{views_key[:16]}"

    def load_generated_cameras(self) -> list[Camera] | None:
        """OUT/views/cameras.json, sorted by name (None, reported, when damaged)."""
        p = self.generated_views_dir / "cameras.json"
        try:
            return sorted(load_cameras(p), key=lambda c: c.name)
        except GaussDetError as e:
            self._damaged(p, e)
            return None

    @property
    def generated_views_dir(self) -> Path:
        """OUT/views/: generated cameras, images and views.json (a scene without cameras),
        or the rendered images of cameras without them."""
        return self.out / "views"

    def ondemand_path(self, key: str) -> Path:
        return self.out / "detections" / "ondemand" / f"{key}.json"

    def save_detections(self, path: Path, det: Detections) -> None:
        write_coco(path, det)

    def load_detections(self, path: Path) -> Detections | None:
        try:
            return read_coco(path)
        except GaussDetError as e:
            self._damaged(path, e)
            return None

    # -- VASD ------------------------------------------------------------------------------
    def vasd_path(self, name: str, level: str) -> Path:
        return self.out / "vasd" / f"{name}_{level}.npz"

    def save_vasd(self, name: str, vasds: dict[str, VASD]) -> None:
        for lv, v in vasds.items():
            save_npz(self.vasd_path(name, lv), ensemble=v.ensemble, per_k=v.per_k, ks=np.array(v.ks),
                     prompts=np.array(json.dumps(v.prompts)))

    def load_vasd(self, name: str, levels) -> dict[str, VASD] | None:
        """The saved VASD of every level (without per-view votes), or None if any is missing."""
        out = {}
        for lv in levels:
            p = self.vasd_path(name, lv)
            if not p.is_file():
                return None
            try:
                z = np.load(p)
                out[lv] = VASD(lv, json.loads(str(z["prompts"])), tuple(int(k) for k in z["ks"]), z["per_k"],
                               z["ensemble"], None)
            except READ_ERRORS as e:
                self._damaged(p, e)
                return None
        return out

    def bbox_boxes_path(self, level: str) -> Path:
        return self.vasd_path("bbox_boxes", level)

    def save_bbox_boxes(self, level: str, boxes: np.ndarray) -> None:
        save_npz(self.bbox_boxes_path(level), boxes=boxes)

    def load_bbox_boxes(self, level: str, shape: tuple[int, int]) -> np.ndarray | None:
        """The bbox baseline's [V, G, 4] rendered-mask boxes of ``level`` (None, reported,
        when damaged or not of ``shape`` = (V, G))."""
        p = self.bbox_boxes_path(level)
        try:
            boxes = np.load(p)["boxes"]
            if boxes.shape != (*shape, 4):
                raise ValueError(f"boxes of shape {boxes.shape}, the run has {shape} views x groups")
            return boxes
        except READ_ERRORS as e:
            self._damaged(p, e)
            return None

    # -- kNN graph -------------------------------------------------------------------------
    @property
    def knn_path(self) -> Path:
        return self.out / "query" / "knn.npz"

    def save_knn(self, index: NeighborIndex) -> None:
        save_npz(self.knn_path, idx=index.idx, dist2=index.dist2, rev_ptr=index.rev_ptr, rev_idx=index.rev_idx,
                 median_nn=np.array(index.median_nn))

    def load_knn(self, num_gaussians: int) -> NeighborIndex | None:
        p = self.knn_path
        try:
            z = np.load(p)
            index = NeighborIndex(z["idx"], z["dist2"], z["rev_ptr"], z["rev_idx"], float(z["median_nn"]))
            if index.idx.shape[0] != num_gaussians or len(index.rev_ptr) != num_gaussians + 1:
                raise ValueError(f"covers {index.idx.shape[0]} Gaussians, the scene has {num_gaussians}")
            return index
        except READ_ERRORS as e:
            self._damaged(p, e)
            return None

    # -- answers ---------------------------------------------------------------------------
    def filename(self, text: str) -> str:
        """The file stem of a query (``query_filename``), recorded in OUT/queries.json."""
        stem = query_filename(text)
        names = self._query_names()
        if names.get(text) != stem:
            names[text] = stem
            write_json(self.out / "queries.json", names)
        return stem

    def _query_names(self) -> dict[str, str]:
        if self._names is None:
            p = self.out / "queries.json"
            try:
                d = json.loads(p.read_text()) if p.is_file() else {}
                self._names = {str(k): str(v) for k, v in d.items()} if isinstance(d, dict) else {}
            except (OSError, ValueError):
                self._names = {}
        return self._names

    def save_scores(self, text: str, scores: np.ndarray) -> Path:
        p = self.out / "scores" / f"{self.filename(text)}.npy"
        save_npy(p, scores)
        return p

    def save_segment(self, text: str, gaussians: GaussianModel, format: str = "ply") -> Path | None:
        """OUT/segments/<query><suffix> in ``format``. An empty selection is an empty PLY;
        the compressed formats cannot hold 0 splats, so then nothing is written (a stale
        file of that name removed) and None returned."""
        p = self.out / "segments" / f"{self.filename(text)}{FORMATS[format].suffix}"
        if len(gaussians) == 0 and format != "ply":
            p.unlink(missing_ok=True)
            return None
        write_gaussians(p, gaussians, format)
        return p

    def mask_path(self, view: str, text: str, root: Path | None = None) -> Path:
        return (root or self.out / "masks") / view / f"{self.filename(text)}.png"

    def save_mask(self, view: str, text: str, mask: np.ndarray, root: Path | None = None) -> None:
        save_png(self.mask_path(view, text, root), (mask * 255).astype(np.uint8))

    def save_overlay(self, text: str, view: str, image: np.ndarray) -> None:
        save_png(self.out / "overlays" / self.filename(text) / f"{view}.png", image)
