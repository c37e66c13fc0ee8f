"""Dataset adapters (7-Scenes, Cambridge Landmarks, ScanNet++) on the real samples in ../shared/data, and the
protocol scripts end to end on synthetic mini versions of each dataset's layout."""
from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from conftest import ROOT, SHARED_DATA, need

POSED = SHARED_DATA / "posed-images"


def _centre(M):
    M = np.asarray(M)
    return -M[:3, :3].T @ M[:3, 3]


# ------------------------------------------------------------------ real samples
@pytest.mark.realdata
def test_7scenes_stairs_sample(tmp_path):
    from stages.data.scenes import load_scene_data
    from stages.datasets import read_7scenes, write_layout

    root = need(POSED / "7scenes-stairs" / "stairs")
    a = read_7scenes(root, init_points=2000)
    train_seqs = {v.name.split("/")[0] for v in a.train}
    test_seqs = {v.name.split("/")[0] for v in a.test}
    want_train = {f"seq-{int(s[8:]):02d}" for s in (root / "TrainSplit.txt").read_text().split()}
    assert train_seqs == want_train and test_seqs.isdisjoint(train_seqs) and test_seqs
    for v in a.train + a.test:
        R = v.cam_from_world[:, :3]
        assert np.allclose(R @ R.T, np.eye(3), atol=1e-9)  # the files' rotations are orthonormal to ~1e-4 only
        c2w = np.loadtxt(v.image_path.parent / (v.image_path.name.split(".color")[0] + ".pose.txt"))
        assert np.allclose(_centre(v.cam_from_world), c2w[:3, 3], atol=1e-9)
        assert np.abs(R.T - c2w[:3, :3]).max() < 1e-3
    # consecutive frames of a hand-held sequence are centimetres apart
    by_seq: dict = {}
    for v in a.train + a.test:
        by_seq.setdefault(v.name.split("/")[0], []).append(v)
    steps = [np.linalg.norm(_centre(p.cam_from_world) - _centre(q.cam_from_world))
             for vs in by_seq.values() for p, q in zip(vs, vs[1:])]
    assert len(steps) >= 8 and 0.001 < np.median(steps) < 0.10 and max(steps) < 0.3
    # the init cloud lies in front of the training cameras, within the depth range of the Kinect
    assert len(a.points_N3) > 1000
    d = np.linalg.norm(a.points_N3 - _centre(a.train[0].cam_from_world), axis=1)
    assert np.median(d) < 5.0
    # the written layout reads back as a training scene with the same poses
    write_layout(a, tmp_path / "ds")
    (tmp_path / "ds" / "scene.ply").write_bytes(b"")  # the user's 3DGS goes here; the loader only needs the path
    sd = load_scene_data(tmp_path / "ds")
    assert [v.name for v in sd.train] == [v.name for v in a.train] and len(sd.test) == len(a.test)
    for v, w in zip(sd.train + sd.test, a.train + a.test):
        assert np.allclose(v.cam_from_world, w.cam_from_world, atol=1e-9)
        assert cv2.imread(str(v.image_path)).shape == (480, 640, 3)


@pytest.mark.realdata
def test_llff_fern_binary_cameras_and_text_model():
    import pycolmap

    from stages.geometry import scaled_camera
    from stages.geometry.cameras import read_colmap_cameras

    fern = need(POSED / "llff-fern")
    (cam,) = read_colmap_cameras(fern / "sparse" / "0" / "cameras.bin").values()
    assert (cam.model.name, cam.width, cam.height) == ("SIMPLE_RADIAL", 4032, 3024)
    (small,) = read_colmap_cameras(fern / "colmap_text_images_8" / "cameras.txt").values()
    assert np.allclose(scaled_camera(cam, 504, 378).params, small.params, rtol=1e-8)
    rec = pycolmap.Reconstruction(str(fern / "colmap_text_images_8"))
    assert rec.num_images() == 20
    for im in rec.images.values():
        assert (fern / "images_8" / im.name).is_file()
    with pytest.raises(Exception):
        read_colmap_cameras(fern / "poses_bounds.npy")


@pytest.mark.realdata
def test_maupertuis_points_reproject_within_a_pixel():
    import pycolmap

    from stages.geometry.cameras import project

    model = need(POSED / "maupertuis-colmap" / "reconstruction")
    rec = pycolmap.Reconstruction(str(model))
    errs = []
    for im in rec.images.values():
        cam = rec.cameras[im.camera_id]
        M = np.asarray(im.cam_from_world().matrix())
        obs = [(p2.xy, rec.points3D[p2.point3D_id].xyz) for p2 in im.points2D if p2.has_point3D()]
        xy, X = np.array([o[0] for o in obs]), np.array([o[1] for o in obs])
        uv, front = project(cam, M, X)
        assert front.all()
        errs.append(np.linalg.norm(uv - xy, axis=1))
    e = np.concatenate(errs)
    assert len(e) > 1000
    assert np.median(e) < 0.5 and np.percentile(e, 95) < 1.0


