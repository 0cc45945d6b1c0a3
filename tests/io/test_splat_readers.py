"""Files other readers open (#42): our SPZ read by the web readers users have, spz-js,
@spz-loader/core and GaussianSplats3D (node, `.ci/run` installs them; skipped without)."""

import json
import os
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

from gaussdet.io.splats import read_gaussians, spz, write_gaussians
from tests.io.test_splats import SPLATS

MODULES = os.environ.get("GAUSSDET_NODE_MODULES")
READERS = ("spz-js", "@spz-loader/core", "@mkkellogg/gaussian-splats-3d", "three")
NAMES = ("spz-js", "@spz-loader/core", "GaussianSplats3D")
pytestmark = pytest.mark.skipif(
    shutil.which("node") is None or not MODULES or not all((Path(MODULES) / r).is_dir() for r in READERS),
    reason="the web SPZ readers are not installed (node and $GAUSSDET_NODE_MODULES with " + ", ".join(READERS)
           + ": .ci/run installs them)")


def _read(path: Path) -> dict:
    r = subprocess.run(["node", str(Path(__file__).with_name("spz_readers.mjs")), str(path), MODULES],
                       capture_output=True, text=True, timeout=120)
    return json.loads(r.stdout.strip().splitlines()[-1])


@pytest.mark.parametrize("src", ["donut.sog", "garden.sog"])
def test_our_spz_opens_in_every_web_reader(tmp_path, src):
    g = read_gaussians(SPLATS / src)
    p = write_gaussians(tmp_path / "ours.spz", g)
    assert spz.version(p) == 2
    ours = read_gaussians(p)
    got = _read(p)
    for name in NAMES:
        r = got[name]
        assert isinstance(r, dict), (name, r)
        assert r["n"] == len(g), (name, r)
        np.testing.assert_allclose(r["p0"], ours.means[0], atol=1e-6, err_msg=name)


def test_version_3_is_kept_as_an_option_and_two_readers_refuse_it(tmp_path):
    g = read_gaussians(SPLATS / "donut.sog")
    p = tmp_path / "v3.spz"
    spz.write(p, g, version=3)
    got = _read(p)
    assert spz.version(p) == 3 and got["@spz-loader/core"]["n"] == len(g)
    assert str(got["spz-js"]).startswith("error") and str(got["GaussianSplats3D"]).startswith("error")
