"""encode-scene and match end to end with random weights: well-formed outputs (accuracy belongs to training)."""
import json
import warnings

import cv2
import h5py
import numpy as np
import pytest
import torch
import typer
from typer.testing import CliRunner

from gsvisloc_cli.app import app
from stages import encode_scene, match, prep_gs
from stages.errors import InputError
from stages.gaussians import write_ply
from stages.gaussians.random import random_gaussians
from stages.geometry import parse_camera, write_queries
from stages.nets.config import preset
from stages.nets.model import GSVisLoc
from stages.nets.weights import save_model

runner = CliRunner()


@pytest.fixture(scope="module")
def model_path(tmp_path_factory):
    cfg = preset("cpu").with_(num_gaussians=4000, num_points=300, image_width=160, image_height=120)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.manual_seed(0)
        net = GSVisLoc(cfg)
    return save_model(net, tmp_path_factory.mktemp("model") / "tiny.safetensors")


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    d = tmp_path_factory.mktemp("scene")
    g = random_gaussians(6000, 1, seed=3)
    g.opacities_N[:] = np.maximum(g.opacities_N, 0.95)
    ply = write_ply(d / "scene.ply", g)
    rng = np.random.default_rng(0)
    for name in ("a.png", "sub/b.png", "c.png"):
        (d / "images" / name).parent.mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(d / "images" / name), rng.integers(0, 255, (240, 320, 3), dtype=np.uint8))
    cam = parse_camera("PINHOLE 320 240 260 260 160 120")
    write_queries(d / "queries.txt", {"a.png": cam, "sub/b.png": cam, "c.png": cam})
    return d, ply, g


def test_match_single_query_cli(tmp_path, scene, model_path):
    d, ply, g = scene
    out = tmp_path / "m.h5"
    r = runner.invoke(app, ["match", "--scene", str(ply), "--query", str(d / "images" / "a.png"), "--camera",
                            "PINHOLE 320 240 260 260 160 120", "--model", str(model_path), "-o", str(out),
                            "--threshold", "0", "--json", "-q"])
    assert r.exit_code == 0, r.output
    s = json.loads(r.stdout)
    assert s["num_queries"] == 1 and s["matches_per_query"]["a.png"] > 0
    assert (tmp_path / "m_scene.h5").exists() and (tmp_path / "m_scene_feats.h5").exists()  # cached stages
    lo, hi = g.means_N3.min(0), g.means_N3.max(0)
    with h5py.File(out) as f:
        grp = f["a.png"]
        kp, X = grp["keypoints"][...], grp["points3D"][...]
        assert kp.dtype == np.float32 and X.dtype == np.float32 and len(kp) == len(X) == len(grp["scores"])
        # keypoints in original pixels (the network ran at 160x120)
        assert (kp >= 0).all() and (kp[:, 0] <= 320).all() and (kp[:, 1] <= 240).all()
        assert kp[:, 0].max() > 160 or kp[:, 1].max() > 120 or len(kp) < 5
        assert (X >= lo - 1e-4).all() and (X <= hi + 1e-4).all()
        assert grp.attrs["camera"].startswith("PINHOLE 320 240")
        assert f.attrs["scene_id"] == h5py.File(tmp_path / "m_scene.h5").attrs["scene_id"]



def test_fine_readout_flag_moves_the_keypoints_not_the_matches(tmp_path, scene, model_path):
    d, ply, _ = scene
    base = ["match", "--scene", str(ply), "--query", str(d / "images" / "a.png"), "--camera",
            "PINHOLE 320 240 260 260 160 120", "--model", str(model_path), "--threshold", "0", "-q"]
    got = {}
    for readout in ("mean", "peak"):
        out = tmp_path / f"{readout}.h5"
        r = runner.invoke(app, base + ["-o", str(out), "--fine-readout", readout])
        assert r.exit_code == 0, r.output
        with h5py.File(out) as f:
            grp = f["a.png"]
            got[readout] = grp["keypoints"][...], grp["points3D"][...]
            assert json.loads(f.attrs["config"])["fine_readout"] == readout
    (kp_m, X_m), (kp_p, X_p) = got["mean"], got["peak"]
    assert len(kp_m) == len(kp_p) > 0 and np.array_equal(X_m, X_p)  # the same coarse matches
    assert np.abs(kp_m - kp_p).max() > 0.1  # placed differently within their windows
    assert np.abs(kp_m - kp_p).max() < 2 * 8 * 2  # but within the same window (8 px cells at 160 -> 320)
    r = runner.invoke(app, base + ["-o", str(tmp_path / "bad.h5"), "--fine-readout", "max"])
    assert r.exit_code == 2 and "mean or peak" in r.output

