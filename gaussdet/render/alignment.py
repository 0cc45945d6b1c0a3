"""Does a scene's camera frame match its Gaussians? A cheap check every loader runs
once (``gaussdet info``, the first ``gaussdet run`` on an OUT): projection counts, a few
low-resolution renders, and their agreement with the real images."""

from __future__ import annotations

import numpy as np

from gaussdet.errors import GaussDetError
from gaussdet.render.view import render_view, scene_tensors

AGREEMENT_OK = 0.5  # rendered vs real grey levels: above this the frame is right


def alignment_check(scene, n_views: int = 4, min_views: int = 3) -> dict:
    """Do the cameras see the Gaussians? Returns numbers and warnings naming the likely cause.

    * ``projected``: fraction of Gaussians whose centre projects in front of and inside at
      least ``min_views`` cameras (or all cameras if fewer);
    * ``coverage``: mean rendered alpha over a few views at low resolution;
    * ``image_agreement``: correlation of rendered and real grey levels (when images exist).

    Calibrated on scenes we know are aligned: when the renders agree with the real images
    (correlation >= ``AGREEMENT_OK``) the frame and scale are right, whatever fraction of
    Gaussians the cameras see (a tiny ring of cameras sees little of a room), so only a
    missing or poor image agreement lets the projection numbers warn.
    """
    g = scene.gaussians
    cams = scene.cameras
    out = {"warnings": []}
    if not cams:
        out["warnings"].append("no cameras: nothing to check")
        return out
    n = len(g)
    sample = np.random.default_rng(0).choice(n, min(n, 20000), replace=False)
    P = g.means[sample].astype(np.float64)
    counts = np.zeros(len(sample), int)
    for c in cams:
        counts += c.project(P)[1]
    out["projected"] = float((counts >= min(min_views, len(cams))).mean())
    st = scene_tensors(g)
    covs, corr = [], []
    for c in cams[:: max(1, len(cams) // n_views)][:n_views]:
        small = c.scaled(min(1.0, 160 / max(c.width, c.height)))
        r = render_view(st, small)
        covs.append(float(r.alphas.mean()))
        if scene.images_dir is not None:
            try:
                img = scene.load_image(small)
                a = img.mean(-1).reshape(-1).astype(np.float64)
                b = (r.colors.clamp(0, 1).numpy().mean(-1) * 255).reshape(-1)
                if a.std() > 1 and b.std() > 1:
                    corr.append(float(np.corrcoef(a, b)[0, 1]))
            except GaussDetError:
                pass
    out["coverage"] = float(np.mean(covs))
    if corr:
        out["image_agreement"] = float(np.mean(corr))
    med = float(np.median(np.linalg.norm(g.means - g.means.mean(0), axis=1)))
    cam_d = float(np.median([np.linalg.norm(c.center - g.means.mean(0)) for c in cams]))
    out["scene_radius_over_camera_distance"] = med / max(cam_d, 1e-9)
    aligned = out.get("image_agreement", 0.0) >= AGREEMENT_OK
    if aligned:
        pass
    elif out["projected"] < 0.05:
        out["warnings"].append("almost no Gaussian projects into the cameras: the cameras are probably in another "
                               "world frame (nerfstudio: give dataparser_transforms.json; gsplat: normalised frame)")
    elif out["projected"] < 0.4 or out["coverage"] < 0.05:
        ratio = out["scene_radius_over_camera_distance"]
        cause = "wrong scale (Gaussians far larger than the camera rig)" if ratio > 3 else (
            "wrong scale (Gaussians far smaller than the camera rig)" if ratio < 0.02 else "wrong world frame")
        out["warnings"].append(f"few Gaussians are seen by the cameras ({out['projected']:.0%}, coverage "
                               f"{out['coverage']:.0%}): likely {cause}")
    if corr and out.get("image_agreement", 1.0) < 0.2:
        out["warnings"].append(f"renders do not look like the images (correlation {out['image_agreement']:.2f}): "
                               "wrong image folder, image order or downscale factor")
    return out
