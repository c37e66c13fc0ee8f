"""The training-free render map: its artifact, matching against it, and a scene with no texture."""
import json
from dataclasses import replace

import h5py
import numpy as np
import pytest
from typer.testing import CliRunner

from gsvisloc_cli.app import app
from stages import pnp, render_map
from stages.errors import InputError

runner = CliRunner()


@pytest.fixture(scope="module")
def room_map(small_room, tmp_path_factory):
    cfg = render_map.RenderMapConfig(extra_views=0, max_side=320)
    out = tmp_path_factory.mktemp("rmap") / "render_map.h5"
    return render_map.build(cfg, small_room, out), cfg


def test_render_map_schema_and_provenance(room_map, small_room):
    from stages.artifacts import scene_digest

    path, cfg = room_map
    with h5py.File(path, "r") as f:
        assert f.attrs["format"] == "render_map" and int(f.attrs["schema_version"]) == 1
        assert f.attrs["scene_id"] == scene_digest(small_room / "scene.ply")
        X, D, V, KP = f["points3D"][...], f["descriptors"][...], f["view_index"][...], f["keypoints"][...]
        M = f["views/cam_from_world"][...]
        names = [n.decode() if isinstance(n, bytes) else n for n in f["views/names"][...]]
        assert json.loads(f.attrs["config"]) == cfg.to_json()
        assert json.loads(f.attrs["inputs"])["cameras"]["count"] == 2
    gt = [ln.split()[0] for ln in (small_room / "gt_train.txt").read_text().splitlines() if ln.strip()]
    assert names == sorted(gt) and M.shape == (2, 3, 4)
    assert D.dtype == np.uint8 and D.shape == (len(X), 128) and X.shape == (len(X), 3) and len(X) > 100
    assert V.dtype == np.int32 and set(np.unique(V)) == {0, 1} and KP.shape == (len(X), 2)
    # each point lies where its own view saw it: it projects back onto its keypoint
    from stages.geometry import parse_camera
    from stages.geometry.cameras import project

    with h5py.File(path, "r") as f:
        cams = [parse_camera(c.decode() if isinstance(c, bytes) else c) for c in f["views/cameras"][...]]
    for v in (0, 1):
        uv, front = project(cams[v], M[v], X[V == v])
        assert front.all() and np.abs(uv - KP[V == v]).max() < 1e-2
    # cached: the same build is not redone; another config without --overwrite is refused
    mtime = path.stat().st_mtime_ns
    assert render_map.build(cfg, small_room, path) == path and path.stat().st_mtime_ns == mtime
    with pytest.raises(InputError, match="overwrite"):
        render_map.build(render_map.RenderMapConfig(extra_views=0, max_side=256), small_room, path)


def _blobs(rng, n=6000):
    """An object with no surroundings: three textured spheres of Gaussians, 0.3 in radius, 1.5 apart."""
    from stages.gaussians.model import Gaussians

    centres = np.array([[1.5, 0, 0], [-1.5, 0, 0], [0, 1.5, 0.2]])
    d = rng.normal(size=(n, 3))
    X = centres[rng.integers(0, 3, n)] + 0.3 * d / np.linalg.norm(d, axis=1, keepdims=True)
    sh = np.zeros((n, 1, 3), np.float32)
    sh[:, 0] = rng.uniform(-1.5, 1.5, (n, 3))
    return Gaussians(X.astype(np.float32), np.tile(np.float32([1, 0, 0, 0]), (n, 1)),
                     np.full((n, 3), 0.03, np.float32), np.full(n, 0.95, np.float32), sh)