def test_match_batch_resume_and_shard(tmp_path, scene, model_path):
    d, ply, _ = scene
    sh = prep_gs.run(prep_gs.PrepConfig(), ply, tmp_path / "s.h5")
    feats = encode_scene.run(encode_scene.EncodeConfig(), sh, model_path, tmp_path / "f.h5")
    with h5py.File(feats) as f:
        assert f["points"].shape[0] == f["features"].shape[0] and f["features"].shape[1] == 256
        assert f.attrs["model_id"] and f.attrs["scene_id"] == h5py.File(sh).attrs["scene_id"]
    from stages.geometry import read_queries

    q = read_queries(d / "queries.txt")
    cfg = match.MatchConfig(threshold=0.0)
    out = match.run(cfg, feats, q, d / "images", model_path, tmp_path / "m.h5", shard=(1, 2))
    assert match.summary(out)["num_queries"] == 1  # sorted: a.png, c.png, sub/b.png -> shard 1/2 = c.png
    assert "c.png" in h5py.File(out)
    with pytest.raises(InputError, match="other inputs or settings"):  # different query selection
        match.run(cfg, feats, q, d / "images", model_path, tmp_path / "m.h5")
    out = match.run(cfg, feats, q, d / "images", model_path, tmp_path / "all.h5")
    s = match.summary(out)
    assert s["num_queries"] == 3 and "sub" in h5py.File(out) and "b.png" in h5py.File(out)["sub"]
    mtime = out.stat().st_mtime_ns
    match.run(cfg, feats, q, d / "images", model_path, tmp_path / "all.h5")  # all done: nothing rewritten
    assert out.stat().st_mtime_ns == mtime


def test_match_bad_inputs(tmp_path, scene, model_path):
    d, ply, _ = scene
    base = ["match", "--scene", str(ply), "--model", str(model_path), "-o", str(tmp_path / "m.h5")]
    r = runner.invoke(app, base)
    assert r.exit_code == 2 and "exactly one of --query" in r.stderr
    r = runner.invoke(app, base + ["--query", str(d / "images" / "a.png"), "--camera", "PINHOLE 640 480 1 1 1 1"])
    assert r.exit_code == 2 and "image is 320x240 but --camera says 640x480" in r.stderr
    r = runner.invoke(app, base + ["--query", str(d / "nope.png")])
    assert r.exit_code == 2 and "no such image file" in r.stderr
    r = runner.invoke(app, ["match", "--scene", str(ply), "--model", str(tmp_path / "x.safetensors"),
                            "--query", str(d / "images" / "a.png"), "-o", str(tmp_path / "m.h5")])
    assert r.exit_code == 2 and "model checkpoint file not found" in r.stderr


def test_match_without_camera_warns_fov(tmp_path, scene, model_path):
    d, ply, _ = scene
    r = runner.invoke(app, ["match", "--scene", str(ply), "--query", str(d / "images" / "a.png"), "--model",
                            str(model_path), "-o", str(tmp_path / "m.h5")])
    assert r.exit_code == 0, r.output
    assert "60 degree horizontal field of view" in r.stderr
    cam = h5py.File(tmp_path / "m.h5")["a.png"].attrs["camera"].split()
    assert cam[0] == "SIMPLE_PINHOLE" and float(cam[3]) == pytest.approx(160 / np.tan(np.radians(30)))


def test_single_query_intrinsics_from_exif(tmp_path):
    from PIL import Image

    from stages.images import DEFAULT_FOV_DEG, single_query_camera

    img = Image.fromarray(np.zeros((300, 400, 3), np.uint8))
    exif = Image.Exif()
    exif.get_ifd(0x8769)[0xA405] = 28  # FocalLengthIn35mmFilm
    img.save(tmp_path / "e.jpg", exif=exif)
    cam, note = single_query_camera(tmp_path / "e.jpg", None)
    assert cam.model.name == "SIMPLE_PINHOLE" and cam.params[0] == pytest.approx(28 / 35 * 400)
    assert "EXIF" in note
    img.save(tmp_path / "n.png")
    cam, note = single_query_camera(tmp_path / "n.png", None)
    assert cam.params[0] == pytest.approx(200 / np.tan(np.radians(DEFAULT_FOV_DEG / 2))) and "60 degree" in note
    cam, note = single_query_camera(tmp_path / "n.png", "PINHOLE 400 300 300 300 200 150")
    assert note is None and cam.model.name == "PINHOLE"


