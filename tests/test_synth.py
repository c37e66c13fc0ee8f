"""Tests of ``synth``: synthetic posed 3DGS scenes (files, conventions, statistics, determinism)."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

pycolmap = pytest.importorskip("pycolmap")

from stages import synth  # noqa: E402
from stages.geometry import read_poses, read_queries, rotmat_from_wxyz  # noqa: E402


@pytest.fixture(scope="module")
def tiny_room(tmp_path_factory) -> Path:
    return synth.run(synth.preset("tiny", seed=0), tmp_path_factory.mktemp("room") / "out")


@pytest.fixture(scope="module")
def tiny_object(tmp_path_factory) -> Path:
    return synth.run(synth.preset("tiny", seed=0, kind="object"), tmp_path_factory.mktemp("object") / "out")


@pytest.fixture(scope="module")
def medium_scenes():
    """Scenes of 30k Gaussians (built, not rendered) for the statistics."""
    out = {}
    for kind in synth.KINDS:
        out[kind] = synth.build(synth.preset("default", kind=kind, seed=5, num_gaussians=30_000,
                                             num_train=12, num_test=6))
    return out


def _matrix(rigid) -> np.ndarray:
    return np.asarray(rigid.matrix(), np.float64)


@pytest.mark.parametrize("which", ["tiny_room", "tiny_object"])
def test_colmap_model_matches_hloc_files(which, request):
    out = request.getfixturevalue(which)
    meta = json.loads((out / "synth.json").read_text())
    assert meta["camera"] == "PINHOLE 160 120 131.25 131.25 80.0 60.0"
    for split, sub, n in (("train", "sparse/0", 4), ("test", "sparse_test/0", 2)):
        rec = pycolmap.Reconstruction(str(out / sub))
        assert rec.num_cameras() == 1 and rec.num_images() == n
        cam = next(iter(rec.cameras.values()))
        assert cam.model.name == "PINHOLE" and (cam.width, cam.height) == (160, 120)
        assert np.allclose(cam.params, [131.25, 131.25, 80.0, 60.0])
        gt = read_poses(out / f"gt_{split}.txt")
        assert list(gt) == [f"{split}/{i:03d}.png" for i in range(n)]
        for image in rec.images.values():
            assert np.allclose(_matrix(image.cam_from_world()), _matrix(gt[image.name]), atol=1e-9)
            assert (out / "images" / image.name).is_file()
            assert (out / "depth" / image.name).with_suffix(".npy").is_file() == (split == "train")
    queries = read_queries(out / "queries_with_intrinsics.txt")
    assert list(queries) == ["test/000.png", "test/001.png"]
    assert all(np.allclose(q.params, [131.25, 131.25, 80.0, 60.0]) and q.width == 160 for q in queries.values())


def test_points3D_tracks_reproject(tiny_room, tiny_object):
    total = 0
    for out in (tiny_room, tiny_object):
        rec = pycolmap.Reconstruction(str(out / "sparse/0"))
        total += rec.num_points3D()
        for pid, pt in rec.points3D.items():
            assert pt.track.length() >= 2
            for el in pt.track.elements:
                image = rec.images[el.image_id]
                xy = image.points2D[el.point2D_idx].xy
                assert image.points2D[el.point2D_idx].point3D_id == pid
                proj = image.camera.img_from_cam(image.cam_from_world() * pt.xyz)
                assert np.allclose(proj, xy, atol=1e-3)
    assert total > 0


def test_rerender_reproduces_saved_views(tiny_room):
    import cv2

    from stages.gaussians import read_ply
    from stages.raster import render

    g = read_ply(tiny_room / "scene.ply")
    rec = pycolmap.Reconstruction(str(tiny_room / "sparse/0"))
    for image in rec.images.values():
        out = render(g, image.camera, image.cam_from_world())
        saved = cv2.imread(str(tiny_room / "images" / image.name), cv2.IMREAD_UNCHANGED)[..., ::-1].astype(int)
        ours = np.round(np.clip(out.rgb_HW3, 0, 1) * 255).astype(int)
        diff = np.abs(saved - ours)
        assert diff.max() <= 2 and (diff > 1).mean() < 1e-3, image.name
        depth = np.load((tiny_room / "depth" / image.name).with_suffix(".npy"))
        assert depth.dtype == np.float32 and depth.shape == (120, 160)
        assert np.allclose(depth, out.depth_HW, rtol=1e-3, atol=1e-4)
        assert (depth > 0).mean() > 0.99  # a room view is full of surfaces, no holes to the background


def test_same_seed_same_bytes_other_seed_differs(tiny_room, tmp_path):
    again = synth.run(synth.preset("tiny", seed=0), tmp_path / "again")
    for name in ("scene.ply", "gt_train.txt", "gt_test.txt", "queries_with_intrinsics.txt",
                 "images/train/000.png", "images/test/001.png"):
        assert (again / name).read_bytes() == (tiny_room / name).read_bytes(), name
    other = synth.run(synth.preset("tiny", seed=1), tmp_path / "other")
    assert (other / "scene.ply").read_bytes() != (tiny_room / "scene.ply").read_bytes()
    a, b = read_poses(other / "gt_train.txt"), read_poses(tiny_room / "gt_train.txt")
    assert not np.allclose(_matrix(a["train/000.png"]), _matrix(b["train/000.png"]))


@pytest.mark.parametrize("kind", synth.KINDS)
def test_gaussian_statistics(kind, medium_scenes):
    scene, _, _ = medium_scenes[kind]
    g = scene.gaussians
    n = len(g)
    assert 0.9 * 30_000 < n < 1.1 * 30_000
    assert 0.80 <= (g.opacities_N >= 0.9).mean() <= 0.90
    assert np.all((g.opacities_N > 0) & (g.opacities_N < 1))
    # floaters: faint, round-ish, 1-3 % of the scene
    s = np.sort(g.scales_N3, axis=1)
    round_faint = (g.opacities_N < 0.3) & (s[:, 0] / s[:, 2] > 0.2)
    assert 0.01 * n <= round_faint.sum() <= 0.03 * n
    assert 0.01 * n <= scene.info["num_floaters"] <= 0.03 * n
    # flat splats, sized to the sampling spacing, with a spread of sizes
    surface = g.opacities_N >= 0.9
    assert np.median(s[surface, 0] / s[surface, 2]) < 0.1
    d = scene.info["spacing"]["main" if kind == "room" else "object"]
    assert 0.4 * d < np.median(s[surface, 2]) < 3.0 * d if kind == "room" else True
    spread = np.log(s[surface, 2])
    assert np.std(spread) > 0.2
    # quaternions are unit and the smallest axis is the surface normal (room floor: world z)
    assert np.allclose(np.linalg.norm(g.quats_N4, axis=1), 1, atol=1e-5)
    if kind == "room":
        floor = surface & (np.abs(g.means_N3[:, 2]) < 0.005)
        assert floor.sum() > 100
        R = rotmat_from_wxyz(g.quats_N4[floor])
        smallest = np.argmin(g.scales_N3[floor], axis=1)
        axis = R[np.arange(len(R)), :, smallest]
        assert np.all(np.abs(axis[:, 2]) > 0.999)
    # SH: degree 3, small view-dependent terms next to the DC
    assert g.sh_degree == 3
    rest = g.sh_NK3[:, 1:]
    assert 0.005 < np.abs(rest).mean() < 0.2 * np.abs(g.sh_NK3[:, 0]).mean()
    # colours vary: many distinct textures
    families = {s_["texture"] for s_ in scene.info["surfaces"]}
    assert len(families) >= 3


@pytest.mark.parametrize("kind", synth.KINDS)
def test_camera_paths(kind, medium_scenes):
    scene, (train, train_info), (test, test_info) = medium_scenes[kind]
    for P in (train, test):
        R = P[:, :, :3]
        assert np.allclose(R @ np.transpose(R, (0, 2, 1)), np.eye(3), atol=1e-9)
        assert np.allclose(np.linalg.det(R), 1)
        C = -np.einsum("nji,nj->ni", R, P[:, :, 3])
        assert scene.free(C).all()
        step = np.linalg.norm(np.diff(C, axis=0), axis=1)
        assert step.max() < 6 * np.median(step)  # smooth: no jumps
        fwd = R[:, 2, :]  # optical axes in world: the camera looks at content, roughly level
        assert np.all(np.abs(fwd[:, 2]) < 0.8)
    C_train = -np.einsum("nji,nj->ni", train[:, :, :3], train[:, :, 3])
    C_test = -np.einsum("nji,nj->ni", test[:, :, :3], test[:, :, 3])
    nearest = np.min(np.linalg.norm(C_test[:, None] - C_train[None], axis=2), axis=1)
    assert np.median(nearest) > 0.05
    if kind == "object":
        r_train = np.linalg.norm(C_train[:, :2] - scene.centre[:2], axis=1).mean()
        r_test = np.linalg.norm(C_test[:, :2] - scene.centre[:2], axis=1).mean()
        assert abs(r_test / r_train - 1) > 0.12


def test_textures_vary_per_seed():
    from stages.synthlib.textures import FAMILIES, random_texture

    uv = np.random.default_rng(0).uniform(0, 2, (2000, 2))
    for fam in FAMILIES:
        a = random_texture(np.random.default_rng(1), fam)[1](uv)
        b = random_texture(np.random.default_rng(2), fam)[1](uv)
        assert a.shape == (2000, 3) and np.all((a >= 0) & (a <= 1)), fam
        assert a.std(axis=0).max() > 0.005, fam  # not a flat colour
        assert not np.allclose(a, b), fam


def test_cli(tmp_path):
    from typer.testing import CliRunner

    from gsvisloc_cli.app import app

    runner = CliRunner()
    out = tmp_path / "cli"
    res = runner.invoke(app, ["synth", str(out), "--tiny", "--kind", "object", "--seed", "3", "--json", "-q"])
    assert res.exit_code == 0, res.output
    meta = json.loads(res.stdout)
    assert meta["kind"] == "object" and meta["seed"] == 3 and meta["counts"]["train_views"] == 4
    assert meta["seconds"]["total"] < 10
    res = runner.invoke(app, ["synth", str(out), "--tiny"])
    assert res.exit_code == 2 and "--overwrite" in res.output
    res = runner.invoke(app, ["synth", str(tmp_path / "bad"), "--tiny", "--kind", "castle"])
    assert res.exit_code == 2 and "castle" in res.output


def test_pose_convention_against_scene_geometry(tmp_path):
    """gt_train.txt is cam_from_world: its camera centres lie in the room, and the saved depth along each
    optical axis equals the analytic distance to the first solid the ray meets. (20k Gaussians: the
    tiny preset's 20 cm splats smear depth too much for a tight check.)"""
    cfg = synth.preset("tiny", seed=0, num_gaussians=20_000)
    out = synth.run(cfg, tmp_path / "conv")
    scene, _, _ = synth.build(cfg)
    W, D, H = json.loads((out / "synth.json").read_text())["layout"]["room_size"]
    errors = []
    for name, rigid in read_poses(out / "gt_train.txt").items():
        M = _matrix(rigid)
        R, t = M[:, :3], M[:, 3]
        C = -R.T @ t
        assert 0 < C[0] < W and 0 < C[1] < D and 0 < C[2] < H
        depth = np.load((out / "depth" / name).with_suffix(".npy"))
        axis = R[2]  # the optical axis in world coordinates
        hit = scene.raycast(C[None], axis[None])[0]
        errors.append(abs(np.median(depth[58:62, 78:82]) - hit) / hit)
    assert np.median(errors) < 0.05 and max(errors) < 0.15, errors
