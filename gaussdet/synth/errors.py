"""Detector errors that persist across views, as a real model's do (#39).

The simulated detectors of :mod:`gaussdet.synth.sources` draw every error afresh in every
view, so aggregating over views cancels them. A real detector misses the same occluded or
small object from similar viewpoints, confuses the same look-alikes, and a VLM that misreads
"the large teapot" misreads it from most viewpoints. :class:`CorrelatedErrors` holds the
parameters of errors made that way; a scene made with ``gaussdet synth --errors correlated``
records them in ``gt/scene.json`` (``errors``), and a scene without that key keeps the
independent errors it was measured with.

Each error is a logistic draw whose logit is a base rate plus terms that do not change from
view to view, or change smoothly with the viewing direction:

- a persistent offset per object (or per object and prompt), drawn from the scene's seed and
  the object, never from the view;
- a smooth function of the direction from the object to the camera: random Fourier features
  of a Gaussian kernel over directions, so two views ``view_scale`` radians apart are
  correlated by about exp(-1/2), and views far apart are independent;
- for misses, how small and how hidden the object is in the view.

The error happens where that logit plus the view's own logistic noise, scaled by
``independent``, is above 0 (at ``independent`` 1, a uniform draw against the logit's
probability): the smaller it is, the more nearby views share their errors, while views from
the other side of the table keep their own.
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass

import numpy as np

FEATURES = 16  # random Fourier features of the viewpoint term


@dataclass(frozen=True)
class CorrelatedErrors:
    """Parameters of errors that persist across views (every one a logit offset or a share).

    Chosen, not yet calibrated against the paper's own ablations (#39; a first look in
    docs/benchmarks.md); a scene records the values it uses in gt/scene.json."""

    hardness: float = 1.2  # std of an object's persistent miss logit
    view_smooth: float = 1.0  # std of the smooth viewpoint term (every kind of error)
    view_scale: float = 0.5  # radians: views closer than this share their errors
    small_pixels: float = 400.0  # fewer visible pixels than this raise the miss logit by log(small / pixels)
    hidden: float = 2.5  # miss logit added per unit of hidden share (1 - visible / projected area)
    lookalike: float = 0.12  # base probability an object is boxed for a look-alike category's prompt
    lookalike_spread: float = 1.5  # std of the persistent (object, prompt) logit of that
    misread: float = 0.35  # share of sentences the referring detector misreads for good
    misread_views: float = 0.8  # where it sees a misread sentence's distractor, it boxes it this often
    hallucinating: float = 0.5  # share of an absent category's look-alike objects that draw its false boxes
    independent: float = 0.4  # scale of each view's own logistic noise on every logit (1: a fresh draw a view)


def logit(p: float) -> float:
    p = min(max(p, 1e-6), 1 - 1e-6)
    return float(np.log(p / (1 - p)))


def _stream(seed: int, key: tuple, tag: int) -> np.random.Generator:
    """The generator of ``key`` (ints as they are, anything else by its CRC-32) under the
    scene's seed; ``tag`` keeps the kinds of draw apart."""
    return np.random.default_rng([seed] + [k if isinstance(k, int) else zlib.crc32(str(k).encode()) for k in key]
                                 + [tag])


def persistent(seed: int, *key) -> float:
    """A standard normal fixed by the scene's seed and ``key`` (an instance, a prompt...),
    the same in every view."""
    return float(_stream(seed, key, 11).standard_normal())


def persistent_share(seed: int, *key) -> float:
    """A uniform in [0, 1) fixed by the scene's seed and ``key``: a decision made once for
    every view (whether a sentence is misread, which object stands in for it)."""
    return float(_stream(seed, key, 19).random())


def view_term(errors: CorrelatedErrors, seed: int, key: tuple, direction: np.ndarray) -> float:
    """The smooth viewpoint term of ``key`` (an object, or an object and a prompt) seen along
    ``direction`` (unit, object to camera): std ``view_smooth``, correlation
    exp(-|d1 - d2|^2 / 2 view_scale^2) between two directions."""
    rng = _stream(seed, key, 13)
    omega = rng.standard_normal((FEATURES, 3)) / errors.view_scale
    phase = rng.uniform(0, 2 * np.pi, FEATURES)
    return float(errors.view_smooth * np.sqrt(2.0 / FEATURES) * np.cos(omega @ direction + phase).sum())


def direction(cam, position) -> np.ndarray:
    """Unit vector from ``position`` to the camera's centre."""
    d = cam.center - np.asarray(position, np.float64)
    return d / max(float(np.linalg.norm(d)), 1e-12)


def hidden_share(cam, obj: dict, pixels: int) -> float:
    """How much of an object the view does not see: 1 - visible pixels over the area its
    footprint (radius, height in gt/scene.json) projects to; 0 when the scene does not say."""
    r, h = obj.get("radius"), obj.get("height")
    if not r or not h:
        return 0.0
    centre = np.asarray(obj["position"], np.float64) + [0, 0, h / 2]
    pc = cam.viewmat[:3, :3] @ centre + cam.viewmat[:3, 3]
    if pc[2] <= 1e-6:
        return 0.0
    d = direction(cam, centre)
    side, top = 2 * r * h * np.sqrt(max(0.0, 1 - d[2] ** 2)), np.pi * r * r * abs(d[2])
    area = (side + top) * (cam.K[0, 0] / pc[2]) * (cam.K[1, 1] / pc[2])
    return float(np.clip(1 - pixels / max(area, 1.0), 0.0, 1.0))


def miss_logit(errors: CorrelatedErrors, base: float, seed: int, cam, obj: dict, pixels: int) -> float:
    """The logit that the detector misses ``obj`` in ``cam`` where it shows ``pixels`` pixels."""
    x = logit(base) + errors.hardness * persistent(seed, "miss", obj["instance"])
    x += view_term(errors, seed, ("miss", obj["instance"]), direction(cam, obj["position"]))
    x += max(0.0, float(np.log(errors.small_pixels / max(pixels, 1))))
    x += errors.hidden * hidden_share(cam, obj, pixels)
    return x


def lookalike_logit(errors: CorrelatedErrors, seed: int, cam, obj: dict, prompt: str) -> float:
    """The logit that ``obj`` (of a look-alike category) is boxed when ``prompt`` is asked."""
    x = logit(errors.lookalike) + errors.lookalike_spread * persistent(seed, "lookalike", obj["instance"], prompt)
    x += view_term(errors, seed, ("lookalike", obj["instance"], prompt), direction(cam, obj["position"]))
    return x


def happens(errors: CorrelatedErrors, x: float, seed: int, cam_name: str, *key) -> bool:
    """Whether an error of logit ``x`` happens in the view ``cam_name``: ``x`` plus the view's
    own logistic noise (scale ``independent``, drawn for ``key``) above 0."""
    u = float(_stream(seed, (zlib.crc32(cam_name.encode()), *key), 17).random())
    return x + errors.independent * logit(u) > 0