def test_match_scales_each_axis_variance_by_its_own_resize(tmp_path, scene, model_path):
    """Issue 13 bug: the heatmap variance was scaled by sx * sy; an anisotropic resize (320 x 240 photo at a
    160 x 160 network input: sx = 2, sy = 1.5) scales the x variance by sx^2 and the y variance by sy^2."""
    d, ply, _ = scene
    from stages.encode_scene import load_features
    from stages.images import read_rgb
    from stages.nets.weights import load_model

    out = tmp_path / "m.h5"
    match.run(match.MatchConfig(threshold=0.0, image_width=160, image_height=160), ply,
              {"a.png": parse_camera("PINHOLE 320 240 260 260 160 120")}, d / "images", model_path, out,
              scene_samples=1)
    net, _ = load_model(model_path)
    sf = load_features(tmp_path / "m_scene_feats.h5")
    assert sf["sample_sizes"].tolist() == [len(sf["points"])]
    with torch.no_grad():
        o = net(match._to_tensor(read_rgb(d / "images" / "a.png"), 160, 160, "cpu"), torch.as_tensor(sf["points"]),
                torch.as_tensor(sf["features"]), torch.as_tensor(sf["pe_centre"][0], dtype=torch.float32),
                float(sf["pe_extent"][0]), threshold=0.0, anchor_SA=torch.as_tensor(sf["anchor_features"]))
    var = o["var"].numpy()
    assert len(var) >= 2 and not np.allclose(var[:, 0], var[:, 1])  # anisotropic heatmaps: the check can fail
    with h5py.File(out) as f:
        got = f["a.png"]["variance"][...]
    np.testing.assert_allclose(got, var[:, 0] * 4 + var[:, 1] * 2.25, rtol=1e-5)
    assert not np.allclose(got, (var[:, 0] + var[:, 1]) * 3.0, rtol=1e-3)  # sx * sy * total differs


def _net_matches(net, rgb, sf, rows, k):
    """The network's matches of one image against sample k (rows [a, b) of scene_feats), original pixels."""
    a, b = rows
    with torch.no_grad():
        o = net(match._to_tensor(rgb, 160, 120, "cpu"), torch.as_tensor(sf["points"][a:b]),
                torch.as_tensor(sf["features"][a:b]), torch.as_tensor(sf["pe_centre"][k], dtype=torch.float32),
                float(sf["pe_extent"][k]), threshold=0.0, anchor_SA=torch.as_tensor(sf["anchor_features"][a:b]))
    return o["xy"].numpy() * 2.0, o["j"].numpy() + a, o["mconf"].numpy()


