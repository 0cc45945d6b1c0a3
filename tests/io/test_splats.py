"""Every splat format in and out, checked against the ecosystem's own converter.

The fixtures under tests/data/splats were written by @playcanvas/splat-transform (and,
for .ksplat, by the fixture script's own encoder) and decoded back by splat-transform
(``*.st.npz``): our decode must equal that decode. Tests that run splat-transform
itself skip where node / the tool is absent."""

import gzip
import json
import os
import shutil
import struct
import subprocess
import zipfile
from pathlib import Path

import numpy as np
import pytest
from plyfile import PlyData

from gaussdet.cli import SEGMENT_FORMATS, main
from gaussdet.errors import GaussDetError
from gaussdet.io.cameras import Camera, intrinsics, look_at, write_inria_cameras
from gaussdet.io.gaussians import read_ply
from gaussdet.io.scene import open_scene
from gaussdet.io.splats import WRITE_FORMATS, detect_format, read_gaussians, write_gaussians
from gaussdet.io.splats.compressed_ply import morton_order
from gaussdet.render.view import render_view

SPLATS = Path(__file__).resolve().parents[1] / "data" / "splats"
FIXTURES = json.loads((SPLATS / "fixtures.json").read_text())["files"]


def splat_transform() -> str:
    tool = os.environ.get("GAUSSDET_SPLAT_TRANSFORM") or shutil.which("splat-transform")
    if not tool or shutil.which("node") is None:
        pytest.skip("@playcanvas/splat-transform (npm) or node is not installed: set GAUSSDET_SPLAT_TRANSFORM "
                    "or put splat-transform on PATH")
    return tool


def reference(name: str) -> dict:
    return dict(np.load(SPLATS / FIXTURES[name]["reference"]))


def orbit(g, n=3, W=96, H=72) -> list[Camera]:
    """Cameras around the Gaussians' dense core (the median and the 90% radius)."""
    c = np.median(g.means, 0)
    r = np.quantile(np.linalg.norm(g.means - c, axis=1), 0.9)
    cams = []
    for i in range(n):
        a = 2 * np.pi * i / n
        eye = c + 2.2 * r * np.array([np.cos(a), np.sin(a), 0.5])
        cams.append(Camera(f"v{i}", look_at(eye, c), intrinsics(80, 80, W / 2, H / 2), W, H))
    return cams


def as_model(ref: dict):
    from gaussdet.io.gaussians import GaussianModel
    from gaussdet.io.splats._common import sh_from_rest

    k = sum(1 for key in ref if key.startswith("f_rest_"))
    col = lambda *names: np.stack([ref[x] for x in names], 1)  # noqa: E731
    op = np.clip(ref["opacity"].astype(np.float64), -40, 40)  # splat-transform writes +-inf for A = 0/255
    rest = col(*[f"f_rest_{i}" for i in range(k)]) if k else None
    return GaussianModel(col("x", "y", "z"), col("scale_0", "scale_1", "scale_2"),
                         col("rot_0", "rot_1", "rot_2", "rot_3"), op.astype(np.float32),
                         sh_from_rest(col("f_dc_0", "f_dc_1", "f_dc_2"), rest))


# -- (a) every fixture decodes to splat-transform's own decode --------------------------------------
@pytest.mark.parametrize("name", sorted(FIXTURES))
def test_decodes_like_splat_transform(name):
    g = read_gaussians(SPLATS / name)
    ref = as_model(reference(name))
    assert len(g) == len(ref) and g.sh_degree == ref.sh_degree
    np.testing.assert_allclose(g.means, ref.means, atol=1e-6 * max(1.0, np.abs(ref.means).max()))
    np.testing.assert_allclose(g.log_scales, ref.log_scales, atol=1e-5)
    dot = np.abs((g.quats.astype(np.float64) * ref.quats).sum(1))  # q and -q are one rotation
    assert dot.min() > 1 - 1e-6
    np.testing.assert_allclose(g.opacities, ref.opacities, atol=1e-4)
    np.testing.assert_allclose(g.sh, ref.sh, atol=1e-5)


@pytest.mark.parametrize("name", ["donut.compressed.ply", "donut.sog", "donut.spz", "donut.splat",
                                  "garden.compressed.ply", "garden.sog", "garden.spz", "garden.l1.ksplat"])
