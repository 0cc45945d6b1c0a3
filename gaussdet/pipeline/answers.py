"""The answers of a run: a text's per-Gaussian scores from its VASD (supplementary B),
and the extensions beyond the paper that read more than one VASD column: the referring
prior (a sentence's groups must score for its head category) and view-dependent
sentences ("the leftmost mug") answered per output view from the nearest model views.
"""

from __future__ import annotations

from dataclasses import asdict, replace

import numpy as np

from gaussdet.errors import GaussDetError
from gaussdet.io.cameras import Camera
from gaussdet.io.detections import Detections
from gaussdet.query.referring import head_category, view_dependent, viewer_axis
from gaussdet.query.score import QueryResult, category_prior, score_query
from gaussdet.query.targets import parse_targets
from gaussdet.query.viewpoint import group_centres, transfer_votes, view_order
from gaussdet.store import digest
from gaussdet.vasd.repair import gaussian_votes
from gaussdet.vasd.stats import compute_levels_view_stats
from gaussdet.vasd.vasd import VASD, aggregate

# A group counts among a view's candidates for a view-dependent sentence when this share of
# its Gaussians is valid there (the view statistics' filters).
VISIBLE_SHARE = 0.1


def nearest_views(cameras, cam, m: int) -> np.ndarray:
    """Indices of the ``m`` cameras nearest ``cam``: distance between centres (in units of
    the cameras' median distance to their centroid) plus 1 - cos of the angle between the
    viewing directions."""
    c = np.stack([x.center for x in cameras])
    d = np.stack([np.linalg.inv(x.viewmat)[:3, 2] for x in cameras])
    c0, d0 = cam.center, np.linalg.inv(cam.viewmat)[:3, 2]
    scale = float(np.median(np.linalg.norm(c - c.mean(0), axis=1))) or 1.0
    score = np.linalg.norm(c - c0, axis=1) / scale + (1.0 - d @ d0)
    return np.argsort(score, kind="stable")[:m]


