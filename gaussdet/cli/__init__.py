"""The ``gaussdet`` command line: a thin layer over the package.

Every command builds its configuration once from the arguments and hands it to the
package (``open_scene``, ``Pipeline``, ...); each command's module registers its parser
beside its handler (:mod:`~gaussdet.cli.scene`, :mod:`~gaussdet.cli.stages`,
:mod:`~gaussdet.cli.run`, :mod:`~gaussdet.cli.answers`), and the options several commands
share are defined once in :mod:`~gaussdet.cli.options`. Parsing and ``--help`` import
nothing heavy (no torch, numpy, scikit-learn or numba): each command imports what it
uses when it runs. Every user-facing error is one line on stderr and exit status 2
(see errors.py).
"""

from __future__ import annotations

import signal
import sys

from gaussdet import __version__
from gaussdet.cli import answers, run, scene, stages
from gaussdet.cli.options import DETECTOR_NAMES, SEGMENT_FORMATS, SYNTH_PRESETS, UP_CHOICES, Help, Parser
from gaussdet.cli.run import run_config
from gaussdet.errors import GaussDetError

__all__ = ["DETECTOR_NAMES", "SEGMENT_FORMATS", "SYNTH_PRESETS", "UP_CHOICES", "build_parser", "main", "run_config"]


def build_parser() -> Parser:
    ap = Parser(prog="gaussdet", description=__doc__.splitlines()[0], formatter_class=Help,
                epilog="start with:\n  gaussdet demo\n  gaussdet info output/garden")
    ap.add_argument("--version", action="version", version=f"gaussdet {__version__}")
    sub = ap.add_subparsers(dest="command", required=True)
    for commands in (scene, stages, run, answers):  # in the order of the help's list
        commands.register(sub)
    return ap


def _joined_values(argv: list[str]) -> list[str]:
    """``--up -y`` as ``--up=-y``: argparse takes a value that starts with '-' for an option."""
    out = list(argv)
    for i in range(len(out) - 1):
        if out[i] == "--up" and out[i + 1] in UP_CHOICES:
            out[i: i + 2] = [f"--up={out[i + 1]}", ""]
    return [a for a in out if a != ""]


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(_joined_values(sys.argv[1:] if argv is None else argv))
    from gaussdet.utils.log import cli_handler

    cli_handler()  # the package's messages on stdout, warnings prefixed, as the CLI has always shown them
    if hasattr(signal, "SIGXFSZ"):  # a file-size limit: the write fails with EFBIG and is reported
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
    try:
        return int(args.func(args) or 0)
    except GaussDetError as e:
        print(f"gaussdet: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("gaussdet: interrupted (finished artifacts are kept; run again to resume)", file=sys.stderr)
        return 130
    except BrokenPipeError:
        return 0


if __name__ == "__main__":
    sys.exit(main())