def test_scene_samples_are_encoded_apart_and_their_matches_pooled(tmp_path, scene, model_path):
    """A scene with more Gaussians (6,000) than the model takes (4,000) is encoded as K seeded subsamples, one after
    the other; match pools each sample's matches, sorted by score, with point_ids into the concatenated rows."""
    from stages.encode_scene import load_features
    from stages.images import read_rgb
    from stages.nets.weights import load_model

    d, ply, _ = scene
    sh = prep_gs.run(prep_gs.PrepConfig(), ply, tmp_path / "s.h5")
    one = load_features(encode_scene.run(encode_scene.EncodeConfig(samples=1), sh, model_path, tmp_path / "f1.h5"))
    three = load_features(encode_scene.run(encode_scene.EncodeConfig(samples=3), sh, model_path, tmp_path / "f3.h5"))
    sizes = three["sample_sizes"]
    assert len(sizes) == 3 and sizes.sum() == len(three["points"]) == len(three["features"])
    assert three["pe_centre"].shape == (3, 3) and three["pe_extent"].shape == (3,)
    ends = np.cumsum(sizes)
    rows = list(zip(ends - sizes, ends))
    # the first sample is the one-sample encoding (seed 0); the others are other subsamples
    np.testing.assert_array_equal(three["points"][:sizes[0]], one["points"])
    np.testing.assert_array_equal(three["features"][:sizes[0]], one["features"])
    a, b = rows[1]
    assert sizes[1] != sizes[0] or not np.array_equal(three["points"][a:b], one["points"])
    # a subsample from seed 1 is the second sample of seed 0's encoding
    shifted = load_features(encode_scene.run(encode_scene.EncodeConfig(seed=1, samples=1), sh, model_path,
                                             tmp_path / "f_seed1.h5"))
    np.testing.assert_array_equal(shifted["points"], three["points"][a:b])

    out = match.run(match.MatchConfig(threshold=0.0), tmp_path / "f3.h5",
                    {"a.png": parse_camera("PINHOLE 320 240 260 260 160 120")}, d / "images", model_path,
                    tmp_path / "m.h5")
    net, _ = load_model(model_path)
    rgb = read_rgb(d / "images" / "a.png")
    parts = [_net_matches(net, rgb, three, r, k) for k, r in enumerate(rows)]
    with h5py.File(out) as f:
        g = f["a.png"]
        kp, X, ids, score = g["keypoints"][...], g["points3D"][...], g["point_ids"][...], g["scores"][...]
    assert len(ids) == sum(len(p[1]) for p in parts) and all(len(p[1]) for p in parts)
    assert (np.diff(score) <= 0).all()  # pooled, highest score first
    np.testing.assert_array_equal(X, three["points"][ids])  # point_ids index the concatenated rows
    # each sample's matches are there, at the keypoints that sample alone gives
    got = {(int(i), round(float(x), 3), round(float(y), 3)) for i, (x, y) in zip(ids, kp)}
    want = {(int(i), round(float(x), 3), round(float(y), 3)) for xy, j, _ in parts for i, (x, y) in zip(j, xy)}
    assert got == want
    assert {int(np.searchsorted(ends, i, side="right")) for i in ids} == {0, 1, 2}


def test_scene_samples_collapse_to_one_when_nothing_is_subsampled_and_old_files_read_as_one(tmp_path, scene,
                                                                                           model_path):
    from stages.encode_scene import load_features, summary

    d, ply, _ = scene
    small = prep_gs.run(prep_gs.PrepConfig(max_gaussians=3000), ply, tmp_path / "small.h5")  # < 4,000
    f = encode_scene.run(encode_scene.EncodeConfig(samples=4), small, model_path, tmp_path / "f.h5")
    s = summary(f)
    assert s["samples"] == 1 and "one sample, not 4" in s["notes"]
    with pytest.raises(InputError, match="at least 1"):
        encode_scene.EncodeConfig(samples=0)
    # a file written before samples existed: pe_centre (3,), a scalar pe_extent, no sample_sizes
    with h5py.File(f, "a") as h:
        centre = h.attrs["pe_centre"][0].copy()
        extent = float(h.attrs["pe_extent"][0])
        h.attrs["pe_centre"], h.attrs["pe_extent"] = centre, extent
        del h.attrs["sample_sizes"]
    sf = load_features(f)
    assert sf["sample_sizes"].tolist() == [len(sf["points"])] and sf["pe_centre"].shape == (1, 3)
    assert sf["pe_extent"].tolist() == [extent]
    with h5py.File(f, "a") as h:  # sizes that do not add up are refused
        h.attrs["sample_sizes"] = np.array([1, len(sf["points"])])
    with pytest.raises(InputError, match="do not describe"):
        load_features(f)


def test_scene_samples_cli_defaults_agree_with_encode_config():
    from gsvisloc_cli.app import SceneSamplesOpt

    assert SceneSamplesOpt.default == encode_scene.EncodeConfig().samples
    samples = next(p for p in typer.main.get_command(app).commands["encode-scene"].params if p.name == "samples")
    assert samples.default == encode_scene.EncodeConfig().samples
    r = runner.invoke(app, ["encode-scene", "--help"])
    assert "--samples" in r.output


