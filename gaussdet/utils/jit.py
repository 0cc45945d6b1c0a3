"""Where the package's compiled CPU kernels (numba) are cached.

``$NUMBA_CACHE_DIR`` when set (numba's own rule), else a user cache folder rather than
the package's ``__pycache__``: one folder for every kernel of the package, which the
compile notice names, and a read-only install (a system site-packages, a container
image) compiles once, not on every run. numba picks a function's cache folder when it is
decorated, so :func:`njit` sets it only while it decorates (other numba users keep
their setting). :func:`announce_compile` says so in one line before a compile the user
waits for.

:func:`run_blocks` runs a ``nogil`` kernel on blocks of rows from a few threads: the
training's per-row kernels, where ``parallel=True`` would cost seconds of compile for a
loop that needs no more than a split.
"""

from __future__ import annotations

import concurrent.futures
import os
import threading

import numba as nb

from gaussdet.utils.log import logger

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


_ANNOUNCED: set[str] = set()


def announce_compile(what: str, kernels: dict, seconds: dict[str, float]) -> None:
    """One line before a compile the user waits for: once per ``what`` and process, only
    when some of ``kernels`` (name -> numba dispatcher) are neither compiled here nor in
    the on-disk cache. seconds: name -> what it takes to compile on first use (1 s for a
    name it lacks), the estimate the line gives."""
    if what in _ANNOUNCED:
        return
    _ANNOUNCED.add(what)
    todo = [n for n, k in kernels.items() if not kernel_cached(k)]
    if todo:
        secs = max(1, round(sum(seconds.get(n, 1.0) for n in todo)))
        logger.warning(f"compiling {what} (first use, about {secs} s; cached after in {kernel_cache_dir()})",
                       extra={"notice": True})


def kernel_cached(dispatcher) -> bool:
    """Whether a numba kernel will run without compiling: compiled in this process, or
    its on-disk cache index holds an entry for this CPU (numba's own index, read through
    its cache object; on a numba whose internals differ, assume cached and stay quiet)."""
    if dispatcher.signatures:
        return True
    try:
        index = dispatcher._cache._cache_file._load_index()
        magic = dispatcher.targetctx.codegen().magic_tuple()
        return any(key[1] == magic for key in index)
    except Exception:  # noqa: BLE001 - private numba API: never fail a run over a notice
        return True


_POOL: concurrent.futures.ThreadPoolExecutor | None = None
_POOL_PID = -1
_POOL_LOCK = threading.Lock()


def row_blocks(n: int, threads: int, min_rows: int = 16384) -> list[tuple[int, int]]:
    """[0, n) cut into at most ``threads`` contiguous blocks of at least ``min_rows``
    rows (one block when n is small: a thread costs more than it saves there)."""
    k = max(1, min(threads, n // max(min_rows, 1)))
    cuts = [n * i // k for i in range(k + 1)]
    return list(zip(cuts[:-1], cuts[1:]))


def run_blocks(kernel, blocks: list[tuple], threads: int) -> None:
    """``kernel(*args)`` for each ``args`` of ``blocks`` at once, on a pool of ``threads``
    threads (the kernels are ``nogil``: they run in parallel). Each call writes only its
    own rows, so the result is the same whatever the threads."""
    if len(blocks) <= 1 or threads <= 1:
        for args in blocks:
            kernel(*args)
        return
    pool = _pool(threads)
    for f in [pool.submit(kernel, *args) for args in blocks]:
        f.result()


def _pool(threads: int) -> concurrent.futures.ThreadPoolExecutor:
    """One pool a process, grown to the largest count asked for; made anew in a forked
    child (the parent's threads do not exist there)."""
    global _POOL, _POOL_PID
    with _POOL_LOCK:
        if _POOL is None or _POOL_PID != os.getpid() or _POOL._max_workers < threads:
            _POOL = concurrent.futures.ThreadPoolExecutor(threads, thread_name_prefix="gaussdet-kernel")
            _POOL_PID = os.getpid()
        return _POOL
