"""The views stage: which cameras SAM and the detector look at.

* :mod:`gaussdet.views.choose`: among candidate cameras, the ones that cover the
  scene's opaque Gaussians best (``OUT/views.json``, ``--model-views N``).
* :mod:`gaussdet.views.generate`: cameras and images made from the Gaussians alone, for
  a bare splat file (``gaussdet views``; ``gaussdet run SPLAT`` without cameras).
"""

from gaussdet.views.choose import ViewSelection, ViewsConfig, choose_views
from gaussdet.views.generate import (UP_CHOICES, Framing, GenerateConfig, GeneratedViews, candidate_cameras,
                                     frame_scene, generate_views, render_images)

__all__ = ["ViewSelection", "ViewsConfig", "choose_views", "UP_CHOICES", "Framing", "GenerateConfig",
           "GeneratedViews", "candidate_cameras", "frame_scene", "generate_views", "render_images"]