def test_matches_of_another_encoding_are_refused_not_reused(tmp_path, scene, model_path):
    """scene_feats.h5 re-encoded in place with another number of samples (same path, scene and model): matches made
    from the old encoding must not be taken as up to date (refused unless --overwrite)."""
    d, ply, _ = scene
    q = {"a.png": parse_camera("PINHOLE 320 240 260 260 160 120")}
    sh = prep_gs.run(prep_gs.PrepConfig(), ply, tmp_path / "s.h5")
    feats, out = tmp_path / "f.h5", tmp_path / "m.h5"
    encode_scene.run(encode_scene.EncodeConfig(samples=1), sh, model_path, feats)
    match.run(match.MatchConfig(threshold=0.0), feats, q, d / "images", model_path, out)
    encode_scene.run(encode_scene.EncodeConfig(samples=2), sh, model_path, feats, overwrite=True)
    with pytest.raises(InputError, match="other inputs or settings"):
        match.run(match.MatchConfig(threshold=0.0), feats, q, d / "images", model_path, out)
    match.run(match.MatchConfig(threshold=0.0), feats, q, d / "images", model_path, out, overwrite=True)
    with h5py.File(out) as f:
        assert json.loads(f.attrs["inputs"])["scene_features"]["encoding"]["samples"] == 2
        assert f["a.png"]["point_ids"][...].max() >= encode_scene.load_features(feats)["sample_sizes"][0]


def test_guided_pairs_are_the_cells_of_the_points_the_depth_shows():
    """Each point a depth render shows at the prior gets the coarse cell its projection falls in; points behind the
    rendered surface, behind the camera or outside the image get none."""
    cam = parse_camera("PINHOLE 64 48 50 50 32 24")
    depth = np.full((48, 64), 2.0, np.float32)  # a wall 2 units in front
    P = np.hstack([np.eye(3), np.zeros((3, 1))])
    # camera frame = world frame: pixel u = 50 x / z + 32, v = 50 y / z + 24
    X = np.array([[0.0, 0.0, 2.0],     # (32, 24): network (16, 12) at 32 x 24 -> cell (2, 1) = 1 * 4 + 2 = 6
                  [-0.6, -0.4, 2.0],   # (17, 14): network (8.5, 7) -> cell (1, 0) = 1
                  [0.0, 0.0, 4.0],     # behind the wall
                  [0.0, 0.0, -2.0],    # behind the camera
                  [5.0, 0.0, 2.0],     # u = 157: outside the image
                  [1.2, 0.9, 2.02]])   # (62, 46.5): network (31, 23.25) -> cell (3, 2) = 11; within the tolerance
    from stages.pnp import visible_matches

    i, j = match.guided_pairs(X, cam, P, visible_matches(X, cam, P, depth, 0.05), (32, 24))
    assert j.tolist() == [0, 1, 5]
    assert i.tolist() == [6, 1, 11]


