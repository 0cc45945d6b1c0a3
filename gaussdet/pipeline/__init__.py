"""The pipeline: scene -> views -> masks -> instance groups -> detections -> VASD -> answers.

``Pipeline(scene, config, out)`` orders the stages (:mod:`~gaussdet.pipeline.run`): one
method per stage, each returning the object it built, persisted by the
:class:`~gaussdet.store.RunStore` and reused while its inputs are unchanged;
``answer(text)`` / ``query(text)`` for any text after the run, and ``run()`` for
everything. The CLI, the viewer, the demo and the ablations use only these public
methods. Every input that can be checked cheaply is checked when the pipeline is built,
before the views stage and any heavy stage, so a bad run fails in seconds.
"""

from gaussdet.pipeline.outputs import MASK_THRESHOLD, Selection, overlay
from gaussdet.pipeline.run import Pipeline, RunResult

__all__ = ["MASK_THRESHOLD", "Pipeline", "RunResult", "Selection", "overlay"]
