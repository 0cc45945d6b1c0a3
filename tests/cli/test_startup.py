"""The command line starts without the heavy libraries (#25): parsing, --help and a usage
error import no torch, numpy, scikit-learn, scipy or numba; the package face resolves its
public names on first use."""

import subprocess
import sys

import pytest

HEAVY = ("torch", "numpy", "sklearn", "scipy", "numba", "hdbscan", "cv2", "matplotlib", "PIL", "pycolmap")


def _imported(code: str) -> tuple[set[str], subprocess.CompletedProcess]:
    """The top-level packages a fresh interpreter imports running ``code`` (-X importtime)."""
    p = subprocess.run([sys.executable, "-X", "importtime", "-c", code], capture_output=True, text=True, timeout=120)
    mods = set()
    for ln in p.stderr.splitlines():
        if ln.startswith("import time:") and "|" in ln:
            name = ln.rsplit("|", 1)[1].strip()
            mods.add(name.split(".")[0])
    return mods, p


@pytest.mark.parametrize("argv", [["--help"], ["run", "--help"], ["info", "--no-such-option"], []])
def test_parsing_and_help_import_nothing_heavy(argv):
    mods, p = _imported(f"import sys; from gaussdet.cli import main; sys.exit(main({argv!r}))")
    assert "gaussdet" in mods, p.stderr[-2000:]
    assert p.returncode in (0, 2), p.stderr[-2000:]
    if argv == ["--help"]:
        assert "gaussdet demo" in p.stdout
    assert not mods & set(HEAVY), sorted(mods & set(HEAVY))


def test_package_face_is_lazy():
    mods, p = _imported("import gaussdet; print(gaussdet.__version__, len(dir(gaussdet)))")
    assert p.returncode == 0, p.stderr[-2000:]
    assert "torch" not in mods and "numpy" not in mods
    mods, p = _imported("import gaussdet; gaussdet.RunConfig; print(gaussdet.Pipeline.__name__)")
    assert p.returncode == 0 and "Pipeline" in p.stdout, p.stderr[-2000:]
    assert "torch" in mods  # a public name loads what it needs


def test_unknown_public_name_is_an_attribute_error():
    import gaussdet

    with pytest.raises(AttributeError, match="no attribute 'Nope'"):
        gaussdet.Nope  # noqa: B018
    from gaussdet import Pipeline, open_scene  # noqa: F401  (resolved through __getattr__)


def test_choice_lists_match_the_registry_and_presets():
    from gaussdet.cli import DETECTOR_NAMES, SYNTH_PRESETS, UP_CHOICES
    from gaussdet.cli.options import LABEL_ASSIGNMENTS, MASK_SOURCES, REFINERS
    from gaussdet.config import LABEL_ASSIGNMENTS as CONFIG_ASSIGNMENTS
    from gaussdet.config import MASK_SOURCES as CONFIG_MASK_SOURCES
    from gaussdet.detect import available_detectors
    from gaussdet.detect.registry import REFINERS as REGISTRY_REFINERS
    from gaussdet.synth.scene import PRESETS
    from gaussdet.views import UP_CHOICES as VIEWS_UP

    assert list(DETECTOR_NAMES) == available_detectors()
    assert list(SYNTH_PRESETS) == list(PRESETS)
    assert UP_CHOICES == VIEWS_UP
    assert MASK_SOURCES == CONFIG_MASK_SOURCES
    assert LABEL_ASSIGNMENTS == CONFIG_ASSIGNMENTS
    assert REFINERS == REGISTRY_REFINERS