def test_match_with_a_prior_is_guided_around_it(tmp_path, scene, model_path):
    """With --prior, each query the prior localized gets one match per point the 3DGS shows at the prior pose,
    placed near the point's projection (within the fine window's reach of its cell), and says it was guided; a
    query the prior did not localize, or whose prior shows no point, is matched as without one."""
    from stages import pnp
    from stages.artifacts import BatchWriter
    from stages.geometry.cameras import project

    _, ply, _ = scene
    cam_text = "PINHOLE 96 64 80 80 48 32"
    cam = parse_camera(cam_text)
    img = np.random.default_rng(0).integers(0, 255, (64, 96, 3), np.uint8)
    qs = {n: cam for n in ("a.png", "b.png", "c.png")}
    for n in qs:
        cv2.imwrite(str(tmp_path / n), img)
    write_queries(tmp_path / "q.txt", qs)
    plain = match.run(match.MatchConfig(image_width=96, image_height=64), ply, qs, tmp_path, model_path,
                      tmp_path / "m.h5")
    with h5py.File(plain) as f:
        scene_id = str(f.attrs["scene_id"])
    # a prior: query a at a pose looking at the scene, query b not localized, query c with the scene behind it
    Pa = np.hstack([np.eye(3), np.array([[0.0], [0.0], [3.0]])])
    Pc = np.hstack([np.eye(3), np.array([[0.0], [0.0], [-10.0]])])
    prior = tmp_path / "prior.h5"
    with BatchWriter(prior, "poses", config={}, inputs={}, scene_id=scene_id, model_id=None) as w:
        for n, P in (("a.png", Pa), ("b.png", None), ("c.png", Pc)):
            ok = P is not None
            r = pnp.PoseResult(ok, "" if ok else "RANSAC found no pose", 0, 0, P, np.zeros(0, bool))
            ds, attrs = pnp.result_datasets(r)
            w.add(n, ds, {**attrs, "camera": cam_text})
    r = runner.invoke(app, ["match", "--scene", str(ply), "--queries", str(tmp_path / "q.txt"), "--images",
                            str(tmp_path), "--model", str(model_path), "-o", str(tmp_path / "g.h5"), "--image-size",
                            "96x64", "--prior", str(prior), "-q"])
    assert r.exit_code == 0, r.output
    with h5py.File(tmp_path / "g.h5") as f, h5py.File(plain) as f0:
        assert json.loads(f.attrs["config"])["guided"] is True
        ga = f["a.png"]
        assert bool(ga.attrs["guided"])
        for n in ("b.png", "c.png"):  # no prior, or none of the points in front of it: as without one
            assert not bool(f[n].attrs["guided"])
            assert np.array_equal(f[n]["keypoints"][...], f0[n]["keypoints"][...])
        X, kp = ga["points3D"][...].astype(np.float64), ga["keypoints"][...]
        assert len(X) > 10 and len(np.unique(ga["point_ids"][...])) == len(X)  # each point once
        uv, _ = project(cam, Pa, X)
        # the fine window of a cell spans [8c - 4, 8c + 12) network px (here 1 px = 1 original px)
        assert np.all(np.abs(kp - uv) <= 12.0)
        assert not np.array_equal(np.sort(ga["point_ids"][...]), np.sort(f0["a.png"]["point_ids"][...]))
    r = runner.invoke(app, ["match", "--scene", str(tmp_path / "m_scene_feats.h5"), "--queries",
                            str(tmp_path / "q.txt"), "--images", str(tmp_path), "--model", str(model_path), "-o",
                            str(tmp_path / "g2.h5"), "--prior", str(prior)])
    assert r.exit_code == 2 and "needs the 3DGS itself" in r.stderr


@pytest.mark.parametrize("reach", [1000.0, -1000.0])
def test_every_written_keypoint_lies_inside_the_image_plain_and_guided(tmp_path, scene, model_path, monkeypatch,
                                                                        reach):
    """Issue 48: the fine window of a border cell reaches past the image, and a keypoint came out at y = 483.87 in a
    640x480 query. With the window's offsets pushed far past every border (each keypoint `reach` px right and below
    its window, or left and above it), matching -- plain and guided by a prior -- writes every keypoint inside
    [0, W] x [0, H] of the original image (here on its far or near corner), after the resize is undone."""
    from stages import pnp
    from stages.artifacts import BatchWriter
    from stages.nets import matching

    d, ply, _ = scene
    cam_text = "PINHOLE 320 240 260 260 160 120"  # the network runs at 160x120
    cam = parse_camera(cam_text)
    qs = {"a.png": cam}
    feats = tmp_path / "m_scene_feats.h5"
    monkeypatch.setattr(matching, "window_coords", lambda w, device=None: torch.full((w * w, 2), reach, device=device))
    plain = match.run(match.MatchConfig(threshold=0.0), ply, qs, d / "images", model_path, tmp_path / "m.h5")
    with h5py.File(plain) as f:
        scene_id = str(f.attrs["scene_id"])
    prior = tmp_path / "prior.h5"
    with BatchWriter(prior, "poses", config={}, inputs={}, scene_id=scene_id, model_id=None) as w:
        r = pnp.PoseResult(True, "", 0, 0, np.hstack([np.eye(3), [[0.0], [0.0], [3.0]]]), np.zeros(0, bool))
        ds, attrs = pnp.result_datasets(r)
        w.add("a.png", ds, {**attrs, "camera": cam_text})
    guided = match.run(match.MatchConfig(threshold=0.0), feats, qs, d / "images", model_path, tmp_path / "g.h5",
                       prior=prior, prior_scene=ply)
    corner = [320.0, 240.0] if reach > 0 else [0.0, 0.0]
    for path, was_guided in ((plain, False), (guided, True)):
        with h5py.File(path) as f:
            g = f["a.png"]
            assert bool(g.attrs.get("guided", False)) == was_guided
            kp = g["keypoints"][...]
            assert len(kp) > 0
            assert (kp >= 0).all() and (kp[:, 0] <= 320).all() and (kp[:, 1] <= 240).all()
            assert np.array_equal(kp, np.broadcast_to(np.float32(corner), kp.shape))


