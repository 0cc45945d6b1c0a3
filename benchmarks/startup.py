"""How fast the command line answers (#25): ``gaussdet --help``, ``gaussdet info`` on the
donut PLY (tests/data) and ``import gaussdet``, each against ``python -c "import numpy"``
in the same run. Every timing is a fresh interpreter (best and median of ``--repeat``),
the commands run as the installed console script would (``gaussdet.cli.main``).

    python benchmarks/startup.py [--repeat 7]

Target: --help within 3x ``import numpy``.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DONUT = ROOT / "tests" / "data" / "donut_3dgs" / "fused.ply"

CASES = {
    "import numpy": "import numpy",
    "gaussdet --help": "import sys; from gaussdet.cli import main; sys.exit(main(['--help']))",
    "gaussdet info donut": f"import sys; from gaussdet.cli import main; sys.exit(main(['info', {str(DONUT)!r}]))",
    "import gaussdet": "import gaussdet",
}


def _time(code: str) -> float:
    t = time.perf_counter()
    subprocess.run([sys.executable, "-c", code], check=True, capture_output=True, cwd=ROOT)
    return time.perf_counter() - t


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeat", type=int, default=7)
    args = ap.parse_args()
    runs = {k: [] for k in CASES}
    for _ in range(args.repeat):  # interleaved, so a slow spell counts against every case
        for k, code in CASES.items():
            runs[k].append(_time(code))
    base = min(runs["import numpy"])
    res = {"benchmark": "startup", "repeat": args.repeat,
           "seconds_best": {k: round(min(v), 4) for k, v in runs.items()},
           "seconds_median": {k: round(statistics.median(v), 4) for k, v in runs.items()},
           "over_import_numpy_best": {k: round(min(v) / base, 2) for k, v in runs.items()},
           "target_help_over_numpy": 3.0}
    res["met"] = res["over_import_numpy_best"]["gaussdet --help"] <= 3.0
    res["python"] = sys.version.split()[0]
    json.dump(res, sys.stdout, indent=2)
    sys.stdout.write("\n")


if __name__ == "__main__":
    main()
