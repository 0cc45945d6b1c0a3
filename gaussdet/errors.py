"""User-facing errors.

Every problem caused by the user's input (a bad file, a wrong option) is raised as
:class:`GaussDetError` with a one-line message that names the file and the problem.
The command line prints that line and exits with status 2, without a traceback.
"""

from __future__ import annotations

import contextlib
import os
import zipfile


class GaussDetError(Exception):
    """An error caused by input, reported to the user in one line."""

    def __init__(self, message: str, path: str | os.PathLike | None = None):
        self.path = None if path is None else os.fspath(path)
        full = f"{self.path}: {message}" if self.path is not None else message
        # One line, whatever the underlying library said.
        super().__init__(" ".join(str(full).split()))


@contextlib.contextmanager
def about(path: str | os.PathLike | None):
    """Inside, a GaussDetError that names no file is said of ``path`` (the input the work
    is on: a views stage refusing a splat names the splat)."""
    try:
        yield
    except GaussDetError as e:
        if e.path is None and path is not None:
            raise GaussDetError(str(e), path) from None
        raise


class ConfigError(GaussDetError, ValueError):
    """An invalid configuration value (also a ``ValueError`` for Python callers)."""


# What reading a damaged or foreign file (.npz, .npy, .json) can raise.
READ_ERRORS = (OSError, ValueError, KeyError, TypeError, EOFError, zipfile.BadZipFile)
