"""``gaussdet query OUT "text"``: answers from a processed OUT folder.

An in-vocabulary query reads only OUT's artifacts (groups, VASD, the neighbour graph);
a sentence the run already detected uses its cached detections; any other text is
detected on demand for that prompt only with the run's detector (cached under
``OUT/detections/ondemand/``), or the user is told that no detector is configured.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np

from gaussdet.errors import GaussDetError
from gaussdet.query.knn import NeighborIndex
from gaussdet.query.score import QueryConfig, QueryResult, score_query


class QueryEngine:
    def __init__(self, out: str | Path, query_overrides: dict | None = None, log=print):
        from gaussdet.grouping.groups import load_groups
        from gaussdet.grouping.importers import load_given_groups
        from gaussdet.pipeline import RunConfig

        self.out = Path(out)
        self.log = log
        rj = self.out / "run.json"
        if not rj.is_file():
            raise GaussDetError("not a processed GaussDet folder (no run.json; run 'gaussdet run' first)", self.out)
        self.cfg = RunConfig(**json.loads(rj.read_text()))
        if self.cfg.groups:  # given to the run: a groups file or a LaGa / OpenGaussian folder
            self.groups = load_given_groups(self.cfg.groups)
        else:
            gpath = self.cfg.grouping_dir(self.out) / "groups.npz"
            if not gpath.is_file():
                raise GaussDetError("the run did not finish: no groups (run 'gaussdet run' again to resume)", self.out)
            self.groups = load_groups(gpath)
        for lv in self.groups.levels:
            if not (self.out / "vasd" / f"labels_{lv}.npz").is_file():
                raise GaussDetError("the run did not finish: no VASD (run 'gaussdet run' again to resume)", self.out)
        self.qcfg = QueryConfig(**{**self.cfg.query, **(query_overrides or {})})
        self.index = NeighborIndex.load(self.out / "query" / "knn.npz") if self.qcfg.bilateral else None
        self._labels = None
        self._pipe = None

    @property
    def labels(self) -> list[str]:
        return list(self.cfg.labels)

    def label_vasd(self) -> dict[str, np.ndarray]:
        if self._labels is None:
            self._labels = {}
            for lv in self.groups.levels:
                z = np.load(self.out / "vasd" / f"labels_{lv}.npz")
                ks = tuple(int(k) for k in z["ks"])
                self._labels[lv] = z["ensemble"] if self.qcfg.topk is None else z["per_k"][ks.index(self.qcfg.topk)]
        return self._labels

    def pipeline(self):
        from gaussdet.pipeline import Pipeline

        if self._pipe is None:
            self._pipe = Pipeline(self.cfg, self.out, progress=True, log=self.log, record=False)
        return self._pipe

    def answer(self, text: str) -> QueryResult:
        text = text.strip()
        if not text:
            raise GaussDetError("empty query")
        if text in self.cfg.labels:
            return score_query(text, self.groups.levels, self.label_vasd(), 1 + self.cfg.labels.index(text),
                               self.index, self.qcfg)
        det = self._prompt_detections(text)
        pipe = self.pipeline()
        stats = pipe.view_stats(self.groups)
        vasds = pipe.vasd(stats, det)
        dists = {lv: v.distribution(self.qcfg.topk) for lv, v in vasds.items()}
        return score_query(text, self.groups.levels, dists, 1, self.index, self.qcfg)

    def _prompt_detections(self, text: str):
        from gaussdet.io.detections import read_coco, write_coco

        if text in self.cfg.referring:
            p = self.out / "detections" / "referring.json"
            given = self.cfg.referring_detections
            src = Path(given) if given else p
            if src.is_file():
                return read_coco(src).subset([text])
        for f in (self.cfg.detections, self.cfg.referring_detections):
            if f:
                dets = read_coco(f)
                if text in dets.prompts:
                    return dets.subset([text])
        if not self.cfg.detector:
            raise GaussDetError(f"'{text}' is not in the label space and no detector is configured for this run "
                                f"(it used detection files); rerun with --detector NAME or add it to --labels")
        key = hashlib.sha1(json.dumps([self.cfg.detector, self.cfg.detector_options, text]).encode()).hexdigest()[:16]
        path = self.out / "detections" / "ondemand" / f"{key}.json"
        if path.is_file():
            return read_coco(path)
        from gaussdet.detect import detect_scene

        pipe = self.pipeline()
        det_obj = pipe.detector()
        self.log(f"detecting '{text}' with {det_obj.name}{' (SIMULATED)' if det_obj.simulated else ''} "
                 f"on {len(pipe.scene.cameras)} views")
        det = detect_scene(pipe.scene, det_obj, [text], self.out / "detections" / "cache")
        write_coco(path, det)
        return det