def test_oracle_keypoints_lie_inside_the_image(tmp_path, scene):
    """The oracle's pixel noise does not push a keypoint near the border out of the image (issue 48)."""
    from stages.oracle import oracle_matches

    _, ply, _ = scene
    sh = prep_gs.run(prep_gs.PrepConfig(), ply, tmp_path / "s.h5")
    cam = parse_camera("PINHOLE 96 64 80 80 48 32")
    P = np.hstack([np.eye(3), [[0.0], [0.0], [3.0]]])
    out = oracle_matches(sh, {"a.png": cam}, {"a.png": P}, tmp_path / "o.h5", noise_px=20.0)
    with h5py.File(out) as f:
        kp = f["a.png"]["keypoints"][...]
    assert len(kp) > 100
    assert (kp >= 0).all() and (kp[:, 0] <= 96).all() and (kp[:, 1] <= 64).all()
    assert (kp[:, 0] == 0).any() or (kp[:, 0] == 96).any()  # the noise did reach past a border: clamped there


def test_the_guided_match_reuses_the_first_matchs_alignment_with_the_same_result(tmp_path, scene, model_path,
                                                                                   monkeypatch):
    """Issue 50: a query's guided match takes its alignment from the first match's (kept in the process) instead of
    running the image encoder and the attention again; its matches are the same as when everything is recomputed."""
    from stages import pnp
    from stages.artifacts import BatchWriter
    from stages.nets.model import GSVisLoc

    d, ply, _ = scene
    cam_text = "PINHOLE 320 240 260 260 160 120"
    qs = {n: parse_camera(cam_text) for n in ("a.png", "c.png")}
    monkeypatch.setattr(match, "ALIGNED", match.AlignCache())
    plain = match.run(match.MatchConfig(threshold=0.0), ply, qs, d / "images", model_path, tmp_path / "m.h5")
    feats = tmp_path / "m_scene_feats.h5"
    alignments = [k for k in match.ALIGNED.items if isinstance(k[-1], bytes) and len(k) > 3]  # (query..., sample)
    assert len(alignments) == 2 * len(encode_scene.load_features(feats)["sample_sizes"])
    with h5py.File(plain) as f:
        scene_id = str(f.attrs["scene_id"])
    prior = tmp_path / "prior.h5"
    with BatchWriter(prior, "poses", config={}, inputs={}, scene_id=scene_id, model_id=None) as w:
        for n in qs:
            r = pnp.PoseResult(True, "", 0, 0, np.hstack([np.eye(3), [[0.0], [0.0], [3.0]]]), np.zeros(0, bool))
            ds, attrs = pnp.result_datasets(r)
            w.add(n, ds, {**attrs, "camera": cam_text})
    calls = []
    align = GSVisLoc.align
    monkeypatch.setattr(GSVisLoc, "align", lambda self, *a, **k: calls.append(1) or align(self, *a, **k))
    cached = match.run(match.MatchConfig(threshold=0.0), feats, qs, d / "images", model_path, tmp_path / "g.h5",
                       prior=prior, prior_scene=ply)
    assert calls == []  # every alignment came from the first match
    monkeypatch.setattr(match, "ALIGNED", match.AlignCache(max_bytes=0))  # nothing kept: all aligned again
    fresh = match.run(match.MatchConfig(threshold=0.0), feats, qs, d / "images", model_path, tmp_path / "g2.h5",
                      prior=prior, prior_scene=ply)
    assert len(calls) > 0
    with h5py.File(cached) as a, h5py.File(fresh) as b:
        for n in qs:
            assert bool(a[n].attrs["guided"])
            for k in ("keypoints", "points3D", "scores", "point_ids", "variance"):
                assert np.array_equal(a[n][k][...], b[n][k][...]), (n, k)


