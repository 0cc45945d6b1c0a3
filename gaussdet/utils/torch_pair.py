"""torch and torchvision must come as a pair: torchvision 0.(m+15) is built for torch 2.m
(0.28 for 2.13, 0.29 for 2.14), and PyPI's torchvision wheels are CUDA builds that do not
import beside a CPU-only torch wheel. ``constraints/torch-*.txt`` pin the pairs we test."""

from __future__ import annotations

import importlib.metadata as md
import re

# torchvision minor = torch minor + 15 since torch 2.0 / torchvision 0.15.
_OFFSET = 15


def paired_torchvision(torch_version: str) -> str | None:
    """``"2.14.1+cpu"`` -> ``"0.29"``: the torchvision series built for that torch."""
    m = re.match(r"(\d+)\.(\d+)", torch_version)
    if not m or int(m.group(1)) != 2:
        return None
    return f"0.{int(m.group(2)) + _OFFSET}"


def pair_problem(torch_version: str | None = None, torchvision_version: str | None = None) -> str | None:
    """One line saying why the installed torch and torchvision are not a pair, or None.
    Versions default to the installed distributions (no import: a mismatched torchvision
    fails at import time, which is exactly what this explains)."""
    try:
        tv = torchvision_version or md.version("torchvision")
    except md.PackageNotFoundError:
        return None
    try:
        tt = torch_version or md.version("torch")
    except md.PackageNotFoundError:
        return None
    want = paired_torchvision(tt)
    got = re.match(r"(\d+\.\d+)", tv)
    if want is None or got is None or got.group(1) == want:
        if "+cpu" in tt and "+cpu" not in tv:
            return (f"torch {tt} is the CPU-only build but torchvision {tv} is PyPI's CUDA build, which does not "
                    f"import beside it: install them as a pair (pip install -c constraints/torch-2.14.txt torch "
                    f"torchvision, or the CPU pair from PyTorch's index)")
        return None
    return (f"torchvision {tv} is not built for torch {tt} (that needs torchvision {want}.*): install them as a "
            f"pair, e.g. pip install -c constraints/torch-2.14.txt torch torchvision")