@pytest.mark.realdata
def test_ingp_fox_transforms_round_trip(tmp_path):
    from stages.geometry.nerfstudio import read_transforms, transform_matrix, write_transforms

    path = need(POSED / "ingp-fox" / "transforms.json")
    frames = json.loads(path.read_text())["frames"]
    views = read_transforms(path)
    for fr in frames:
        M, cam = views[fr["file_path"].removeprefix("./")]
        assert np.allclose(transform_matrix(M), np.array(fr["transform_matrix"]), atol=1e-9)
        assert cam.model.name == "OPENCV" and cam.width == 1080 and cam.height == 1920
    write_transforms(tmp_path / "t.json", views)
    again = read_transforms(tmp_path / "t.json")
    for name, (M, cam) in views.items():
        assert np.allclose(again[name][0], M, atol=1e-12) and np.allclose(again[name][1].params, cam.params)


# ------------------------------------------------------------------ synthetic mini layouts
@pytest.fixture(scope="module")
def mini_synth(tmp_path_factory):
    """A tiny synthetic scene (160x120, f 131.25; 6 train, 3 test views). The mini layouts upscale its images
    4x to 7-Scenes' 640x480 / f 525, which is the same camera (pixel edges at integers scale exactly)."""
    from stages import synth

    out = tmp_path_factory.mktemp("mini_synth")
    synth.run(synth.preset("tiny", num_train=6, num_test=3), out)
    return out


def _copy_up(src: Path, dst: Path) -> None:
    img = cv2.imread(str(src), cv2.IMREAD_COLOR)
    cv2.imwrite(str(dst), cv2.resize(img, (640, 480), interpolation=cv2.INTER_NEAREST))


def _synth_views(root: Path):
    from stages.geometry import read_poses

    return {split: {n: np.asarray(r.matrix()) for n, r in read_poses(root / f"gt_{split}.txt").items()}
            for split in ("train", "test")}


def _mini_7scenes(src: Path, dst: Path) -> Path:
    """The Microsoft layout: seq-01, seq-02 train, seq-03 test; 4x4 camera-to-world pose.txt; mm depth."""
    views = _synth_views(src)
    dst.mkdir(parents=True)
    (dst / "TrainSplit.txt").write_text("sequence1\r\nsequence2\r\n")
    (dst / "TestSplit.txt").write_text("sequence3\r\n")
    items = [("train", n, M) for n, M in views["train"].items()] + [("test", n, M) for n, M in views["test"].items()]
    for k, (split, name, M) in enumerate(items):
        seq = "seq-03" if split == "test" else ("seq-01" if k < 3 else "seq-02")
        d = dst / seq
        d.mkdir(exist_ok=True)
        stem = f"frame-{k % 3:06d}"
        _copy_up(src / "images" / name, d / f"{stem}.color.png")
        c2w = np.linalg.inv(np.vstack([M, [0, 0, 0, 1]]))
        np.savetxt(d / f"{stem}.pose.txt", c2w)
        depth = src / "depth" / split / (Path(name).stem + ".npy")
        if depth.is_file():
            z = cv2.resize(np.load(depth), (640, 480), interpolation=cv2.INTER_NEAREST)
            cv2.imwrite(str(d / f"{stem}.depth.png"), np.clip(z * 1000, 0, 65535).astype(np.uint16))
    return dst


def _mini_cambridge(src: Path, images: Path, models: Path) -> None:
    """hloc's form: seqN/frameNNNNN.png images; empty_all + model_train COLMAP models whose SIMPLE_RADIAL
    cameras are at half the image size; list_query.txt."""
    import pycolmap

    from stages.geometry import rigid_from_matrix

    views = _synth_views(src)
    names = {}
    for split, vs in views.items():
        for k, n in enumerate(vs):
            names[n] = f"seq{1 if split == 'train' else 2}/frame{k + 1:05d}.png"
            (images / names[n]).parent.mkdir(parents=True, exist_ok=True)
            _copy_up(src / "images" / n, images / names[n])
    for model, splits in (("empty_all", ("train", "test")), ("model_train", ("train",))):
        rec = pycolmap.Reconstruction()
        cam = pycolmap.Camera(model="SIMPLE_RADIAL", width=320, height=240, params=[262.5, 160, 120, 0.0], camera_id=1)
        rec.add_camera_with_trivial_rig(cam)
        i = 1
        for split in splits:
            for n, M in views[split].items():
                rec.add_image_with_trivial_frame(pycolmap.Image(name=names[n], camera_id=1, image_id=i),
                                                 rigid_from_matrix(M))
                i += 1
        (models / model).mkdir(parents=True)
        rec.write_text(str(models / model))
    (models / "list_query.txt").write_text("\n".join(names[n] for n in views["test"]) + "\n")


