import os
from pathlib import Path

import pytest

os.environ.setdefault("HF_HUB_OFFLINE", "1")
DATA = Path(__file__).resolve().parent / "data"
# Real LeRF-OVS label files: not ours to redistribute, so they stay outside the repository.
LERF_LABELS = Path(os.environ.get("GAUSSDET_LERF_LABELS", Path(__file__).resolve().parents[1] / ".." / "shared" / "data"
                                  / "lerf_ovs_labels")).resolve()


@pytest.fixture
def fixtures() -> Path:
    """The redistributable real fixtures inside the repository (garden, donut)."""
    return DATA


@pytest.fixture
def lerf_labels() -> Path:
    """Real LeRF-OVS label files (waldo_kitchen frames 53 and 66), or a skip with the reason."""
    if not (LERF_LABELS / "waldo_kitchen").is_dir():
        pytest.skip(f"the real LeRF-OVS label files are not redistributable and are not in the repository; "
                    f"none found at {LERF_LABELS} (set GAUSSDET_LERF_LABELS)")
    return LERF_LABELS
