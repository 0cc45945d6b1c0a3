"""Shared helpers for the benchmark scripts (each prints one JSON object)."""

from __future__ import annotations

import json
import os
import platform
import sys
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
FIXTURES = Path(os.environ.get("GAUSSDET_FIXTURES", ROOT / "tests" / "data")).resolve()


def machine() -> dict:
    return {
        "python": platform.python_version(),
        "torch": torch.__version__,
        "threads": torch.get_num_threads(),
        "cpu_count": os.cpu_count(),
        "processor": platform.processor() or platform.machine(),
        "cpu": cpu(),
        "speed": speed(),
    }


def cpu() -> dict:
    """The CPU's model and widest vector unit (Linux: /proc/cpuinfo; elsewhere empty): the
    development machine is not always the same host, and float32 products on an AVX-512
    core and on an AVX2-only one differ by more than its minute-to-minute speed."""
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        return {}
    first = dict(line.split(":", 1) for line in text.split("\n\n")[0].splitlines() if ":" in line)
    first = {k.strip(): v.strip() for k, v in first.items()}
    flags = set(first.get("flags", "").split())
    isa = next((x for x in ("avx512f", "avx2", "avx", "sse4_2", "asimd") if x in flags), "")
    return {"model": first.get("model name", ""), "family": first.get("cpu family", ""),
            "model_number": first.get("model", ""), "vector": isa}


def matmul_gflops(product=torch.matmul) -> float:
    """GFLOPS of ``product(a, a)`` for a 2048^2 float32 a, after one untimed call."""
    a = torch.randn(2048, 2048)
    product(a, a)
    t = time.perf_counter()
    for _ in range(4):
        product(a, a)
    return 4 * 2 * 2048**3 / (time.perf_counter() - t) / 1e9


def speed() -> dict:
    """How fast this machine is right now (about a second): the same machine has run the
    same code 2-3 times slower on another day, so a run's timings are compared with each
    other, and with another run's only as far as these agree. ``matmul_gflops``: a 2048^2
    fp32 product; ``new_memory_gbps`` / ``reused_memory_gbps``: a 256 MB tensor doubled
    into a fresh tensor (page faults included) and into one already written."""
    gflops = matmul_gflops()
    x = torch.ones(64 * 2**20)  # 256 MB
    out = torch.empty_like(x)
    rates = []
    for fresh in (True, False):
        t = time.perf_counter()
        for _ in range(3):
            torch.mul(x, 2, out=torch.empty_like(x) if fresh else out)
        rates.append(3 * 2 * x.numel() * 4 / (time.perf_counter() - t) / 1e9)
    return {"matmul_gflops": round(gflops), "new_memory_gbps": round(rates[0], 1),
            "reused_memory_gbps": round(rates[1], 1)}


def emit(obj: dict) -> None:
    json.dump(obj, sys.stdout, indent=2)
    sys.stdout.write("\n")
