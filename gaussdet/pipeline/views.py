"""The views stage of a run: cameras and images for the models, and the model views.

A scene without cameras gets generated views (``OUT/views/``: cameras.json, images,
views.json); cameras without images get them rendered (``OUT/views/images/``) when a
model reads them; ``config.model_views`` limits what SAM and the detector see to the
views :func:`gaussdet.views.choose_views` picks (``OUT/views.json``), or
``mask_views`` / ``detect_views`` each model's alone.
"""

from __future__ import annotations

from dataclasses import asdict, replace

from gaussdet.detect.registry import SIMULATED_DETECTORS
from gaussdet.errors import about
from gaussdet.io.scene import Scene
from gaussdet.pipeline.checks import KINDS, prompts_of
from gaussdet.pipeline.costs import CPU, detector_cost, duration, mask_cost
from gaussdet.store import digest
from gaussdet.views import GenerateConfig, ViewSelection, ViewsConfig, choose_views, generate_views, render_images
from gaussdet.views import generate as views_generate


class ViewsStage:
    """The pipeline's views stage (a part of :class:`~gaussdet.pipeline.Pipeline`)."""

    def _with_views(self, scene: Scene) -> Scene:
        if not scene.cameras:
            return self._generated_scene(scene)
        if scene.images_dir is None and self._needs_images():
            folder = self.store.generated_views_dir / "images"
            key = digest([self._key("gaussians"), self._key("all_cameras")])

            def render():
                self.msg.info(f"no images for the {len(scene.cameras)} cameras: rendering them from the Gaussians "
                              f"into {folder}")
                render_images(self.scene_tensors, scene.cameras, folder, progress=self.progress, key=key)
                return folder

            self.store.cached("rendered images", folder, {"key": key}, self._timed("views", render), lambda: folder)
            return replace(scene, images_dir=folder, meta={**scene.meta, "images": "rendered", "views_key": key})
        return scene

    def _needs_images(self) -> bool:
        c = self.config
        masks = self._groups is None and not c.grouping.given and not c.masks.path and c.masks.source in ("sam",
                                                                                                        "sam2", "classical")
        return masks or bool(c.detector.name and c.detector.name not in SIMULATED_DETECTORS)

    def generation_config(self) -> GenerateConfig:
        """How views are generated for a scene without cameras (the larger of the model-view
        budgets sets their number)."""
        g, budgets = self.config.generated_views, self._budgets()
        return g if not budgets else replace(g, count=max(budgets))

    def _budgets(self) -> list[int]:
        c = self.config
        return [b for b in (c.mask_budget, c.detect_budget) if b is not None]

    def _generated_scene(self, scene: Scene) -> Scene:
        gcfg = self.generation_config()
        folder = self.store.generated_views_dir
        key = digest([self._key("gaussians"), asdict(gcfg), views_generate.RULES_VERSION])

        def load():
            cams = self.store.load_generated_cameras()
            if cams is not None:  # the images too, if a run was interrupted while writing them
                render_images(self.scene_tensors, cams, folder / "images", progress=self.progress, key=key)
            return cams

        def generate():
            self.msg.info(f"no cameras: generating {gcfg.count} views from the Gaussians into {folder} "
                          f"(gaussdet views; {gcfg.size[0]}x{gcfg.size[1]}, fov {gcfg.fov:g} deg)")
            gv = generate_views(self.scene_tensors, gcfg, folder, progress=self.progress, key=key)
            cov = gv.selection.coverage
            self.msg.info(f"generated views: {len(gv.cameras)} kept of {len(gv.selection.candidates)} candidates "
                          f"({', '.join(f'{n} {f}' for f, n in gv.selection.generated['kept_families'].items())}); "
                          f"opaque Gaussians seen in >= 1 / >= 3 of them: {cov['chosen_seen_ge1']:.1%} / "
                          f"{cov['chosen_seen_ge3']:.1%}")
            # the cameras as cameras.json gives them back, as every later run reads them: a
            # pose that moved by 4e-16 in the text would change their key and redo every stage
            return self.store.load_generated_cameras() or sorted(gv.cameras, key=lambda c: c.name)

        with about(scene.ply_path):  # a splat the views stage refuses is named
            cams = self._timed("views", lambda: self.store.cached("generated views", folder / "views.json",
                                                                  {"key": key}, generate, load))()
        return replace(scene, cameras=cams, images_dir=folder / "images",
                       meta={**scene.meta, "camera_source": str(folder / "cameras.json"), "views": "generated",
                             "views_key": key})

    @property
    def model_scene(self) -> Scene:
        """The scene as the models see it: its cameras limited to the views the views stage
        chose for any model (the larger budget's; all cameras without one). Output masks are
        rendered at any camera of :attr:`scene`."""
        return self._model_scenes()[0]

    @property
    def mask_scene(self) -> Scene:
        """The views the mask source sees (``config.mask_budget``): masks and the instance
        features are made from these alone."""
        return self._model_scenes()[1]

    @property
    def detect_scene(self) -> Scene:
        """The views the detector sees (``config.detect_budget``): detections, VASD's view
        statistics and the view-dependent answers read these alone."""
        return self._model_scenes()[2]

    def view_selection(self) -> ViewSelection | None:
        """OUT/views.json's selection (None when every camera is every model's view). One
        greedy coverage order serves both budgets: each takes its first views, so the smaller
        budget's views are the larger's best-covering ones."""
        budgets, cams = self._budgets(), self.scene.cameras
        if not budgets or min(budgets) >= len(cams):
            return None
        vcfg = ViewsConfig(count=min(max(budgets), len(cams)))

        def choose():
            return choose_views(self.scene_tensors, cams, vcfg, self.progress)

        def save(sel: ViewSelection):
            self.store.save_view_selection(self._with_budgets(sel))

        sel = self.store.cached("views", self.store.view_selection_path,
                                {"gaussians": self._key("gaussians"), "cameras": self._key("all_cameras"),
                                 "views": asdict(vcfg)},
                                self._timed("views", choose), self.store.load_view_selection, save)
        return self._with_budgets(sel)

    def _with_budgets(self, sel: ViewSelection) -> ViewSelection:
        """``sel`` with the views each model sees (its order's first ``budget``, or all)."""
        c, names = self.config, [cam.name for cam in self.scene.cameras]
        sel.mask_views = names if c.mask_budget is None else sel.model_views[:c.mask_budget]
        sel.detect_views = names if c.detect_budget is None else sel.model_views[:c.detect_budget]
        return sel

    def _model_scenes(self) -> tuple[Scene, Scene, Scene]:
        if self._model_scene is None:
            self._model_scene = self._choose_model_views()
        return self._model_scene

    def _choose_model_views(self) -> tuple[Scene, Scene, Scene]:
        cams, budgets = self.scene.cameras, self._budgets()
        for n in budgets:
            if n > len(cams):
                self.msg.info(f"model views: {n} asked, the scene has {len(cams)} cameras: using all of them")
        sel = self.view_selection()
        if not budgets:  # every camera; their detections and images were checked before the views stage
            return self.scene, self.scene, self.scene

        def limited(names) -> Scene:
            keep = set(names)
            return self.scene if len(keep) >= len(cams) else replace(self.scene, cameras=[c for c in cams
                                                                                          if c.name in keep])

        if sel is None:
            model = masks = detect = self.scene
        else:
            masks, detect = limited(sel.mask_views), limited(sel.detect_views)
            model = masks if len(masks.cameras) >= len(detect.cameras) else detect  # what any model sees
            cov, nm, nd = sel.coverage, len(masks.cameras), len(detect.cameras)
            self.msg.info(f"model views: {len(sel.model_views)} of {len(cams)} cameras chosen (OUT/views.json); "
                          f"opaque Gaussians seen in >= 1 / >= 3 of them: {cov['chosen_seen_ge1']:.1%} / "
                          f"{cov['chosen_seen_ge3']:.1%} (all cameras: {cov['candidates_seen_ge1']:.1%} / "
                          f"{cov['candidates_seen_ge3']:.1%})")
            if nm != nd:
                self.msg.info(f"mask views: {nm}; detector views: {nd} (the "
                              f"{'detector' if nd < nm else 'mask source'}'s are among the other's)")
        if self.config.detect_budget is not None:  # else checked before the views stage
            self.given.check_covers(self.config, detect.cameras)  # a budget's views, all of them or not
            if self.config.detector.name and self.config.detector.name not in SIMULATED_DETECTORS:
                detect.check_images()
        return model, masks, detect

    def plan(self) -> str:
        """One line: how many images each model is run on, how many calls that makes and what
        they cost on the CPU the project measured them on (a run's cost is its model calls)."""
        c, total = self.config, len(self.scene.cameras)
        n, nm, nd = (len(s.cameras) for s in self._model_scenes())
        parts = [f"{n} of {total} views to the models" if nm == nd else
                 f"{n} of {total} views to the models ({nm} to the mask source, {nd} to the detector)"]
        seconds = 0.0
        if not c.grouping.given and self._groups is None and not c.masks.path:
            cost = mask_cost(c.masks.source, c.masks.model_type, c.masks.checkpoint)
            parts.append(f"{c.masks.source} masks on {nm} images" + ("" if cost is None else
                                                                     f" (~{duration(cost.total(nm, 1))})"))
            seconds += 0 if cost is None else cost.total(nm, 1)
        cost = detector_cost(c.detector.name)
        for kind in KINDS:
            prompts = prompts_of(c, kind)
            if prompts and self.given.get(kind) is None and c.detector.name:
                what = (f"detector {c.detector.name} on {nd} images for {len(prompts)} "
                        f"{'label' if kind == 'labels' else 'sentence'} prompt{'s' * (len(prompts) != 1)}")
                if cost is not None:
                    calls = cost.calls(nd, len(prompts))
                    what += f" ({calls} call{'s' * (calls != 1)}, ~{duration(cost.total(nd, len(prompts)))})"
                    seconds += cost.total(nd, len(prompts))
                parts.append(what)
        if c.detector.refine_masks != "off":
            parts.append(f"{c.detector.refine_masks} masks from the boxes on up to {nd} images")
        line = "plan: " + "; ".join(parts)
        if seconds:  # measured by benchmarks/cost.py; a GPU is far faster
            line += f"; model time on {CPU}: ~{duration(seconds)}"
        return line
