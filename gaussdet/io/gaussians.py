"""Gaussians as trained scenes store them, and the INRIA 3DGS PLY format.

The container keeps the *stored* (pre-activation) values, exactly as the PLY has
them, so a scene read and written again is byte-for-byte the same data; the
activated values the renderer needs are properties:

* ``opacities = sigmoid(opacity_logits)``
* ``scales = exp(log_scales)``
* ``quats = normalize(quats_raw)``  (w, x, y, z)
* colour from SH: ``rgb = 0.5 + sum_k Y_k(dir) * sh[:, k]`` with ``sh[:, 0] = f_dc``.
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from plyfile import PlyData, PlyElement, PlyHeaderParseError

from gaussdet.errors import GaussDetError
from gaussdet.utils.atomic import atomic_path

SH_C0 = 0.28209479177387814
# logit(1 - 1e-6): where opacity is 0 or 1 exactly (a format's end codes, or a converter's
# +-inf logit) the logit is clamped here, as splat-transform does
OPACITY_EPS = 1e-6
MAX_OPACITY_LOGIT = float(np.log((1 - OPACITY_EPS) / OPACITY_EPS))
# A log scale past this is infinite once activated in float32 (e^88.7); trained scenes stay
# below +10, so such a value is damage, refused with the NaN and Inf ones.
MAX_LOG_SCALE = 80.0
# f_rest count -> SH degree (3 channels * ((d+1)^2 - 1) coefficients)
_REST_TO_DEGREE = {0: 0, 9: 1, 24: 2, 45: 3}
_CORE = ["x", "y", "z", "opacity", "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"]


def rgb_to_sh(rgb: np.ndarray) -> np.ndarray:
    return (np.asarray(rgb) - 0.5) / SH_C0


def sh_to_rgb(sh_dc: np.ndarray) -> np.ndarray:
    return np.asarray(sh_dc) * SH_C0 + 0.5


@dataclass
class GaussianModel:
    """A set of N Gaussians in stored (pre-activation) form.

    Attributes:
        means: [N, 3] float32 world positions.
        log_scales: [N, 3] float32, ``scale = exp(log_scale)``.
        quats_raw: [N, 4] float32 unnormalized quaternions (w, x, y, z).
        opacity_logits: [N] float32, ``opacity = sigmoid(logit)``.
        sh: [N, K, 3] float32 SH coefficients, K = (degree + 1)^2; ``sh[:, 0]`` is ``f_dc``.
        normals: [N, 3] float32 or None.
        extra: per-Gaussian properties the PLY carries beyond 3DGS (LaGa's ``mask``,
            OpenGaussian's ``ins_feat_*``, ``red green blue``...), name -> [N] array.
    """

    means: np.ndarray
    log_scales: np.ndarray
    quats_raw: np.ndarray
    opacity_logits: np.ndarray
    sh: np.ndarray
    normals: np.ndarray | None = None
    extra: dict[str, np.ndarray] = field(default_factory=dict)

    def __post_init__(self) -> None:
        n = len(self.means)
        shapes = {
            "means": (self.means, (n, 3)),
            "log_scales": (self.log_scales, (n, 3)),
            "quats_raw": (self.quats_raw, (n, 4)),
            "opacity_logits": (self.opacity_logits, (n,)),
        }
        for name, (arr, shape) in shapes.items():
            if arr.shape != shape:
                raise ValueError(f"{name} has shape {arr.shape}, expected {shape}")
        if self.sh.ndim != 3 or self.sh.shape[0] != n or self.sh.shape[2] != 3:
            raise ValueError(f"sh has shape {self.sh.shape}, expected [N, K, 3]")
        if self.sh.shape[1] not in (1, 4, 9, 16):
            raise ValueError(f"sh has {self.sh.shape[1]} coefficients; expected 1, 4, 9 or 16")

    # -- construction -----------------------------------------------------------------
    @classmethod
    def from_activated(
        cls,
        means: np.ndarray,
        scales: np.ndarray,
        quats: np.ndarray,
        opacities: np.ndarray,
        rgb: np.ndarray | None = None,
        sh: np.ndarray | None = None,
        extra: dict[str, np.ndarray] | None = None,
    ) -> "GaussianModel":
        """Build from render-space values (linear scales, opacities in (0, 1), RGB or SH)."""
        means = np.asarray(means, np.float32)
        op = np.clip(np.asarray(opacities, np.float64), 1e-7, 1 - 1e-7)
        if sh is None:
            if rgb is None:
                raise ValueError("give rgb or sh")
            sh = rgb_to_sh(np.asarray(rgb, np.float64))[:, None, :]
        return cls(
            means=means,
            log_scales=np.log(np.asarray(scales, np.float64)).astype(np.float32),
            quats_raw=np.asarray(quats, np.float32),
            opacity_logits=np.log(op / (1 - op)).astype(np.float32),
            sh=np.asarray(sh, np.float32),
            extra=dict(extra or {}),
        )

    # -- activated views --------------------------------------------------------------
    def __len__(self) -> int:
        return len(self.means)

    @property
    def sh_degree(self) -> int:
        return int(round(np.sqrt(self.sh.shape[1]))) - 1

    @property
    def opacities(self) -> np.ndarray:
        return (1.0 / (1.0 + np.exp(-self.opacity_logits.astype(np.float64)))).astype(np.float32)

    @property
    def scales(self) -> np.ndarray:
        return np.exp(self.log_scales)

    @property
    def quats(self) -> np.ndarray:
        q = self.quats_raw.astype(np.float64)
        return (q / np.maximum(np.linalg.norm(q, axis=1, keepdims=True), 1e-12)).astype(np.float32)

    @property
    def rgb_dc(self) -> np.ndarray:
        """[N, 3] base colour (SH degree 0 only), clamped to [0, 1]."""
        return np.clip(sh_to_rgb(self.sh[:, 0]), 0.0, 1.0).astype(np.float32)

    def subset(self, index: np.ndarray) -> "GaussianModel":
        """The Gaussians selected by a boolean mask or an index array, same layout."""
        idx = np.asarray(index)
        return GaussianModel(
            means=self.means[idx],
            log_scales=self.log_scales[idx],
            quats_raw=self.quats_raw[idx],
            opacity_logits=self.opacity_logits[idx],
            sh=self.sh[idx],
            normals=None if self.normals is None else self.normals[idx],
            extra={k: v[idx] for k, v in self.extra.items()},
        )

    def checked(self, path, drop_invalid: bool = False, what: str = "Gaussians") -> "GaussianModel":
        """This model as a loader hands it on: +-inf opacity logits (fully opaque or fully
        transparent, as some converters write them) clamped to +-``MAX_OPACITY_LOGIT``;
        any other NaN or Inf a one-line error naming ``path``, unless ``drop_invalid``
        (then those Gaussians are dropped)."""
        inf = np.isinf(self.opacity_logits)
        if inf.any():
            self.opacity_logits = np.where(inf, np.sign(self.opacity_logits) * MAX_OPACITY_LOGIT,
                                           self.opacity_logits).astype(self.opacity_logits.dtype)
        bad = self.invalid_mask()
        if not bad.any():
            return self
        if not drop_invalid:
            raise GaussDetError(f"{int(bad.sum())} of {len(self)} {what} have NaN or Inf values, or a log scale "
                                f"above {MAX_LOG_SCALE:g} (use --drop-invalid to drop them)", path)
        return self.subset(~bad)

    def invalid_mask(self) -> np.ndarray:
        """[N] bool, True where any stored value is NaN or Inf, or a log scale would be
        infinite once activated (above :data:`MAX_LOG_SCALE`)."""
        bad = ~np.isfinite(self.means).all(1)
        bad |= ~(np.isfinite(self.log_scales) & (self.log_scales <= MAX_LOG_SCALE)).all(1)
        bad |= ~np.isfinite(self.quats_raw).all(1)
        bad |= ~np.isfinite(self.opacity_logits)
        bad |= ~np.isfinite(self.sh.reshape(len(self), -1)).all(1)
        return bad

    def extra_block(self, prefix: str) -> np.ndarray | None:
        """Stack extra properties named ``prefix<i>`` (sorted by i) into [N, D], or None."""
        pat = re.compile(re.escape(prefix) + r"(\d+)$")
        found = sorted((int(m.group(1)), k) for k in self.extra if (m := pat.match(k)))
        if not found:
            return None
        return np.stack([self.extra[k] for _, k in found], axis=1)


# ---------------------------------------------------------------------------------------
# PLY
# ---------------------------------------------------------------------------------------
def read_ply(path: str | os.PathLike, drop_invalid: bool = False) -> GaussianModel:
    """Read an INRIA-layout 3DGS PLY by property name.

    Tolerates any property order and extra properties (kept in ``extra``); infers the
    SH degree from the number of ``f_rest_*`` properties (channel-major layout).
    Rows with NaN/Inf are an error unless ``drop_invalid`` (then they are dropped).
    """
    path = Path(path)
    if not path.is_file():
        raise GaussDetError("file not found", path)
    try:
        ply = PlyData.read(str(path))
    except (PlyHeaderParseError, ValueError, EOFError, OSError, IndexError, KeyError) as e:
        raise GaussDetError(f"not a readable PLY file ({type(e).__name__}: {e})", path) from None
    except Exception as e:  # plyfile raises a variety of errors on truncated data
        raise GaussDetError(f"not a readable PLY file ({type(e).__name__}: {e})", path) from None
    _check_ply_size(path, ply)
    if "vertex" not in [el.name for el in ply.elements]:
        raise GaussDetError("PLY has no 'vertex' element", path)
    v = ply["vertex"].data
    names = list(v.dtype.names or [])
    missing = [p for p in _CORE + ["f_dc_0", "f_dc_1", "f_dc_2"] if p not in names]
    if missing:
        raise GaussDetError(f"not a 3DGS PLY: missing properties {', '.join(missing)}", path)
    n = len(v)
    if n == 0:
        raise GaussDetError("PLY has no Gaussians", path)

    def col(name: str) -> np.ndarray:
        return np.asarray(v[name], dtype=np.float32)

    rest_names = sorted((p for p in names if re.fullmatch(r"f_rest_\d+", p)), key=lambda s: int(s[7:]))
    if len(rest_names) not in _REST_TO_DEGREE:
        raise GaussDetError(
            f"{len(rest_names)} f_rest properties; expected 0, 9, 24 or 45 (SH degree 0-3)", path
        )
    if [int(s[7:]) for s in rest_names] != list(range(len(rest_names))):
        raise GaussDetError("f_rest properties are not numbered 0..n-1", path)
    k_rest = len(rest_names) // 3
    sh = np.zeros((n, 1 + k_rest, 3), np.float32)
    sh[:, 0] = np.stack([col(f"f_dc_{i}") for i in range(3)], 1)
    if k_rest:
        rest = np.stack([col(p) for p in rest_names], 1).reshape(n, 3, k_rest)  # channel-major
        sh[:, 1:] = rest.transpose(0, 2, 1)
    normals = np.stack([col(p) for p in ("nx", "ny", "nz")], 1) if all(p in names for p in ("nx", "ny", "nz")) else None
    known = set(_CORE) | {"f_dc_0", "f_dc_1", "f_dc_2", "nx", "ny", "nz"} | set(rest_names)
    extra = {p: np.asarray(v[p]) for p in names if p not in known}
    model = GaussianModel(
        means=np.stack([col("x"), col("y"), col("z")], 1),
        log_scales=np.stack([col(f"scale_{i}") for i in range(3)], 1),
        quats_raw=np.stack([col(f"rot_{i}") for i in range(4)], 1),
        opacity_logits=col("opacity"),
        sh=sh,
        normals=normals,
        extra=extra,
    )
    return model.checked(path, drop_invalid)


def _check_ply_size(path: Path, ply) -> None:
    """A binary PLY must end where its header says: more bytes mean the header's vertex
    count disagrees with the data (a truncated or appended write), and reading on would
    silently give wrong Gaussians."""
    if ply.text or any(p.__class__.__name__ == "PlyListProperty" for el in ply.elements for p in el.properties):
        return  # ASCII or list properties: the size is not fixed by the header
    with open(path, "rb") as f:
        head = f.read(1 << 16)
    end = head.find(b"end_header")
    if end < 0:
        return
    nl = head.find(b"\n", end)
    header_len = nl + 1 if nl >= 0 else len(head)
    expected = header_len + sum(el.count * el.data.dtype.itemsize for el in ply.elements)
    size = path.stat().st_size
    if size != expected:
        raise GaussDetError(f"the header declares {expected - header_len} bytes of data but the file has "
                            f"{size - header_len} (vertex count disagrees with the data size)", path)


def ply_dtype(model: GaussianModel, with_normals: bool = True) -> list[tuple[str, str]]:
    k_rest = model.sh.shape[1] - 1
    props = [("x", "f4"), ("y", "f4"), ("z", "f4")]
    if with_normals:
        props += [("nx", "f4"), ("ny", "f4"), ("nz", "f4")]
    props += [(f"f_dc_{i}", "f4") for i in range(3)]
    props += [(f"f_rest_{i}", "f4") for i in range(3 * k_rest)]
    props += [("opacity", "f4")] + [(f"scale_{i}", "f4") for i in range(3)] + [(f"rot_{i}", "f4") for i in range(4)]
    for name, arr in model.extra.items():
        props.append((name, np.asarray(arr).dtype.str.lstrip("<>|=")))
    return props


def write_ply(path: str | os.PathLike, model: GaussianModel, with_normals: bool = True) -> None:
    """Write the INRIA 3DGS layout (binary little-endian), atomically.

    Opens in any 3DGS viewer (SuperSplat, the INRIA SIBR viewer, gsplat). Extra
    properties are appended after ``rot_3``.
    """

    n = len(model)
    arr = np.empty(n, dtype=ply_dtype(model, with_normals))
    arr["x"], arr["y"], arr["z"] = model.means.T
    if with_normals:
        nrm = model.normals if model.normals is not None else np.zeros((n, 3), np.float32)
        arr["nx"], arr["ny"], arr["nz"] = nrm.T
    for i in range(3):
        arr[f"f_dc_{i}"] = model.sh[:, 0, i]
    k_rest = model.sh.shape[1] - 1
    if k_rest:
        rest = model.sh[:, 1:].transpose(0, 2, 1).reshape(n, 3 * k_rest)  # channel-major
        for i in range(3 * k_rest):
            arr[f"f_rest_{i}"] = rest[:, i]
    arr["opacity"] = model.opacity_logits
    for i in range(3):
        arr[f"scale_{i}"] = model.log_scales[:, i]
    for i in range(4):
        arr[f"rot_{i}"] = model.quats_raw[:, i]
    for name, val in model.extra.items():
        arr[name] = val
    with atomic_path(path) as tmp:
        PlyData([PlyElement.describe(arr, "vertex")], byte_order="<").write(str(tmp))