def test_map_tells_a_room_from_an_object(small_room, rng):
    from stages.gaussians import load_gaussians

    room, obj = load_gaussians(small_room / "scene.ply"), _blobs(rng)
    assert render_map.is_inside(room, render_map.scene_frame(room)[0])
    assert not render_map.is_inside(obj, render_map.scene_frame(obj)[0])
    cfg = render_map.RenderMapConfig(num_views=12, max_side=160)
    centre, _ = render_map.scene_frame(obj)
    views = render_map.sampled_views(obj, cfg, "orbit")
    assert len(views) == 12
    for _, cam, P in views:  # every orbit camera looks at the object's centre from outside it
        Xc = P[:, :3] @ centre + P[:, 3]
        assert Xc[2] > 0.6 and np.linalg.norm(Xc[:2]) < 1e-6 * Xc[2]
    inside = render_map.sampled_views(room, replace(cfg, num_views=24), "inside")
    assert len(inside) == 24
    from stages.raster import render

    for _, cam, P in inside[:6]:  # placed in the free space: surfaces all round, none against the camera
        r = render(room, cam, P)
        assert (r.alpha_HW > 0.5).mean() > 0.8 and np.percentile(r.depth_HW[r.alpha_HW > 0.5], 2) > 0.1


def test_localize_with_the_render_map_needs_no_model(small_room, tmp_path):
    from stages.evaluate import pose_errors
    from stages.geometry import read_poses

    out = tmp_path / "loc"
    r = runner.invoke(app, ["localize", "--scene", str(small_room), "--queries",
                            str(small_room / "queries_with_intrinsics.txt"), "--images", str(small_room / "images"),
                            "--map", "render", "--map-extra-views", "60", "-o", str(out), "--json", "-q"])
    assert r.exit_code == 0, r.output
    res = json.loads(r.stdout)
    assert (out / "render_map.h5").is_file() and not (out / "scene_feats.h5").exists()
    with h5py.File(out / "matches.h5", "r") as f:
        assert "model_id" not in f.attrs
        for n in ("test/000.png", "test/001.png", "test/002.png", "test/003.png"):
            kp = f[n]["keypoints"][...]
            assert len(kp) > 0 and (kp >= 0).all() and (kp[:, 0] < 320).all() and (kp[:, 1] < 240).all()
            assert float(f[n].attrs["pixel_error"]) == render_map.SIFT_PIXEL_ERROR
    with h5py.File(out / "matches_guided.h5", "r") as f:  # matched again around the first PnP's poses
        first = pnp.read_results(out / "poses.h5")
        assert json.loads(f.attrs["config"])["guided"] and any(r["success"] for r in first.values())
        assert all(bool(f[n].attrs["guided"]) == r["success"] for n, r in first.items())
    with h5py.File(out / "poses.h5", "r") as f:  # pnp took the SIFT threshold, not the network default
        assert all(float(f[n].attrs["max_error"]) == render_map.SIFT_PIXEL_ERROR for n in res["queries"])
    gt, est = read_poses(small_room / "gt_test.txt"), read_poses(out / "poses.txt")
    close = [n for n in gt if n in est and
             pose_errors(np.asarray(est[n].matrix()), np.asarray(gt[n].matrix()))[0] < 0.05]
    assert len(close) >= 2, close
    for n, q in res["queries"].items():  # a pose refinement did not confirm says so
        assert n in close or q["reason"]


def test_a_scene_with_no_texture_says_too_few_features(small_room, tmp_path):
    """A flat-colour 3DGS and photos of it: every query fails with "too few features", none gets a pose."""
    import shutil

    from stages.gaussians import load_gaussians
    from stages.gaussians.ply import write_ply
    from stages.geometry import read_poses, read_queries
    from stages.raster import render
    from stages.raster.views import write_image

    flat = tmp_path / "flat"
    shutil.copytree(small_room, flat, ignore=shutil.ignore_patterns("images", "depth"))
    g = load_gaussians(small_room / "scene.ply")
    g.sh_NK3[:] = 0.0
    g.sh_NK3[:, 0] = 0.3  # one colour everywhere
    g.opacities_N[:] = 0.99
    write_ply(flat / "scene.ply", g)
    gt, cams = read_poses(small_room / "gt_test.txt"), read_queries(small_room / "queries_with_intrinsics.txt")
    for n, pose in gt.items():
        write_image(flat / "images" / n, render(g, cams[n], np.asarray(pose.matrix())).rgb_HW3)
    out = tmp_path / "loc"
    r = runner.invoke(app, ["localize", "--scene", str(flat), "--queries", str(flat / "queries_with_intrinsics.txt"),
                            "--images", str(flat / "images"), "--map", "render", "--map-extra-views", "0", "-o",
                            str(out), "--json", "-q"])
    assert r.exit_code == 0, r.output
    res = json.loads(r.stdout)["queries"]
    assert len(res) == 4
    for n, q in res.items():
        assert not q["success"] and "too few features" in q["reason"], (n, q)
    text = (out / "poses.txt").read_text()
    assert text.count("too few features") == 4 and not [ln for ln in text.splitlines() if not ln.startswith("#")]