def _mini_scannetpp(src: Path, scene: Path) -> None:
    """dslr/resized_images + dslr/nerfstudio/transforms.json (OPENCV_FISHEYE, frames / test_frames, one
    frame marked is_bad) + dslr/train_test_lists.json. The fisheye coefficients are the Taylor series of
    tan(theta), so that this "fisheye" maps as the synth pinhole camera does (to < 0.05 px at these angles):
    the rendered pinhole images are then exact fisheye images of it."""
    from stages.geometry import make_camera
    from stages.geometry.nerfstudio import write_transforms

    views = _synth_views(src)
    cam = make_camera("OPENCV_FISHEYE", 640, 480, [525, 525, 320, 240, 1 / 3, 2 / 15, 17 / 315, 62 / 2835])
    img = scene / "dslr" / "resized_images"
    img.mkdir(parents=True)
    for split in views:
        for n in views[split]:
            _copy_up(src / "images" / n, img / n.replace("/", "_"))
    fr = {split: {n.replace("/", "_"): (M, cam) for n, M in views[split].items()} for split in views}
    tf = scene / "dslr" / "nerfstudio" / "transforms.json"
    tf.parent.mkdir(parents=True)
    write_transforms(tf, fr["train"], fr["test"])
    doc = json.loads(tf.read_text())
    doc["frames"].append({**doc["frames"][0], "file_path": "BAD.JPG", "is_bad": True})
    tf.write_text(json.dumps(doc))
    (scene / "dslr" / "train_test_lists.json").write_text(json.dumps({"train": list(fr["train"]) + ["BAD.JPG"],
                                                                      "test": list(fr["test"])}))


def _gsvisloc(*args):
    p = subprocess.run([sys.executable, "-m", "gsvisloc_cli", *map(str, args)], capture_output=True, text=True)
    assert p.returncode == 0, p.stderr[-2000:]
    return p


@pytest.fixture(scope="module")
def mini_layouts(mini_synth, tmp_path_factory):
    """The three mini datasets, adapted by `gsvisloc dataset`, each with the synth scene's 3DGS as scene.ply."""
    base = tmp_path_factory.mktemp("mini_layouts")
    _mini_7scenes(mini_synth, base / "raw7" / "stairs")
    _mini_cambridge(mini_synth, base / "rawcam" / "ShopFacade", base / "hloc" / "ShopFacade")
    _mini_scannetpp(mini_synth, base / "rawpp" / "0a5c013435")
    out = {"7scenes": base / "gs" / "stairs", "cambridge": base / "gs" / "ShopFacade",
           "scannetpp": base / "gs" / "0a5c013435"}
    _gsvisloc("dataset", "7scenes", base / "raw7" / "stairs", "-o", out["7scenes"], "--init-points", 500, "-q")
    _gsvisloc("dataset", "cambridge", base / "rawcam" / "ShopFacade", "--hloc-models", base / "hloc" / "ShopFacade",
              "-o", out["cambridge"], "-q")
    _gsvisloc("dataset", "scannetpp", base / "rawpp" / "0a5c013435", "-o", out["scannetpp"], "-q")
    for d in out.values():
        shutil.copyfile(mini_synth / "scene.ply", d / "scene.ply")
    return out


def test_adapters_keep_poses_and_intrinsics(mini_synth, mini_layouts):
    """Each adapter's gt and cameras equal the synth truth they were made from (pose conventions, camera
    rescaling, undistortion of a zero-distortion fisheye)."""
    from stages.geometry import read_poses, read_queries

    truth = _synth_views(mini_synth)
    t_centres = sorted(tuple(np.round(_centre(M), 6)) for M in truth["test"].values())
    for kind, d in mini_layouts.items():
        gt = {n: np.asarray(r.matrix()) for n, r in read_poses(d / "gt_test.txt").items()}
        assert sorted(tuple(np.round(_centre(M), 6)) for M in gt.values()) == t_centres, kind
        assert len(read_poses(d / "gt_train.txt")) == len(truth["train"]), kind  # the is_bad frame is left out
        for cam in read_queries(d / "queries_with_intrinsics.txt").values():
            K = np.asarray(cam.calibration_matrix())
            assert (cam.width, cam.height) == (640, 480), kind
            assert np.allclose(K[[0, 1, 0, 1], [0, 1, 2, 2]], [525, 525, 320, 240], rtol=1e-4), (kind, K)
    # Cambridge: the half-size SIMPLE_RADIAL camera was rescaled to the 640x480 files
    cams = read_queries(mini_layouts["cambridge"] / "queries_with_intrinsics.txt")
    assert {c.model.name for c in cams.values()} == {"SIMPLE_RADIAL"}
    # ScanNet++: written images are undistorted copies (this fisheye is a pinhole: nearly the same pixels)
    d = mini_layouts["scannetpp"]
    name = next(iter(read_queries(d / "queries_with_intrinsics.txt")))
    a = cv2.imread(str(d / "images" / name)).astype(float)
    b = cv2.resize(cv2.imread(str(mini_synth / "images" / name.replace("_", "/", 1))), (640, 480),
                   interpolation=cv2.INTER_NEAREST).astype(float)
    assert not (d / "images" / name).is_symlink() and np.abs(a - b).mean() < 4.0
    assert {c.model.name for c in read_queries(d / "queries_with_intrinsics.txt").values()} == {"PINHOLE"}


