"""Atomic file writes: a file is either absent or complete, never half-written.

Each writer writes to a temporary file in the destination folder and renames it
into place (``os.replace`` is atomic on POSIX and Windows), so an interrupted run
never leaves a truncated artifact that a later run would trust.
"""

from __future__ import annotations

import contextlib
import errno
import io
import json
import os
import tempfile
from pathlib import Path
from typing import Any, Iterator

import numpy as np
from PIL import Image

from gaussdet.errors import GaussDetError


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike, suffix: str | None = None) -> Iterator[Path]:
    """Yield a temporary path next to ``path``; on success rename it onto ``path``.

    A write that fails (a full disk, a file-size limit, a name too long, no permission)
    raises one :class:`GaussDetError` naming ``path`` and leaves no partial file."""
    path = Path(path)
    sfx = suffix if suffix is not None else path.suffix
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name[:40]}.", suffix=f".tmp{sfx}", dir=path.parent)
    except OSError as e:
        raise GaussDetError(f"cannot write ({_why(e)})", path) from None
    os.close(fd)
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp, 0o666 & ~umask)  # mkstemp makes 0600; artifacts are ordinary files
    tmp_path = Path(tmp)
    try:
        yield tmp_path
        os.replace(tmp_path, path)
    except OSError as e:
        raise GaussDetError(f"cannot write ({_why(e)})", path) from None
    finally:
        if tmp_path.exists():
            tmp_path.unlink()


def write_bytes(path: str | os.PathLike, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically (see :func:`atomic_path`)."""
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())


def _why(e: OSError) -> str:
    if e.errno == errno.ENOSPC:
        return "the disk is full"
    if e.errno == errno.EFBIG:
        return "file size limit exceeded"
    if e.errno == errno.ENAMETOOLONG:
        return "file name too long"
    return e.strerror or type(e).__name__


def write_text(path: str | os.PathLike, text: str) -> None:
    write_bytes(path, text.encode("utf-8"))


def write_json(path: str | os.PathLike, obj: Any, indent: int | None = 2) -> None:
    write_text(path, json.dumps(obj, indent=indent, sort_keys=False) + "\n")


def save_npy(path: str | os.PathLike, array: np.ndarray) -> None:
    buf = io.BytesIO()
    np.save(buf, np.asarray(array), allow_pickle=False)
    write_bytes(path, buf.getvalue())


def save_npz(path: str | os.PathLike, **arrays: np.ndarray) -> None:
    buf = io.BytesIO()
    np.savez(buf, **{k: np.asarray(v) for k, v in arrays.items()})
    write_bytes(path, buf.getvalue())


def save_png(path: str | os.PathLike, image: np.ndarray) -> None:
    """Save a uint8 (H, W) or (H, W, 3|4) array as PNG, atomically.

    PNG is written without timestamps, so equal arrays give equal bytes.
    """

    buf = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(image)).save(buf, format="PNG")
    write_bytes(path, buf.getvalue())