def test_renders_like_splat_transforms_decode(name):
    g, ref = read_gaussians(SPLATS / name), as_model(reference(name))
    for cam in orbit(ref):
        a = render_view(g, cam).colors.numpy()
        b = render_view(ref, cam).colors.numpy()
        within = (np.abs(a - b) <= 1 / 255).all(-1)
        assert within.mean() >= 0.99, f"{cam.name}: {within.mean():.4f} of pixels within 1/255"
        assert b.std() > 0.02  # the view sees the splat, not only the background


def test_format_comes_from_the_content_not_the_name(tmp_path):
    for src, fmt in [("donut.spz", "spz"), ("donut.sog", "sog"), ("donut.compressed.ply", "compressed-ply")]:
        renamed = tmp_path / f"x_{fmt}.bin"
        shutil.copy(SPLATS / src, renamed)
        assert detect_format(renamed) == fmt
        assert len(read_gaussians(renamed)) == FIXTURES_N[src]


FIXTURES_N = {"donut.spz": 4563, "donut.sog": 4563, "donut.compressed.ply": 4563}


# -- (b) writers: our reader and splat-transform read them back ------------------------------------
def test_cli_choices_match_the_writers():
    assert tuple(SEGMENT_FORMATS) == WRITE_FORMATS


@pytest.mark.parametrize("fmt", WRITE_FORMATS)
@pytest.mark.parametrize("src", ["garden_sub.ply", "donut_sub.ply"])
def test_written_files_read_back_within_the_formats_quantisation(tmp_path, fmt, src):
    g = read_ply(SPLATS / src)
    ext = {"ply": ".ply", "compressed-ply": ".compressed.ply", "spz": ".spz", "sog": ".sog"}[fmt]
    p = write_gaussians(tmp_path / f"seg{ext}", g)
    assert detect_format(p) == fmt
    h = read_gaussians(p)
    if fmt == "compressed-ply":  # written in Morton order (#42): compare Gaussian by Gaussian in that order
        g = g.subset(morton_order(g.means))
    assert len(h) == len(g) and h.sh_degree == g.sh_degree
    span = np.ptp(g.means, 0).max()
    # position: compressed PLY 11-10-11 bits within a 256-chunk; SPZ 1/4096; SOG 16 bits (log-encoded)
    tol = {"ply": 0, "compressed-ply": span / 1000, "spz": 2 ** -12, "sog": span / 2000}[fmt]
    assert np.abs(h.means - g.means).max() <= tol + 1e-7
    assert np.abs(h.opacities - g.opacities).max() <= (0 if fmt == "ply" else 1 / 255 + 1e-6)
    rgb = lambda m: np.clip(m.rgb_dc, 0, 1)  # noqa: E731  what a viewer shows of the DC colour
    assert np.median(np.abs(rgb(h) - rgb(g))) <= (0 if fmt == "ply" else 2 / 255)
    dot = np.abs((h.quats.astype(np.float64) * g.quats).sum(1))
    assert np.median(dot) > 1 - 1e-3


def _psnr(a: np.ndarray, b: np.ndarray) -> float:
    return float(10 * np.log10(1.0 / max(np.mean((np.clip(a, 0, 1) - np.clip(b, 0, 1)) ** 2), 1e-12)))


@pytest.mark.parametrize("src, theirs", [("donut_sub.ply", "donut.compressed.ply"),
                                         ("garden_sub.ply", "garden.compressed.ply")])
def test_compressed_ply_round_trip_as_good_as_splat_transforms_writer(tmp_path, src, theirs):
    """Our compressed PLY renders within 0.5 dB PSNR of splat-transform's own writer's
    (the fixture it wrote from the same source), at the same cameras (#42)."""
    g = read_ply(SPLATS / src)
    ours = read_gaussians(write_gaussians(tmp_path / "ours.compressed.ply", g))
    st = read_gaussians(SPLATS / theirs)
    cams = orbit(g, n=4, W=160, H=120)
    psnr = {name: np.mean([_psnr(render_view(m, c).colors.numpy(), render_view(g, c).colors.numpy()) for c in cams])
            for name, m in (("ours", ours), ("splat-transform", st))}
    assert psnr["ours"] >= psnr["splat-transform"] - 0.5, psnr


def test_sog_writes_are_deterministic(tmp_path):
    g = read_ply(SPLATS / "garden_sub.ply")
    a, b = write_gaussians(tmp_path / "a.sog", g), write_gaussians(tmp_path / "b.sog", g)
    assert a.read_bytes() == b.read_bytes()