def _protocol(script, out, *args, train="--epochs 1"):
    p = subprocess.run([sys.executable, str(ROOT / "scripts" / script), "--out", str(out),
                        "--train-args", f"{train} --image-size 160x120 --seed 0",
                        "--localize-args", "--refine-iterations 1 --threshold 0", *map(str, args)],
                       capture_output=True, text=True)
    assert p.returncode == 0, p.stderr[-3000:] + p.stdout[-2000:]
    return p


def _check_table(out: Path, name: str, scenes: list[str]):
    summary = json.loads((out / f"{name}.json").read_text())
    assert set(summary) == set(scenes) | {"average"}
    for s in scenes:
        for k in ("pnp", "refined"):
            m = summary[s][k]
            assert 0.0 <= m["recall_5cm_5deg"] <= 1.0 and (m["median_t_cm"] == "inf" or m["median_t_cm"] >= 0)
    md = (out / f"{name}.md").read_text()
    assert all(f"| {s} |" in md for s in scenes) and "| **average** |" in md


def test_protocols_end_to_end(mini_layouts, tmp_path):
    sv, cam, pp = mini_layouts["7scenes"], mini_layouts["cambridge"], mini_layouts["scannetpp"]
    p = _protocol("protocol_single.py", tmp_path / "t1", "--scenes", sv)
    assert "Single-scene" in p.stdout
    _check_table(tmp_path / "t1", "single_scene", ["stairs"])
    n_queries = len((sv / "queries_with_intrinsics.txt").read_text().splitlines())
    lines = (tmp_path / "t1" / "stairs" / "localize" / "stairs" / "poses.txt").read_text().splitlines()
    poses = [x for x in lines if not x.startswith("#")]  # a failed or unverified query also has a '#' line
    assert len(poses) <= n_queries and len({x.split()[0] for x in poses}) == len(poses)
    # rerunning skips finished training and reuses localize's outputs
    p = _protocol("protocol_single.py", tmp_path / "t1", "--scenes", sv)
    assert "gsvisloc train" not in p.stdout
    # multi and cross: one training step each (--minutes 0 stops after the first step with a checkpoint)
    _protocol("protocol_multi.py", tmp_path / "t3", "--scenes", sv, cam, train="--epochs 1 --minutes 0")
    _check_table(tmp_path / "t3", "multi_scene", ["stairs", "ShopFacade"])
    ckpt = json.loads((tmp_path / "t3" / "multi" / "last.json").read_text())
    assert ckpt["train"]["config"]["mode"] == "multi" and ckpt["model"]["fine_level"] is False  # coarse-only
    _protocol("protocol_cross.py", tmp_path / "t4", "--train", sv, "--val", cam, "--test", pp,
              train="--epochs 1 --minutes 0")
    _check_table(tmp_path / "t4", "cross_scene", ["0a5c013435"])
    # a test scene that is also trained on is refused with one line and exit code 2
    p = subprocess.run([sys.executable, str(ROOT / "scripts" / "protocol_cross.py"), "--out", str(tmp_path / "bad"),
                        "--train", str(sv), "--val", str(cam), "--test", str(sv)], capture_output=True, text=True)
    assert p.returncode == 2 and "must not be trained on" in p.stderr


def test_the_dataset_readers_do_not_import_scene_assembly():
    """Data flows one way: the readers (stages.datasets) sit below scene assembly (stages.data.scenes), which
    imports them; importing every reader alone must not load stages.data."""
    import subprocess
    import sys

    mods = ["stages.datasets", "stages.datasets.inria", "stages.datasets.splatfacto", "stages.datasets.views"]
    code = ("import sys\n" + "".join(f"import {m}\n" for m in mods)
            + "print(sorted(m for m in sys.modules if m.startswith('stages.data.') or m == 'stages.data'))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]", out.stdout
    # and scene assembly still reads INRIA folders through them
    out = subprocess.run([sys.executable, "-c", "import stages.data.scenes as s, stages.datasets.views as v; "
                          "print(s.View is v.View)"], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "True"
