"""Where the package's compiled CPU kernels (numba) are cached.

``$NUMBA_CACHE_DIR`` when set (numba's own rule), else a user cache folder rather than
the package's ``__pycache__``: one folder for every kernel of the package, which the
compile notice names, and a read-only install (a system site-packages, a container
image) compiles once, not on every run. numba picks a function's cache folder when it is
decorated, so :func:`njit` sets it only while it decorates (other numba users keep
their setting).
"""

from __future__ import annotations

import os

import numba as nb

_NUMBA_CACHE_DIR = nb.config.CACHE_DIR  # $NUMBA_CACHE_DIR at import, or ''


def kernel_cache_dir() -> str:
    """The folder the kernels are cached in (``$NUMBA_CACHE_DIR``, else
    ``$XDG_CACHE_HOME/gaussdet/numba``, default ``~/.cache/gaussdet/numba``)."""
    if _NUMBA_CACHE_DIR:
        return _NUMBA_CACHE_DIR
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return os.path.join(base, "gaussdet", "numba")


def njit(**options):
    """``numba.njit(cache=True, **options)``, cached in :func:`kernel_cache_dir`."""

    def decorate(fn):
        before = nb.config.CACHE_DIR
        nb.config.CACHE_DIR = kernel_cache_dir()
        try:
            return nb.njit(cache=True, **options)(fn)
        finally:
            nb.config.CACHE_DIR = before

    return decorate