def test_unbundled_sog_written_and_read(tmp_path):
    g = read_ply(SPLATS / "garden_sub.ply")
    from gaussdet.io.splats import sog

    sog.write(tmp_path / "meta.json", g)
    assert {p.name for p in tmp_path.iterdir()} >= {"meta.json", "means_l.webp", "shN_labels.webp"}
    h = read_gaussians(tmp_path / "meta.json")
    assert len(h) == len(g) and h.sh_degree == 3


def test_sog_palette_beyond_65536_vectors():
    from gaussdet.io.splats.sog import MAX_PALETTE, _palette

    rng = np.random.default_rng(0)
    rest = rng.normal(0, 0.1, (MAX_PALETTE + 5000, 3, 3))
    palette, labels = _palette(rest)
    assert palette.shape == (MAX_PALETTE, 3, 3) and labels.max() < MAX_PALETTE
    err = np.abs(palette[labels] - rest).mean()
    assert err < 0.05  # median cut to 65,536 cells of 70k vectors: most cells hold one or two


@pytest.mark.parametrize("fmt", [f for f in WRITE_FORMATS if f != "ply"])
def test_splat_transform_reads_what_we_write(tmp_path, fmt):
    tool = splat_transform()
    g = read_ply(SPLATS / "garden_sub.ply")
    ext = {"compressed-ply": ".compressed.ply", "spz": ".spz", "sog": ".sog"}[fmt]
    p = write_gaussians(tmp_path / f"seg{ext}", g)
    out = subprocess.run([tool, str(p), "--stats", "json", "null"], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    stats = json.loads(out.stdout)
    assert stats["numGaussians"] == len(g) and stats["shBands"] == 3
    # and its decode equals ours
    dec = tmp_path / "st.ply"
    subprocess.run([tool, "-q", "-w", str(p), str(dec)], check=True, capture_output=True, timeout=120)
    v = PlyData.read(str(dec))["vertex"].data
    theirs, ours = as_model({k: np.asarray(v[k]) for k in v.dtype.names}), read_gaussians(p)
    np.testing.assert_allclose(ours.means, theirs.means, atol=1e-5)
    np.testing.assert_allclose(ours.sh, theirs.sh, atol=1e-5)
    np.testing.assert_allclose(ours.opacities, theirs.opacities, atol=1e-4)


# -- the loader everywhere: SCENE, --ply, info, render -----------------------------------------------
def test_bare_splat_opens_as_a_scene_with_given_cameras(tmp_path):
    g = read_gaussians(SPLATS / "donut.spz")
    write_inria_cameras(tmp_path / "cameras.json", orbit(g))
    sc = open_scene(SPLATS / "donut.spz", cameras=str(tmp_path / "cameras.json"))
    assert len(sc.gaussians) == 4563 and len(sc.cameras) == 3 and sc.meta["gaussians_format"] == "spz"


@pytest.mark.parametrize("name", ["donut.sog", "donut.spz", "donut.splat", "garden.l2.ksplat",
                                  "garden.compressed.ply", "donut_sog/meta.json"])
def test_cli_info_and_render_take_every_format(tmp_path, capsys, name):
    assert main(["info", str(SPLATS / name), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["format"] == detect_format(SPLATS / name) and info["format_keeps"]
    g = read_gaussians(SPLATS / name)
    write_inria_cameras(tmp_path / "cameras.json", orbit(g))
    png = tmp_path / "v0.png"
    assert main(["render", str(SPLATS / name), "--cameras", str(tmp_path / "cameras.json"), "--camera", "v0",
                 "--out", str(png)]) == 0
    from PIL import Image

    got = np.asarray(Image.open(png), np.float64) / 255
    ref = render_view(as_model(reference(name)), orbit(g)[0]).colors.numpy()
    assert (np.abs(got - ref) <= 1.5 / 255).all(-1).mean() >= 0.99


# -- bad input: one line naming the file, exit 2 -------------------------------------------------------
def _truncate(src, frac=0.6):
    def make(tmp):
        p = tmp / Path(src).name
        data = (SPLATS / src).read_bytes()
        p.write_bytes(data[: int(len(data) * frac)])
        return p
    return make


def _foreign(name):
    def make(tmp):
        p = tmp / name
        p.write_bytes(b"this is not a splat file at all, " * 40)
        return p
    return make


def _sog_missing_texture(tmp):
    p = tmp / "x.sog"
    with zipfile.ZipFile(SPLATS / "donut.sog") as zin, zipfile.ZipFile(p, "w") as zout:
        for n in zin.namelist():
            if n != "quats.webp":
                zout.writestr(n, zin.read(n))
    return p


def _sog_meta_missing_texture(tmp):
    d = tmp / "sogdir"
    shutil.copytree(SPLATS / "donut_sog", d)
    (d / "scales.webp").unlink()
    return d / "meta.json"


def _splat_odd_size(tmp):
    p = tmp / "x.splat"
    p.write_bytes((SPLATS / "donut.splat").read_bytes()[:-5])
    return p


def _spz_version(v, gz=True):
    def make(tmp):
        raw = gzip.decompress((SPLATS / "donut.v3.spz").read_bytes())
        raw = raw[:4] + struct.pack("<I", v) + raw[8:]
        p = tmp / "x.spz"
        p.write_bytes(gzip.compress(raw) if gz else raw)
        return p
    return make


def _spz_v4_bad_toc(tmp):
    raw = bytearray((SPLATS / "donut.spz").read_bytes())
    toc = struct.unpack_from("<I", raw, 16)[0]
    struct.pack_into("<Q", raw, toc, 10 ** 9)  # a stream longer than the file
    p = tmp / "x.spz"
    p.write_bytes(bytes(raw))
    return p


def _ksplat_bad_level(tmp):
    raw = bytearray((SPLATS / "garden.l1.ksplat").read_bytes())
    struct.pack_into("<H", raw, 20, 7)
    p = tmp / "x.ksplat"
    p.write_bytes(bytes(raw))
    return p


def _cply_wrong_chunks(tmp):
    raw = (SPLATS / "donut.compressed.ply").read_bytes()
    p = tmp / "x.compressed.ply"
    p.write_bytes(raw.replace(b"element chunk 18", b"element chunk 17", 1))
    return p


BAD = {
    "compressed-ply truncated": (_truncate("donut.compressed.ply"), "truncated"),
    "compressed-ply chunk count": (_cply_wrong_chunks, "chunks for"),
    "sog truncated": (_truncate("donut.sog"), "SOG"),
    "sog missing texture": (_sog_missing_texture, "quats.webp"),
    "sog meta missing texture": (_sog_meta_missing_texture, "scales.webp"),
    "sog foreign": (_foreign("x.sog"), "not a SOG"),
    "spz truncated": (_truncate("donut.v3.spz"), "SPZ"),
    "spz v4 truncated": (_truncate("donut.spz"), "SPZ"),
    "spz v4 bad table": (_spz_v4_bad_toc, "SPZ"),
    "spz unknown version": (_spz_version(9), "unknown SPZ version 9"),
    "spz foreign": (_foreign("x.spz"), "not an SPZ"),
    "splat size": (_splat_odd_size, "not a multiple of the 32-byte record"),
    "ksplat truncated": (_truncate("garden.l1.ksplat"), "truncated"),
    "ksplat level": (_ksplat_bad_level, "compression level 7"),
    "ksplat foreign": (_foreign("x.ksplat"), ".ksplat"),
    "unknown extension": (_foreign("x.gltf"), "not a splat file"),
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_bad_splat_files_are_one_line_and_exit_2(tmp_path, capsys, case):
    make, match = BAD[case]
    p = make(tmp_path)
    with pytest.raises(GaussDetError) as e:
        read_gaussians(p)
    assert str(p) in str(e.value) and match in str(e.value) and "\n" not in str(e.value)
    assert main(["info", str(p)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and match in err and "Traceback" not in err


def test_scene_folder_with_one_splat_file_beside_its_cameras(tmp_path):
    g = read_gaussians(SPLATS / "donut.sog")
    shutil.copy(SPLATS / "donut.sog", tmp_path / "capture.sog")
    write_inria_cameras(tmp_path / "cameras.json", orbit(g))
    sc = open_scene(tmp_path)
    assert sc.ply_path.name == "capture.sog" and len(sc.cameras) == 3 and len(sc.gaussians) == len(g)
    shutil.copy(SPLATS / "donut.spz", tmp_path / "other.spz")
    with pytest.raises(GaussDetError, match="2 splat files"):
        open_scene(tmp_path)
    it = tmp_path / "point_cloud" / "iteration_7000"
    it.mkdir(parents=True)
    shutil.copy(SPLATS / "donut.spz", it / "point_cloud.spz")
    assert open_scene(tmp_path).ply_path.name == "point_cloud.spz"
