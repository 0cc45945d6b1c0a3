import json
import subprocess
import sys

import numpy as np
import pytest

from gaussdet.cli import main
from gaussdet.errors import GaussDetError
from gaussdet.io.gaussians import write_ply
from gaussdet.io.scene import load_scene
from tests.helpers import blob_model, write_inria_scene


def test_inria_folder_highest_iteration_wins(tmp_path):
    write_inria_scene(tmp_path)
    write_ply(tmp_path / "point_cloud" / "iteration_30000" / "point_cloud.ply", blob_model(123))
    s = load_scene(tmp_path)
    assert len(s.gaussians) == 123 and len(s.cameras) == 4
    assert len(load_scene(tmp_path, iteration=7000).gaussians) == 300
    with pytest.raises(GaussDetError, match="no iteration_5"):
        load_scene(tmp_path, iteration=5)
    s.check_images()


def test_missing_and_unreadable_images(tmp_path):
    write_inria_scene(tmp_path)
    (tmp_path / "images" / "frame_00002.png").unlink()
    s = load_scene(tmp_path)
    with pytest.raises(GaussDetError, match="camera 'frame_00002' has no image"):
        s.check_images()
    (tmp_path / "images" / "frame_00003.png").write_bytes(b"not a png")
    with pytest.raises(GaussDetError, match="frame_00003.png: unreadable image"):
        s.load_image(s.camera("frame_00003"))


def test_colmap_dataset_with_ply(tmp_path):
    sp = tmp_path / "sparse" / "0"
    sp.mkdir(parents=True)
    (sp / "cameras.txt").write_text("1 PINHOLE 64 48 60 60 32 24\n")
    (sp / "images.txt").write_text("1 1 0 0 0 0 0 2.5 1 im1.png\n\n")
    (sp / "points3D.txt").write_text("")
    write_ply(tmp_path / "exports" / "g.ply", blob_model(40))
    s = load_scene(tmp_path, ply=tmp_path / "exports" / "g.ply")
    assert len(s.cameras) == 1 and len(s.gaussians) == 40
    with pytest.raises(GaussDetError, match="no splat file here .give --ply"):
        load_scene(tmp_path)
    # one splat file beside the cameras is the scene's Gaussians (a phone app's export)
    write_ply(tmp_path / "g.ply", blob_model(40))
    assert load_scene(tmp_path).ply_path == tmp_path / "g.ply"


def run_cli(*args):
    return subprocess.run([sys.executable, "-m", "gaussdet", *map(str, args)], capture_output=True, text=True)


def test_cli_info_json_on_donut(fixtures):
    r = run_cli("info", fixtures / "donut_3dgs" / "fused.ply", "--json")
    assert r.returncode == 0, r.stderr
    info = json.loads(r.stdout)
    assert info["num_gaussians"] == 45624 and info["sh_degree"] == 0 and info["num_cameras"] == 0


def test_cli_info_and_render_inria(tmp_path, capsys):
    write_inria_scene(tmp_path, blob_model(200, sh_degree=3))
    assert main(["info", str(tmp_path), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert (info["num_gaussians"], info["sh_degree"], info["num_cameras"]) == (200, 3, 4)
    assert info["resolutions"] == ["64x48"] and info["num_images_found"] == 4
    assert main(["render", str(tmp_path), "--camera", "frame_00002", "--out", str(tmp_path / "r.png")]) == 0
    from PIL import Image

    img = np.asarray(Image.open(tmp_path / "r.png"))
    assert img.shape == (48, 64, 3) and img.max() > 50
    assert main(["render", str(tmp_path), "--camera", "frame_00002", "--alpha", "--out", str(tmp_path / "a.png")]) == 0


@pytest.mark.parametrize("case", ["truncated", "missing_props", "nan", "bad_camera_model", "no_camera", "not_found"])
def test_cli_bad_input_one_line_exit_2(tmp_path, case):
    write_inria_scene(tmp_path)
    ply = tmp_path / "point_cloud" / "iteration_7000" / "point_cloud.ply"
    args = ["info", tmp_path]
    if case == "truncated":
        ply.write_bytes(ply.read_bytes()[:500])
    elif case == "missing_props":
        from plyfile import PlyData, PlyElement

        PlyData([PlyElement.describe(np.zeros(3, [("x", "f4"), ("y", "f4"), ("z", "f4")]), "vertex")]).write(str(ply))
    elif case == "nan":
        m = blob_model()
        m.means[0] = np.nan
        write_ply(ply, m)
    elif case == "bad_camera_model":
        (tmp_path / "cameras.json").unlink()
        sp = tmp_path / "sparse" / "0"
        sp.mkdir(parents=True)
        (sp / "cameras.txt").write_text("1 FOV 64 48 60 60 32 24 0.1\n")
        (sp / "images.txt").write_text("1 1 0 0 0 0 0 2.5 1 im1.png\n\n")
        (sp / "points3D.txt").write_text("")
    elif case == "no_camera":
        args = ["render", tmp_path, "--camera", "nope", "--out", tmp_path / "x.png"]
    elif case == "not_found":
        args = ["info", tmp_path / "missing"]
    r = run_cli(*args)
    assert r.returncode == 2, (r.stdout, r.stderr)
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("gaussdet: error:"), r.stderr
    assert "Traceback" not in r.stderr
    if case in ("truncated", "missing_props", "nan"):
        assert "point_cloud.ply" in lines[0]
    if case == "nan":
        assert "--drop-invalid" in lines[0]
        assert run_cli("info", tmp_path, "--drop-invalid").returncode == 0
