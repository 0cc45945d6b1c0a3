import json

import numpy as np
import pytest

from gaussdet.errors import GaussDetError
from gaussdet.io.cameras import load_cameras, read_colmap, write_inria_cameras
from tests.helpers import ring_cameras, write_json


def _project(cam, p):
    pc = cam.viewmat[:3, :3] @ p + cam.viewmat[:3, 3]
    return (cam.K @ (pc / pc[2]))[:2]


def test_inria_cameras_json_round_trip(tmp_path):
    cams = ring_cameras(3)
    write_inria_cameras(tmp_path / "cameras.json", cams)
    back = load_cameras(tmp_path / "cameras.json")
    for a, b in zip(cams, back):
        assert a.name == b.name and (a.width, a.height) == (b.width, b.height)
        np.testing.assert_allclose(a.viewmat, b.viewmat, atol=1e-12)
        np.testing.assert_allclose(a.K, b.K)
    raw = json.loads((tmp_path / "cameras.json").read_text())[0]
    np.testing.assert_allclose(raw["position"], cams[0].center)  # position = camera centre


def test_colmap_text_model(tmp_path):
    (tmp_path / "cameras.txt").write_text(
        "# Camera list\n1 PINHOLE 100 80 90 91 50 40\n2 SIMPLE_RADIAL 120 90 100 60 45 0.01\n"
        "3 OPENCV 64 48 50 51 32 24 0.1 0.01 0.001 0.002\n4 SIMPLE_PINHOLE 64 48 70 32 24\n")
    # qw qx qy qz tx ty tz camera_id name; an empty line for the 2D points
    (tmp_path / "images.txt").write_text(
        "# Image list\n2 1 0 0 0 0.1 0.2 3 1 b.png\n\n1 0.7071068 0 0.7071068 0 1 0 0 2 a.jpg\n\n"
        "3 1 0 0 0 0 0 2 3 c.png\n\n4 1 0 0 0 0 0 2 4 d.png\n\n")
    (tmp_path / "points3D.txt").write_text("")
    cams = read_colmap(tmp_path)
    assert [c.name for c in cams] == ["a", "b", "c", "d"]
    a, b, c, d = cams
    np.testing.assert_allclose(b.viewmat[:3, 3], [0.1, 0.2, 3])
    np.testing.assert_allclose(b.K, [[90, 0, 50], [0, 91, 40], [0, 0, 1]])
    np.testing.assert_allclose(a.viewmat[:3, :3], [[0, 0, 1], [0, 1, 0], [-1, 0, 0]], atol=1e-6)
    assert a.distortion == {"k1": 0.01} and a.K[0, 0] == a.K[1, 1] == 100
    assert c.distortion["p2"] == pytest.approx(0.002) and c.K[1, 1] == 51
    assert d.K[0, 0] == 70
    assert load_cameras(tmp_path)[0].name == "a"  # a folder is read as a COLMAP model


def test_colmap_unsupported_model(tmp_path):
    (tmp_path / "cameras.txt").write_text("1 OPENCV_FISHEYE 64 48 50 51 32 24 0.1 0.01 0.001 0.002\n")
    (tmp_path / "images.txt").write_text("1 1 0 0 0 0 0 0 1 a.png\n\n")
    (tmp_path / "points3D.txt").write_text("")
    with pytest.raises(GaussDetError, match="OPENCV_FISHEYE"):
        read_colmap(tmp_path)


def test_nerfstudio_transforms_opengl_flip(tmp_path):
    # A camera at (0, 0, 3) looking at the origin: OpenGL looks along -z.
    c2w = np.eye(4)
    c2w[2, 3] = 3.0
    write_json(tmp_path / "transforms.json", {
        "fl_x": 50.0, "fl_y": 52.0, "cx": 32.0, "cy": 24.0, "w": 64, "h": 48, "camera_model": "OPENCV", "k1": 0.01,
        "frames": [{"file_path": "images/frame_00001.png", "transform_matrix": c2w.tolist()}]})
    (cam,) = load_cameras(tmp_path / "transforms.json")
    assert cam.name == "frame_00001" and cam.distortion == {"k1": 0.01}
    # The origin is 3 in front (OpenCV +z) and projects to the principal point.
    pc = cam.viewmat[:3, :3] @ np.zeros(3) + cam.viewmat[:3, 3]
    assert pc[2] == pytest.approx(3.0)
    np.testing.assert_allclose(_project(cam, np.zeros(3)), [32, 24])
    # World +y (OpenGL up) appears above the centre: smaller image row.
    assert _project(cam, np.array([0, 0.5, 0]))[1] < 24


def test_bad_camera_files(tmp_path):
    (tmp_path / "bad.json").write_text("{not json")
    with pytest.raises(GaussDetError, match="bad.json: not valid JSON"):
        load_cameras(tmp_path / "bad.json")
    write_json(tmp_path / "cams.json", [{"id": 0, "img_name": "a", "width": 10}])
    with pytest.raises(GaussDetError, match="camera entry 0 is malformed"):
        load_cameras(tmp_path / "cams.json")
    write_json(tmp_path / "t.json", {"frames": [{"file_path": "a.png", "transform_matrix": np.eye(4).tolist(),
                                                  "w": 4, "h": 4, "fl_x": 3, "camera_model": "EQUIRECTANGULAR"}]})
    with pytest.raises(GaussDetError, match="camera_model EQUIRECTANGULAR is not supported"):
        load_cameras(tmp_path / "t.json")
