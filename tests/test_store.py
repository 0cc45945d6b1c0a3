"""The run store's stage keys: contents, not paths. Changing an input's bytes in place
recomputes exactly the stages that read it; touching it without a change recomputes
nothing; a damaged cache of fingerprints costs only a rehash."""

import json
import os
import shutil

import numpy as np
import pytest

import gaussdet
from gaussdet.io.gaussians import read_ply, write_ply
from gaussdet.store import Fingerprints
from gaussdet.synth.scene import make_scene
from gaussdet.synth.write import write_scene

ALL = {"masks", "grouping", "view statistics (s)", "view statistics (m)", "view statistics (l)", "kNN graph",
       "detections (labels)", "label VASD"}


@pytest.fixture(scope="module")
def master(tmp_path_factory):
    root = tmp_path_factory.mktemp("store")
    write_scene(make_scene("tiny", seed=5), root / "scene", progress=False)
    return root / "scene"


def _run(scene_dir, out, masks=None, detections=None):
    gt = json.loads((scene_dir / "gt" / "scene.json").read_text())
    cfg = gaussdet.RunConfig(
        labels=gt["object_categories"], views=(gt["eval_frames"][0],),
        masks=gaussdet.MaskConfig(path=str(masks)) if masks else gaussdet.MaskConfig(source="simulated"),
        grouping=gaussdet.GroupingConfig(features=gaussdet.FeatureConfig(iterations=20)),
        detector=gaussdet.DetectorConfig(detections=str(detections)) if detections else
        gaussdet.DetectorConfig(name="simulated"))
    pipe = gaussdet.Pipeline(gaussdet.open_scene(scene_dir), cfg, out, progress=False, log=lambda *a: None)
    res = pipe.run()
    return set(pipe.store.computed), res


def _touch(p):
    st = p.stat()
    os.utime(p, ns=(st.st_atime_ns, st.st_mtime_ns + 5_000_000_000))


@pytest.fixture
def work(master, tmp_path):
    scene = tmp_path / "scene"
    shutil.copytree(master, scene)
    first, _ = _run(scene, tmp_path / "out")
    assert first == ALL
    return scene, tmp_path / "out"


def test_touching_inputs_recomputes_nothing(work):
    scene, out = work
    ply = next((scene / "point_cloud").rglob("point_cloud.ply"))
    for p in (ply, scene / "cameras.json", *list((scene / "gt").rglob("*.json"))[:1]):
        _touch(p)
    again, _ = _run(scene, out)
    assert again == set()


def test_ply_changed_in_place(work):
    scene, out = work
    ply = next((scene / "point_cloud").rglob("point_cloud.ply"))
    g = read_ply(ply)
    g.opacity_logits[: len(g) // 2] -= 0.7  # a new training iteration: same path, same count
    write_ply(ply, g)
    again, _ = _run(scene, out)
    # masks and detections do not read the Gaussians (simulated from the ground truth)
    assert again == ALL - {"masks", "detections (labels)"}


def test_cameras_changed_in_place(work):
    scene, out = work
    p = scene / "cameras.json"
    cams = json.loads(p.read_text())
    cams[0]["fx"] *= 1.01
    p.write_text(json.dumps(cams))
    again, _ = _run(scene, out)
    assert again == ALL - {"kNN graph"}  # the neighbour graph reads only the Gaussians


def test_given_masks_and_detections_changed_in_place(work, tmp_path):
    scene, out = work
    masks = tmp_path / "given_masks"
    shutil.copytree(out / "instance_masks", masks)
    det = tmp_path / "dets.json"
    shutil.copy(out / "detections" / "labels.json", det)
    out2 = tmp_path / "out2"
    first, res1 = _run(scene, out2, masks, det)
    assert first == ALL - {"masks", "detections (labels)"}
    # a mask file changed in place: groups and what depends on them
    f = sorted(masks.glob("*_s.npy"))[0]
    a = np.load(f)
    a[2][a[2] >= 0] = 0  # level s merged into one mask
    np.save(f, a)
    again, _ = _run(scene, out2, masks, det)
    assert again == {"grouping", "view statistics (s)", "view statistics (m)", "view statistics (l)", "label VASD"}
    # a detection file changed in place: only the label space's VASD is made from it (a
    # run makes it again anyway; its key keeps a query of the OUT from reading the old one)
    same, res_same = _run(scene, out2, masks, det)
    assert same == set()
    d = json.loads(det.read_text())
    keep = {c["id"] for c in d["categories"][:1]}
    d["annotations"] = [a for a in d["annotations"] if a["category_id"] in keep]  # only the first label detected
    det.write_text(json.dumps(d))
    again, res3 = _run(scene, out2, masks, det)
    assert again == {"label VASD"}
    changed = [q for q in res_same.results if not np.array_equal(res_same.results[q].scores, res3.results[q].scores)]
    assert changed
    assert all(not res3.results[q].selected.any() for q in list(res3.results)[1:])  # no boxes: nothing selected


def test_fingerprint_cache_is_used_and_survives_damage(tmp_path):
    f = tmp_path / "big.bin"
    f.write_bytes(os.urandom(1 << 20))
    fp = Fingerprints(tmp_path / "fp.json")
    a = fp.file(f)
    fp.flush()
    # the cache answers without reading: same (size, mtime_ns) -> the cached digest
    fp2 = Fingerprints(tmp_path / "fp.json")
    key = str(f.resolve())
    fp2._cache[key][2] = "cached"
    assert fp2.file(f) == "cached"
    # changed bytes with a new mtime -> rehashed
    f.write_bytes(os.urandom(1 << 20))
    assert fp2.file(f) not in ("cached", a)
    (tmp_path / "fp.json").write_text("{broken")
    assert Fingerprints(tmp_path / "fp.json").file(f) == fp2.file(f)


def test_a_killed_writers_temporary_files_are_swept(tmp_path):
    from gaussdet.store import RunStore

    (tmp_path / "masks" / "f1").mkdir(parents=True)
    left = tmp_path / "masks" / "f1" / ".vase.png.k2j3.tmp.png"  # what atomic_path leaves on SIGKILL
    left.write_bytes(b"half")
    keep = tmp_path / "masks" / "f1" / "vase.png"
    keep.write_bytes(b"png")
    RunStore(tmp_path, log=lambda *a: None)
    assert not left.exists() and keep.exists()