def test_encoding_more_samples_reuses_the_samples_already_encoded(tmp_path, scene, model_path, monkeypatch):
    """The retry's scene encoding (more samples, the same first seed) takes the samples another encoding already
    holds instead of encoding them again, and writes the same file as an encoding from nothing."""
    from stages.nets.model import GSVisLoc

    _, ply, _ = scene
    scene_h5 = prep_gs.run(prep_gs.PrepConfig(), ply, tmp_path / "scene.h5")
    two = encode_scene.run(encode_scene.EncodeConfig(samples=2), scene_h5, model_path, tmp_path / "two.h5")
    calls = []
    enc = GSVisLoc.encode_scene
    monkeypatch.setattr(GSVisLoc, "encode_scene", lambda self, *a, **k: calls.append(1) or enc(self, *a, **k))
    three = encode_scene.run(encode_scene.EncodeConfig(samples=3), scene_h5, model_path, tmp_path / "three.h5",
                             reuse=two)
    assert len(calls) == 1  # only the third sample was encoded
    fresh = encode_scene.run(encode_scene.EncodeConfig(samples=3), scene_h5, model_path, tmp_path / "fresh.h5")
    assert len(calls) == 4
    a, b = encode_scene.load_features(three), encode_scene.load_features(fresh)
    for k in ("points", "features", "sample_sizes", "pe_centre", "pe_extent"):
        assert np.array_equal(a[k], b[k]), k
    assert (a["anchor_features"] is None) == (b["anchor_features"] is None)
    if a["anchor_features"] is not None:
        assert np.array_equal(a["anchor_features"], b["anchor_features"])
    other = encode_scene.run(encode_scene.EncodeConfig(samples=3, seed=5), scene_h5, model_path, tmp_path / "s5.h5",
                             reuse=two)  # another first seed: nothing to reuse
    assert len(calls) == 7 and not np.array_equal(encode_scene.load_features(other)["points"], a["points"])


def test_matching_more_samples_reuses_the_plain_matches_of_the_samples_already_matched(tmp_path, scene, model_path,
                                                                                       monkeypatch):
    """Issue 50: the retry matches a query against an encoding whose first samples are the first match's; those
    samples' matches and the query's image encoding come from the first match (kept in the process), and the
    pooled matches are the same as when everything is recomputed."""
    from stages.nets.model import GSVisLoc
    from stages.nets.weights import load_inference_model

    d, ply, _ = scene
    qs = {n: parse_camera("PINHOLE 320 240 260 260 160 120") for n in ("a.png", "c.png")}
    scene_h5 = prep_gs.run(prep_gs.PrepConfig(), ply, tmp_path / "scene.h5")
    two = encode_scene.run(encode_scene.EncodeConfig(samples=2), scene_h5, model_path, tmp_path / "two.h5")
    three = encode_scene.run(encode_scene.EncodeConfig(samples=3), scene_h5, model_path, tmp_path / "three.h5",
                             reuse=two)
    monkeypatch.setattr(match, "ALIGNED", match.AlignCache())
    cfg = match.MatchConfig(threshold=0.0)
    match.run(cfg, two, qs, d / "images", model_path, tmp_path / "m2.h5")
    calls = {"image_encoder": [], "match_aligned": []}
    orig = GSVisLoc.match_aligned
    monkeypatch.setattr(GSVisLoc, "match_aligned",
                        lambda self, *a, **k: calls["match_aligned"].append(1) or orig(self, *a, **k))
    net, _ = load_inference_model(model_path, "cpu")  # the model match runs
    hook = net.image_encoder.register_forward_hook(lambda *a: calls["image_encoder"].append(1))
    cached = match.run(cfg, three, qs, d / "images", model_path, tmp_path / "m3.h5")
    assert len(calls["match_aligned"]) == len(qs)  # only the third sample was matched
    assert calls["image_encoder"] == []  # and the queries were not encoded again
    monkeypatch.setattr(match, "ALIGNED", match.AlignCache(max_bytes=0))  # nothing kept: all computed again
    fresh = match.run(cfg, three, qs, d / "images", model_path, tmp_path / "m3_fresh.h5")
    hook.remove()
    assert len(calls["match_aligned"]) == 4 * len(qs) and len(calls["image_encoder"]) == len(qs)
    with h5py.File(cached) as a, h5py.File(fresh) as b:
        for n in qs:
            assert len(a[n]["keypoints"]) > 0
            for k in ("keypoints", "points3D", "scores", "point_ids", "variance"):
                assert np.array_equal(a[n][k][...], b[n][k][...]), (n, k)
