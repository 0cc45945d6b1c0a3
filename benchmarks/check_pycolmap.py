"""The pycolmap floor (pyproject: pycolmap>=3.12), checked without the rest of GaussDet.

Writes a small COLMAP text model (PINHOLE and SIMPLE_RADIAL cameras, two posed images)
and reads it with exactly the pycolmap calls ``gaussdet.io.cameras.read_colmap`` makes
(``Reconstruction``, ``images``, ``cameras[...]``, ``model.name``, ``cam_from_world()``,
``params``, ``calibration_matrix()``). Run it in a venv holding only the lowest allowed
pycolmap and numpy:

    python -m venv /tmp/pc && /tmp/pc/bin/pip install pycolmap==3.12.0 numpy
    /tmp/pc/bin/python benchmarks/check_pycolmap.py

Prints one JSON object (the pycolmap version and whether every call worked).
"""

import json
import sys
import tempfile
from pathlib import Path

import numpy as np
import pycolmap

d = Path(tempfile.mkdtemp())
(d / "cameras.txt").write_text("1 PINHOLE 64 48 60.0 61.0 32.0 24.0\n2 SIMPLE_RADIAL 64 48 60.0 32.0 24.0 0.01\n")
(d / "images.txt").write_text("1 1 0 0 0 0.1 0.2 3.0 1 frame_00001.png\n\n"
                              "2 0.9238795 0 0.3826834 0 0 0 3.0 2 frame_00002.png\n\n")
(d / "points3D.txt").write_text("")
res = {"pycolmap": pycolmap.__version__}
try:
    rec = pycolmap.Reconstruction(str(d))
    cams = []
    for _, im in sorted(rec.images.items(), key=lambda kv: kv[1].name):
        cam = rec.cameras[im.camera_id]
        vm = np.eye(4)
        vm[:3, :4] = np.asarray(im.cam_from_world().matrix(), np.float64)
        K = np.asarray(cam.calibration_matrix(), np.float64)
        cams.append({"name": im.name, "model": cam.model.name, "size": [int(cam.width), int(cam.height)],
                     "params": [float(p) for p in cam.params], "K": K.round(6).tolist(),
                     "t": vm[:3, 3].round(6).tolist()})
    ok = (cams[0]["K"] == [[60.0, 0, 32.0], [0, 61.0, 24.0], [0, 0, 1]] and cams[0]["t"] == [0.1, 0.2, 3.0]
          and cams[1]["model"] == "SIMPLE_RADIAL")
    res.update(ok=bool(ok), cameras=cams)
except Exception as e:  # the point of the check: report what breaks
    res.update(ok=False, error=f"{type(e).__name__}: {e}")
json.dump(res, sys.stdout, indent=1)
print()
sys.exit(0 if res["ok"] else 1)
