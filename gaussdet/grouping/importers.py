"""Groupings made elsewhere, as ``Groups`` (then ``groups.npz``): VASD is plug-and-play.

* LaGa: ``contrastive_feature_point_cloud.ply`` (32-d ``f_*`` features) and
  ``multi_lvl_seg_scores.pth`` (list over levels of [N, K] scores; group = argmax).
* OpenGaussian: ``cluster_lang.npz`` (``leaf_ind`` per Gaussian; ``k1*k2`` = unassigned
  -> -1), or the code books (``leaf_code_book/kmeans_inds.bin``: MSB-first bit array,
  ceil(log2(N)) bits per Gaussian).
* A plain ``.npy`` of group ids.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import torch
from plyfile import PlyData

from gaussdet.errors import GaussDetError
from gaussdet.grouping.groups import Groups, load_groups


def load_given_groups(path: str | Path, num_gaussians: int | None = None) -> Groups:
    """``--groups``: a ``groups.npz`` or ``.npy`` file, or a LaGa or OpenGaussian model folder."""
    path = Path(path)
    if path.is_dir():
        if list(path.rglob("multi_lvl_seg_scores.pth")):
            return import_laga(path, num_gaussians)
        return import_opengaussian(path, num_gaussians)
    return load_groups(path, num_gaussians)


def _find(folder: Path, name: str) -> Path:
    hits = sorted(folder.rglob(name))
    if not hits:
        raise GaussDetError(f"no {name} found", folder)
    return hits[-1]  # the highest iteration folder sorts last


def import_laga(folder: str | Path, num_gaussians: int | None = None) -> Groups:
    folder = Path(folder)
    scores_p = _find(folder, "multi_lvl_seg_scores.pth")
    try:
        scores = torch.load(scores_p, map_location="cpu", weights_only=True)
    except Exception as e:  # torch raises many types on bad pickles
        raise GaussDetError(f"cannot load LaGa scores ({type(e).__name__}: {e})", scores_p) from None
    if isinstance(scores, torch.Tensor):
        scores = [scores]
    names = ["s", "m", "l"] if len(scores) == 3 else [str(i) for i in range(len(scores))]
    levels = {n: s.argmax(1).numpy().astype(np.int32) for n, s in zip(names, scores)}
    feats = None
    feat_ply = scores_p.parent / "contrastive_feature_point_cloud.ply"
    if feat_ply.is_file():
        m = read_ply_features(feat_ply)
        feats = m
    g = Groups(levels, features=feats, meta={"method": "imported-laga", "source": str(scores_p)})
    _check_n(g, num_gaussians, scores_p)
    return g


def read_ply_features(path: Path) -> np.ndarray:
    """LaGa's ``f_0 .. f_31`` (its own PLY names, not 3DGS's ``f_dc``/``f_rest``)."""

    v = PlyData.read(str(path))["vertex"].data
    names = sorted((p for p in v.dtype.names if p.startswith("f_") and p[2:].isdigit()), key=lambda s: int(s[2:]))
    if not names:
        raise GaussDetError("no f_<i> feature properties", path)
    return np.stack([np.asarray(v[p], np.float32) for p in names], 1)


def import_opengaussian(folder: str | Path, num_gaussians: int | None = None) -> Groups:
    folder = Path(folder)
    hits = sorted(folder.rglob("cluster_lang.npz"))
    if hits:
        z = np.load(hits[-1])
        key = "leaf_ind" if "leaf_ind" in z.files else "leaf_ind.npy"
        if key not in z.files:
            raise GaussDetError("cluster_lang.npz has no leaf_ind", hits[-1])
        leaf = z[key].astype(np.int64)
        n_leaves = len(z["leaf_feat"]) if "leaf_feat" in z.files else leaf.max()
        ids = np.where(leaf >= n_leaves, -1, leaf).astype(np.int32)  # k1*k2 = unassigned
        g = Groups({"0": ids}, meta={"method": "imported-opengaussian", "source": str(hits[-1])})
    else:
        inds = _find(folder, "kmeans_inds.bin")
        n = num_gaussians
        if n is None:
            raise GaussDetError("decoding OpenGaussian code books needs the scene's Gaussian count", inds)
        leaf = decode_code_book(inds, n)
        levels = {"0": leaf}
        root = inds.parent.parent / "root_code_book" / "kmeans_inds.bin"
        if root.is_file():
            levels = {"l": decode_code_book(root, n), "m": leaf}
        g = Groups(levels, meta={"method": "imported-opengaussian-codebook", "source": str(inds)})
    _check_n(g, num_gaussians, folder)
    return g


def decode_code_book(path: Path, n: int) -> np.ndarray:
    """OpenGaussian ``kmeans_inds.bin``: MSB-first bits, ceil(log2(n)) per Gaussian."""
    nbits = max(1, math.ceil(math.log2(n)))
    raw = np.unpackbits(np.frombuffer(Path(path).read_bytes(), np.uint8))  # MSB first
    if len(raw) < n * nbits:
        raise GaussDetError(f"code book too short: {len(raw)} bits for {n} Gaussians x {nbits}", path)
    bits = raw[: n * nbits].reshape(n, nbits).astype(np.int64)
    return (bits << np.arange(nbits - 1, -1, -1)).sum(1).astype(np.int32)


def import_npy(path: str | Path, num_gaussians: int | None = None) -> Groups:
    return load_groups(path, num_gaussians)


def _check_n(g: Groups, n, path) -> None:
    if n is not None and g.num_gaussians != n:
        raise GaussDetError(f"groups cover {g.num_gaussians} Gaussians but the scene has {n}", path)
