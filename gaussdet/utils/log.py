"""The package's messages: one ``gaussdet`` logger.

Progress lines ("group repair (level s): 17 -> 17 groups", detector banners) are INFO:
silent in a library caller until it configures logging. Warnings that change results
(misaligned cameras, dropped boxes, simulated sources, damaged artifacts) are WARNING:
with no logging configured Python prints them to stderr, so they stay visible. The
command line shows both on stdout as before (:func:`cli_handler`); progress bars stay tqdm.

Stages that take a ``log`` callable (``Pipeline(log=...)``, ``RunStore(log=...)``) send
both kinds to it instead, warnings prefixed with ``"warning: "``.
"""

from __future__ import annotations

import logging
import sys
from typing import Callable

from tqdm import tqdm

logger = logging.getLogger("gaussdet")

Log = Callable[[str], None]


class Messages:
    """Where one stage's messages go: ``info(msg)`` and ``warning(msg)``."""

    def __init__(self, log: Log | None = None):
        self.log = log

    def info(self, msg: str) -> None:
        if self.log is None:
            logger.info(msg)
        else:
            self.log(msg)

    def warning(self, msg: str) -> None:
        if self.log is None:
            logger.warning(msg)
        else:
            self.log(f"warning: {msg}")


class _CLIFormatter(logging.Formatter):
    def format(self, record: logging.LogRecord) -> str:
        msg = record.getMessage()
        if getattr(record, "notice", False):  # a notice the user waits for (the kernel compile), not a warning
            return msg
        return f"warning: {msg}" if record.levelno >= logging.WARNING else msg


class _CLIHandler(logging.Handler):
    """Writes to whatever ``sys.stdout`` is at the time (tests capture it), through
    ``tqdm.write`` so a message printed while a progress bar runs gets a line of its own."""

    def __init__(self):
        super().__init__()
        self.setFormatter(_CLIFormatter())

    def emit(self, record: logging.LogRecord) -> None:
        try:
            tqdm.write(self.format(record), file=sys.stdout)
            sys.stdout.flush()
        except Exception:  # noqa: BLE001 - logging must never raise
            self.handleError(record)


def cli_handler(level: int = logging.INFO) -> None:
    """Show the package's messages on stdout, as the command line always has (idempotent)."""
    if not any(isinstance(h, _CLIHandler) for h in logger.handlers):
        logger.addHandler(_CLIHandler())
    logger.setLevel(level)
    logger.propagate = False