class Answers:
    """The pipeline's answers (a part of :class:`~gaussdet.pipeline.Pipeline`)."""

    def score(self, text: str, vasds: dict[str, VASD], col: int,
              prior: dict[str, np.ndarray] | None = None, presence: bool | None = None) -> QueryResult:
        """Per-Gaussian scores of column ``col`` of ``vasds`` (supplementary B); a text no
        group supports gets an empty answer that says why (``QueryResult.reason``).
        ``prior``: level -> [G] weights of the groups (the referring prior). The presence
        rule ("not here") is not applied to a view-dependent sentence: its all-view answer
        spreads over the objects it names from different views, and each view's answer
        (:meth:`view_answer`) rests on a dozen views, too few to judge presence (measured:
        applying it there cost Ref-LeRF 0.016 at the threshold absent sentences need);
        ``presence``: None decides so, a bool forces. A sentence keeps as many objects as
        it names (``config.query.count_objects``: :func:`~gaussdet.query.targets.parse_targets`)."""
        qcfg = self.config.query
        dists = {lv: v.distribution(qcfg.topk) for lv, v in vasds.items()}
        labels = self.config.labels
        objects = parse_targets(text, labels).count if qcfg.count_objects and text not in labels else None
        index = self.neighbor_index() if qcfg.bilateral or objects is not None else None
        levels = {lv: s.group_ids for lv, s in self.vasd_stats().items()}
        if presence is None:
            presence = not self.is_view_dependent(text)
        return score_query(text, levels, dists, col, index, qcfg, prior, presence=presence, objects=objects)

    def answer(self, text: str) -> QueryResult:
        """Any text: a label from the label space, a sentence the run detected, or a new
        prompt (detected on demand with the run's detector, cached in OUT)."""
        text = text.strip()
        if not text:
            raise GaussDetError("empty query")
        if text in self.config.labels:
            return self.label_answer(text)
        det = self.prompt_detections(text)
        return self.score(text, self.vasd(self.vasd_stats(), det), 1, prior=self.referring_prior(text))

    def label_answer(self, text: str, det: Detections | None = None,
                     vasds: dict[str, VASD] | None = None) -> QueryResult:
        """A label of the label space: its column of the label space's VASD (``vasds``, default
        :meth:`label_vasd`), or with ``vasd.label_space`` "single" its own VASD from its boxes
        alone (``det``: the labels' detections, default the run's)."""
        labels = list(self.config.labels)
        if self.config.vasd.label_space == "single":  # the label against the background alone
            det = self.detections("labels", labels) if det is None else det
            return self.score(text, self.vasd(self.vasd_stats(), det.subset([text])), 1)
        return self.score(text, self.label_vasd() if vasds is None else vasds, 1 + labels.index(text))

    def view_answer(self, text: str, view: str | Camera) -> QueryResult:
        """A view-dependent sentence as seen from ``view``: its VASD from the votes of the
        ``config.query.view_neighbors`` views nearest ``view`` (camera position and
        direction; the view itself first), all of them counted, each carried to ``view`` by
        the rank of the group it names among the head category's groups where the sentence
        ranks left-right or near-far (``config.query.view_transfer``); beyond the paper."""
        m = self.config.query.view_neighbors
        if text not in self._sentence_vasd:
            self._sentence_vasd[text] = self.vasd(self.vasd_stats(), self.prompt_detections(text))
        cam = view if isinstance(view, Camera) else self.scene.camera(view)
        near = nearest_views(self.detect_scene.cameras, cam, m)  # rows of the detector's views
        vcfg = self.config.vasd
        prior = self.referring_prior(text)
        qcfg = self.config.query
        head, axis = head_category(text, self.config.labels), viewer_axis(text)
        transfer = qcfg.view_transfer and head is not None and axis is not None
        if transfer:  # the head category's groups, as the gate of the referring prior has them
            col = 1 + list(self.config.labels).index(head)
            gate_cfg = replace(qcfg, referring_prior="gate")
            gates = {lv: category_prior(v.distribution(qcfg.topk), col, gate_cfg) > 0
                     for lv, v in self.label_vasd().items()}
        local = {}
        for lv, v in self._sentence_vasd[text].items():
            votes = v.votes[near]
            if transfer:
                votes = self._transferred(lv, votes, near, cam, gates[lv], axis, col)
            d = aggregate(votes, self.vasd_stats()[lv].visibility[near], (0,), vcfg.sbr)
            local[lv] = VASD(lv, v.prompts, (0,), d, d[0], votes)
        return self.score(text, local, 1, prior=prior, presence=False)

    def _transferred(self, lv: str, votes: np.ndarray, near: np.ndarray, cam: Camera, gate: np.ndarray,
                     axis: str, col: int) -> np.ndarray:
        """A view-dependent sentence's votes of the ``near`` model views carried to ``cam``
        by rank along ``axis`` among the groups of ``gate`` ([G] bool: the head category's,
        label column ``col``; :func:`gaussdet.query.viewpoint.transfer_votes`)."""
        stats = self.vasd_stats()[lv]
        centres = self._category_centres(lv, col)

        def candidates(vis: np.ndarray, view: Camera):
            c = np.nonzero(gate & (vis >= VISIBLE_SHARE))[0]
            return c, view_order(view, centres[c], axis)

        cams = self.detect_scene.cameras
        near_c = [candidates(stats.visibility[r], cams[r]) for r in near]
        return transfer_votes(votes, near_c, candidates(self.output_visibility(cam)[lv], cam))

    def _category_centres(self, lv: str, col: int) -> np.ndarray:
        """[G, 3] where each group of level ``lv`` stands, for ranking it across a view: the
        mean position of its Gaussians whose label-map votes (summed over the model views) go
        most to column ``col``, the category ranked. A group also holds the table round an
        object's base, which pulls its plain mean off the object; a group with no such
        Gaussian keeps its plain mean."""
        key = (lv, col)
        if key not in self._centres:
            stats = self.vasd_stats()[lv]
            if lv not in self._label_votes:  # per level: only a grouped Gaussian has votes
                self._label_votes[lv] = gaussian_votes(stats, self.detections("labels", self.config.labels),
                                                         self.config.vasd.masks, self.config.vasd.label_nms)
            votes, means = self._label_votes[lv], self.scene.gaussians.means
            ids, G = stats.group_ids, stats.num_groups
            own = (votes.argmax(1) == col) & (votes.sum(1) > 0) & (ids >= 0)
            has = np.bincount(ids[own], minlength=G) > 0
            self._centres[key] = np.where(has[:, None], group_centres(means, np.where(own, ids, -1), G),
                                          group_centres(means, ids, G))
        return self._centres[key]

    def output_visibility(self, cam: Camera) -> dict[str, np.ndarray]:
        """Level -> [G] share of each group's Gaussians valid in ``cam`` (as a model view's
        ``visibility``), from one render there, kept for the run."""
        key = (cam.name, cam.width, cam.height, cam.viewmat.tobytes())
        if key not in self._output_visibility:
            stats = self.vasd_stats()
            one = compute_levels_view_stats(self.scene_tensors, [cam], {lv: s.group_ids for lv, s in stats.items()},
                                            self.config.vasd, progress=False)
            self._output_visibility[key] = {lv: s.visibility[0] for lv, s in one.items()}
        return self._output_visibility[key]

    def is_view_dependent(self, text: str) -> bool:
        """Whether ``text``'s masks are answered per view (see :meth:`view_answer`)."""
        return (self.config.query.view_neighbors > 0 and text not in self.config.labels
                and view_dependent(text))

    def referring_prior(self, sentence: str) -> dict[str, np.ndarray] | None:
        """Level -> [G] weights of the groups that may answer ``sentence``: its head
        category's label score (``config.query.referring_prior``; beyond the paper). None
        when off or when the sentence names no label."""
        qcfg = self.config.query
        if qcfg.referring_prior == "off":
            return None
        head = head_category(sentence, self.config.labels)
        if head is None:
            return None
        col = 1 + list(self.config.labels).index(head)
        return {lv: category_prior(v.distribution(qcfg.topk), col, qcfg) for lv, v in self.label_vasd().items()}

    def prompt_detections(self, text: str) -> Detections:
        """Detections of one prompt outside the label space."""
        c = self.config
        if text in c.referring:
            return self.detections("referring", c.referring).subset([text])
        for kind in ("labels", "referring"):
            det = self.given.get(kind)
            if det is not None and text in det.prompts:
                path = self.store.ondemand_path(digest([kind, "given", text])[:16])
                return self.refined(f"'{text}'", det.subset([text]), path.with_name(f"{path.stem}_refined.json"))
        if not c.detector.name:
            raise GaussDetError(f"'{text}' is not in the label space and no detector is configured for this run "
                                f"(it used detection files); rerun with --detector NAME or add it to --labels")
        path = self.store.ondemand_path(digest([asdict(replace(c.detector, api_key=None)), text])[:16])
        return self.refined(f"'{text}'", self._detected(f"'{text}'", path, [text], announce=True),
                            path.with_name(f"{path.stem}_refined.json"))