def test_match_cli_takes_a_render_map_and_refuses_a_model(room_map, small_room, tmp_path):
    path, _ = room_map
    q = small_room / "queries_with_intrinsics.txt"
    r = runner.invoke(app, ["match", "--scene", str(path), "--queries", str(q), "--images", str(small_room / "images"),
                            "-o", str(tmp_path / "m.h5"), "--json", "-q"])
    assert r.exit_code == 0, r.output
    assert json.loads(r.stdout)["num_queries"] == 4
    r = runner.invoke(app, ["match", "--scene", str(path), "--queries", str(q), "--images", str(small_room / "images"),
                            "-o", str(tmp_path / "m2.h5"), "--model", str(tmp_path / "x.safetensors")])
    assert r.exit_code != 0 and "render map" in r.output


def test_nearest_neighbour_blocks_give_the_same_matches(monkeypatch, rng):
    """The nearest-neighbour search in blocks (the memory bound of a large map) finds what one block finds; a query
    descriptor copied from view 2's points retrieves view 2 first and matches those points."""
    n_views, per = 5, 60
    m = {"descriptors": rng.integers(0, 256, (n_views * per, 128)).astype(np.uint8),
         "points3D": rng.normal(size=(n_views * per, 3)).astype(np.float32),
         "view_index": np.repeat(np.arange(n_views), per).astype(np.int32), "num_views": n_views}
    index = render_map.MapIndex(m)
    q = m["descriptors"][2 * per:3 * per].astype(np.float32) + rng.normal(0, 2, (per, 128))
    cfg = render_map.RenderMatchConfig(retrieval=2)
    one = render_map.match_features(index, q, cfg)
    monkeypatch.setattr(render_map, "NN_BLOCK", 7 * len(index.D))  # 7 query rows a block
    blocks = render_map.match_features(index, q, cfg)
    for a, b in zip(one, blocks):
        assert np.array_equal(a, b)
    qi, mi, _, top = one
    assert top[0] == 2 and len(qi) >= per * 0.9 and np.array_equal(mi[qi < per][:10] // per, np.full(10, 2))
    assert np.array_equal(mi[:len(qi)][:per] % per, qi[:per])


def test_localize_map_flags_refuse_what_does_not_apply(small_room, tmp_path):
    base = ["localize", "--scene", str(small_room), "--queries", str(small_room / "queries_with_intrinsics.txt"),
            "--images", str(small_room / "images"), "-o", str(tmp_path / "o")]
    r = runner.invoke(app, base + ["--map", "atlas"])
    assert r.exit_code == 2 and "--map 'atlas'" in r.output and "network, render" in r.output
    r = runner.invoke(app, base + ["--map", "render", "--model", str(tmp_path / "m.safetensors")])
    assert r.exit_code == 2 and "uses no model" in r.output
    r = runner.invoke(app, ["encode-scene", "--map", "render", str(small_room), "--map-views", "orbit",
                            "--map-num-views", "0", "-o", str(tmp_path / "x.h5")])
    assert r.exit_code != 0 and not (tmp_path / "x.h5").exists()
