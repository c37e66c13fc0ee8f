"""GS-CPR refinement on a synthetic room: perturbed poses get much closer to the truth."""

import json

import h5py
import numpy as np
import pytest
from typer.testing import CliRunner

from gsvisloc_cli.app import app
from stages import evaluate, refine
from stages.geometry import read_poses, rigid_from_matrix, rotmat_from_wxyz, write_poses

runner = CliRunner()


def perturb(gt: dict, cm: float, deg: float, seed: int = 0) -> dict:
    rng = np.random.default_rng(seed)
    out = {}
    for n, r in gt.items():
        M = np.asarray(r.matrix())
        R, c = M[:, :3], -M[:, :3].T @ M[:, 3]
        d = rng.normal(size=3)
        ax = rng.normal(size=3)
        ax /= np.linalg.norm(ax)
        a = np.radians(deg)
        R2 = rotmat_from_wxyz([np.cos(a / 2), *(np.sin(a / 2) * ax)]) @ R
        c2 = c + d / np.linalg.norm(d) * cm / 100
        out[n] = rigid_from_matrix(np.c_[R2, -R2 @ c2])
    return out


def test_lift_inverts_projection():
    K = np.array([[200.0, 0, 160], [0, 200, 120], [0, 0, 1]])
    R = rotmat_from_wxyz([0.9, 0.1, 0.3, 0.1])
    t = np.array([0.2, -0.1, 1.0])
    X = np.array([[0.1, 0.2, 2.0], [-0.3, 0.1, 3.0]])
    Xc = X @ R.T + t
    uv = (Xc @ K.T)[:, :2] / Xc[:, 2:]
    depth = np.zeros((240, 320), np.float32)
    ij = np.floor(uv).astype(int)
    depth[ij[:, 1], ij[:, 0]] = Xc[:, 2]
    alpha = (depth > 0).astype(np.float32)
    Xw, ok = refine.lift(uv, depth, alpha, K, np.c_[R, t], 0.5)
    assert ok.all() and np.allclose(Xw, X, atol=1e-5)
    _, ok = refine.lift(np.array([[5.5, 5.5], [400.0, 5.0]]), depth, alpha, K, np.c_[R, t], 0.5)
    assert not ok.any()  # no depth there / outside the image


def test_lift_drops_keypoints_on_a_depth_edge_when_told():
    """A render of a plane at depth 2 with a nearer plane (depth 1) over columns 100-199: a keypoint within two
    pixels of either silhouette has depths 1 and 2 in its 5 x 5 window (spread 1.0) and is dropped at
    max_depth_spread 0.02, kept at 0 (the old lift); keypoints inside either plane, or by a pixel with no depth
    (alpha 0: not an edge), are kept either way, and what is kept lifts to the same points."""
    K = np.array([[200.0, 0, 160], [0, 200, 120], [0, 0, 1]])
    pose = np.c_[np.eye(3), np.zeros(3)]
    depth = np.full((240, 320), 2.0, np.float32)
    depth[:, 100:200] = 1.0
    alpha = np.ones_like(depth)
    alpha[:, 300:] = 0.0  # no depth there
    depth[:, 300:] = 0.0
    xs = np.array([50.5, 98.5, 99.5, 101.5, 102.5, 150.5, 198.5, 201.5, 202.5, 298.5])
    kp = np.c_[xs, np.full(len(xs), 120.5)]
    edge = np.array([False, True, True, True, False, False, True, True, False, False])
    spread = refine.depth_spread(np.floor(kp).astype(int), depth, alpha > 0.5)
    assert np.allclose(spread, np.where(edge, 1.0, 0.0))
    X0, ok0 = refine.lift(kp, depth, alpha, K, pose, 0.5)
    X1, ok1 = refine.lift(kp, depth, alpha, K, pose, 0.5, max_depth_spread=0.02)
    assert ok0.all() and np.array_equal(ok1, ~edge)
    assert np.allclose(X1, X0[~edge])
    assert np.array_equal(refine.lift(kp, depth, alpha, K, pose, 0.5, max_depth_spread=1.5)[1], ok0)
    with pytest.raises(Exception, match="max-depth-spread"):
        refine.RefineConfig(max_depth_spread=-1)


def test_refine_basin_script_moves_poses_by_exactly_the_error_asked(tmp_path):
    """scripts/research/refine_basin.py's start poses: the centre moved by T and the orientation turned by R, as
    ``evaluate`` measures them; its option parsing refuses what it cannot use."""
    import importlib.util
    from pathlib import Path

    spec = importlib.util.spec_from_file_location("refine_basin", Path(__file__).resolve().parents[1] / "scripts" / "research" / "refine_basin.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    rng = np.random.default_rng(3)
    M = np.c_[rotmat_from_wxyz([0.9, 0.1, 0.3, 0.1]), [0.2, -0.1, 1.0]]
    for shift, deg in ((0.05, 2.0), (0.3, 5.0), (0.0, 0.0)):
        t, r = evaluate.pose_errors(mod.perturb(M, shift, deg, rng), M)
        assert t == pytest.approx(shift, abs=1e-9) and r == pytest.approx(deg, abs=1e-6)
    assert mod.parse_errors("0.05:2, 0.1:4") == [(0.05, 2.0), (0.1, 4.0)]
    assert mod.parse_set("max_depth_spread=0,0.02") == ("max_depth_spread", [0.0, 0.02])
    assert mod.parse_set("iterations=1,3") == ("iterations", [1, 3])
    for bad in ("5cm", "0.05:-1"):
        with pytest.raises(SystemExit, match="--errors"):
            mod.parse_errors(bad)
    for bad in ("nope=1", "background=0", "iterations=x"):
        with pytest.raises(SystemExit, match="--set"):
            mod.parse_set(bad)


def test_refine_shrinks_perturbed_errors(small_room, tmp_path):
    gt = read_poses(small_room / "gt_test.txt")
    write_poses(tmp_path / "pert.txt", perturb(gt, 5.0, 2.0))
    out = refine.run(refine.RefineConfig(), tmp_path / "pert.txt", small_room / "scene.ply", small_room / "images",
                     tmp_path / "ref.h5", queries=small_room / "queries_with_intrinsics.txt")
    before = evaluate.run(evaluate.EvalConfig(), tmp_path / "pert.txt", small_room / "gt_test.txt")
    after = evaluate.run(evaluate.EvalConfig(), out, small_room / "gt_test.txt")
    assert before["median_t_cm"] == pytest.approx(5.0) and before["median_r_deg"] == pytest.approx(2.0)
    assert after["num_localized"] == len(gt)
    assert after["median_t_cm"] < before["median_t_cm"] / 3 and after["median_r_deg"] < before["median_r_deg"] / 3
    with h5py.File(out) as f:
        g = f["test/000.png"]
        assert g["iter_cam_from_world"].shape == (3, 3, 4) and g["iter_accepted"][...].dtype == bool
        assert np.allclose(g["initial_cam_from_world"][...], read_poses(tmp_path / "pert.txt")["test/000.png"].matrix())
    assert set(read_poses(tmp_path / "ref.txt")) == set(gt)


def test_refine_cli_keeps_failed_inputs_failed(small_room, tmp_path):
    gt = read_poses(small_room / "gt_test.txt")
    some = dict(list(perturb(gt, 2.0, 1.0).items())[:1])  # one query has a pose, the others none
    write_poses(tmp_path / "p.txt", some)
    r = runner.invoke(app, ["refine", str(tmp_path / "p.txt"), "--scene", str(small_room / "scene.ply"),
                            "--images", str(small_room / "images"), "--queries",
                            str(small_room / "queries_with_intrinsics.txt"), "-o", str(tmp_path / "r.h5"),
                            "--iterations", "1", "--viz", str(tmp_path / "viz"), "--json", "-q"])
    assert r.exit_code == 0, r.output
    import cv2

    stem = tmp_path / "viz" / sorted(gt)[0].replace(".png", "")
    strip, overlay = cv2.imread(f"{stem}_strip.png"), cv2.imread(f"{stem}_matches.png")
    assert strip.shape == (240, 3 * 320, 3) and overlay.shape == (240, 320, 3)
    query = cv2.imread(str(small_room / "images" / sorted(gt)[0]))
    dots = (overlay == (0, 200, 0)).all(2) & ~(query == (0, 200, 0)).all(2)
    assert dots.sum() > 20  # green dots drawn: matches that reproject within 2 px of the refined pose
    with h5py.File(tmp_path / "r.h5") as f:
        names = sorted(gt)
        assert bool(f[names[0]]["success"][()]) and "cam_from_world" in f[names[0]]
        for n in names[1:]:
            assert not bool(f[n]["success"][()]) and "no initial pose" in f[n].attrs["reason"]
            assert "cam_from_world" not in f[n]


def test_loftr_matcher_from_local_weights(small_room, tmp_path):
    """--matcher loftr loads kornia's LoFTR from a local safetensors file only; keypoints come back in the
    original image's pixels (random weights: the matches are not meaningful, their frame is)."""
    pytest.importorskip("kornia")
    import torch
    from kornia.feature import LoFTR
    from safetensors.torch import save_file

    from stages.errors import InputError
    from stages.matchers import get_matcher

    torch.manual_seed(0)
    path = tmp_path / "loftr.safetensors"
    save_file({k: v.contiguous() for k, v in LoFTR(pretrained=None).state_dict().items()}, str(path))
    rng = np.random.default_rng(0)
    img = (rng.random((120, 200, 3)) * 255).astype(np.uint8)
    match = get_matcher("loftr", str(path))
    k0, k1 = match(img, img[:, ::-1].copy())
    assert k0.shape == k1.shape and k0.shape[1] == 2 and k0.dtype == np.float32
    if len(k0):
        assert (k0 >= 0).all() and (k0[:, 0] <= 200).all() and (k0[:, 1] <= 120).all()
    with pytest.raises(InputError, match="matcher-weights"):
        get_matcher("loftr", None)
    torch.save({"state_dict": {}}, tmp_path / "loftr.ckpt")
    with pytest.raises(InputError, match="not safetensors"):
        get_matcher("loftr", str(tmp_path / "loftr.ckpt"))
    save_file({"x": torch.zeros(1)}, str(tmp_path / "other.safetensors"))
    with pytest.raises(InputError, match="not LoFTR weights"):
        get_matcher("loftr", str(tmp_path / "other.safetensors"))
    # through the command line: refine runs with it and records the weights file by its sha256
    gt = read_poses(small_room / "gt_test.txt")
    write_poses(tmp_path / "p.txt", dict(list(perturb(gt, 2.0, 1.0).items())[:1]))
    r = runner.invoke(app, ["refine", str(tmp_path / "p.txt"), "--scene", str(small_room / "scene.ply"),
                            "--images", str(small_room / "images"), "--queries",
                            str(small_room / "queries_with_intrinsics.txt"), "-o", str(tmp_path / "r.h5"),
                            "--iterations", "1", "--matcher", "loftr", "--matcher-weights", str(path), "-q"])
    assert r.exit_code == 0, r.output
    from stages.artifacts import sha256_file

    with h5py.File(tmp_path / "r.h5") as f:
        assert json.loads(f.attrs["inputs"])["matcher_weights"]["sha256"] == sha256_file(path)
        assert json.loads(f.attrs["config"])["matcher"] == "loftr"


def test_an_iteration_of_12_to_19_correct_matches_is_accepted_by_default(small_room):
    """The default gate (12 inliers) takes a pose that 15 correct render-query matches give, which the gate of 20
    used before threw away (room303's plain walls: 15-19 SIFT matches, every one an inlier, kept 13-26 cm off)."""
    from stages.geometry import read_queries
    from stages.gaussians import load_gaussians
    from stages.raster import camera_intrinsics, render

    name, cam = next(iter(read_queries(small_room / "queries_with_intrinsics.txt").items()))
    truth = np.asarray(read_poses(small_room / "gt_test.txt")[name].matrix())
    start = np.asarray(perturb({name: rigid_from_matrix(truth)}, 8.0, 2.0)[name].matrix())
    g = load_gaussians(small_room / "scene.ply")
    K, _, _, _ = camera_intrinsics(cam)

    def fifteen_true_matches(query_rgb, rendered_rgb):
        """15 pixels of the render (one iteration: made at the start pose) with depth, and where their 3D points
        project in the query (at its true pose)."""
        view = render(g, cam, start)
        ys, xs = np.nonzero((view.alpha_HW > 0.9) & (view.depth_HW > 0))
        pick = np.random.default_rng(0).choice(len(xs), 15, replace=False)
        kr = np.c_[xs[pick], ys[pick]] + 0.5
        X, ok = refine.lift(kr, view.depth_HW, view.alpha_HW, K, start, 0.5)
        Xc = X @ truth[:, :3].T + truth[:, 3]
        return (Xc @ K.T)[:, :2] / Xc[:, 2:], kr[ok]

    rgb = np.zeros((cam.height, cam.width, 3), np.uint8)
    for gate, moves in ((refine.RefineConfig().min_inliers, True), (20, False)):
        out = refine.refine_query(g, rgb, cam, start, refine.RefineConfig(iterations=1, min_inliers=gate),
                                  fifteen_true_matches)
        t_m, _ = evaluate.pose_errors(out["pose"], truth)  # scene units (metres)
        assert out["record"]["iter_accepted"] == [moves]
        assert (t_m < 0.01) if moves else (abs(t_m - 0.08) < 1e-6)
    assert refine.RefineConfig().min_inliers <= 15


def test_sift_contrast_keeps_the_faint_keypoints_of_a_plain_wall(small_room, tmp_path):
    """A faint texture (a plain wall: ±3 grey levels) gives OpenCV's SIFT no keypoint at its own contrast threshold
    (0.04), and a hundred correct matches at refine's default; the setting reaches SIFT from get_matcher and from
    the CLI, whose default is the config's."""
    import cv2

    from stages.errors import InputError
    from stages.matchers import get_matcher
    from stages.matchers.sift import SiftMatcher

    noise = cv2.GaussianBlur(np.random.default_rng(0).normal(size=(240, 320)).astype(np.float32), (0, 0), 3)
    wall = np.repeat(np.clip(128 + 3 * noise / noise.std(), 0, 255).astype(np.uint8)[..., None], 3, 2)
    moved = np.roll(wall, (3, 5), (0, 1))  # the wall seen 5 px right and 3 px down
    k0, k1 = SiftMatcher(contrast=0.04)(wall, moved)
    assert len(k0) < 12  # under refine's gate: the pose would be kept as it came
    assert len(get_matcher("sift", sift_contrast=0.04)(wall, moved)[0]) == len(k0)
    k0, k1 = get_matcher("sift", sift_contrast=refine.RefineConfig().sift_contrast)(wall, moved)
    assert len(k0) >= 50 and np.abs(k1 - k0 - [5, 3]).max() < 1
    with pytest.raises(InputError, match="sift-contrast"):
        refine.RefineConfig(sift_contrast=0)
    gt = read_poses(small_room / "gt_test.txt")
    write_poses(tmp_path / "p.txt", dict(list(perturb(gt, 2.0, 1.0).items())[:1]))
    for flag, value in ((["--sift-contrast", "0.02"], 0.02), ([], refine.RefineConfig().sift_contrast)):
        r = runner.invoke(app, ["refine", str(tmp_path / "p.txt"), "--scene", str(small_room / "scene.ply"),
                                "--images", str(small_room / "images"), "--queries",
                                str(small_room / "queries_with_intrinsics.txt"), "-o", str(tmp_path / "r.h5"),
                                "--iterations", "1", "-q", "--overwrite", *flag])
        assert r.exit_code == 0, r.output
        with h5py.File(tmp_path / "r.h5") as f:
            assert json.loads(f.attrs["config"])["sift_contrast"] == value


def test_refine_falls_back_to_the_second_start_where_the_first_refines_nothing(small_room, tmp_path):
    """A start from which no iteration is accepted (100 m away: the render shows nothing to match) is refined again
    from the fallback's pose, and a query with no start starts from it; without a fallback the first keeps its pose
    and says so, the second stays a failure."""
    from stages import pnp
    from stages.artifacts import BatchWriter, scene_digest
    from stages.geometry import camera_to_text, read_queries

    gt = dict(sorted(read_poses(small_room / "gt_test.txt").items())[:2])
    qs = read_queries(small_room / "queries_with_intrinsics.txt")
    first, second = sorted(gt)
    M = np.asarray(gt[first].matrix())
    far = {first: rigid_from_matrix(np.c_[M[:, :3], M[:, 3] + np.array([0.0, 0.0, -100.0])])}  # second: no pose
    write_poses(tmp_path / "far.txt", far)
    near = perturb(gt, 5.0, 2.0)
    fb = tmp_path / "fallback.h5"
    with BatchWriter(fb, "poses", config={}, inputs={}, scene_id=scene_digest(small_room / "scene.ply", "blake3"),
                     model_id=None) as w:
        for n in gt:
            r = pnp.PoseResult(True, "", 0, 0, np.asarray(near[n].matrix()), np.zeros(0, bool))
            ds, attrs = pnp.result_datasets(r)
            w.add(n, ds, {**attrs, "camera": camera_to_text(qs[n])})
    cfg = refine.RefineConfig(iterations=2)
    args = (tmp_path / "far.txt", small_room / "scene.ply", small_room / "images")
    alone = refine.run(cfg, *args, tmp_path / "alone.h5", queries=small_room / "queries_with_intrinsics.txt")
    both = refine.run(cfg, *args, tmp_path / "both.h5", queries=small_room / "queries_with_intrinsics.txt", fallback=fb)
    write_poses(tmp_path / "near.txt", near)
    direct = refine.run(cfg, tmp_path / "near.txt", *args[1:], tmp_path / "direct.h5",
                        queries=small_room / "queries_with_intrinsics.txt")
    e_alone = evaluate.run(evaluate.EvalConfig(), alone, small_room / "gt_test.txt", queries=list(gt))
    e_both = evaluate.run(evaluate.EvalConfig(), both, small_room / "gt_test.txt", queries=list(gt))
    assert e_alone["num_localized"] == 1 and e_alone["per_query"][first]["t_cm"] > 9000  # kept 100 m off
    assert e_both["median_t_cm"] < 5.0 and e_both["median_r_deg"] < 2.0  # refined from the 5 cm / 2 deg start
    with h5py.File(alone) as fa, h5py.File(both) as f, h5py.File(direct) as fd:
        assert "no iteration improved" in fa[first].attrs["reason"] and "start" not in fa[first].attrs
        assert "no initial pose" in fa[second].attrs["reason"]
        for n in gt:
            assert f[n].attrs["start"] == "fallback" and f[n].attrs["reason"] == ""
            assert np.allclose(f[n]["initial_cam_from_world"][...], np.asarray(near[n].matrix()))
            assert np.allclose(f[n]["cam_from_world"][...], fd[n]["cam_from_world"][...])  # as refined from it
        assert "fallback" in json.loads(f.attrs["inputs"])


def test_an_iteration_after_a_rejected_one_is_not_run_again(small_room, monkeypatch):
    """Issue 50: a rejected iteration leaves the pose where it was, so the next would render, match and solve the
    same (it is deterministic: two runs from one pose agree); refine records it without running it."""
    from stages import raster
    from stages.geometry import read_queries
    from stages.images import read_rgb
    from stages.gaussians import load_gaussians
    from stages.matchers import get_matcher

    gt = read_poses(small_room / "gt_test.txt")
    name = sorted(gt)[0]
    cam = read_queries(small_room / "queries_with_intrinsics.txt")[name]
    rgb = read_rgb(small_room / "images" / name)
    g = load_gaussians(small_room / "scene.ply")
    M = np.asarray(gt[name].matrix())
    far = np.c_[M[:, :3], M[:, 3] + np.array([0.0, 0.0, -100.0])]  # nothing to match there: rejected
    cfg = refine.RefineConfig(iterations=1)
    once = [refine.refine_query(g, rgb, cam, far, cfg, get_matcher("sift"))["record"] for _ in range(2)]
    for k in ("iter_num_matches", "iter_num_inliers", "iter_accepted"):
        assert once[0][k] == once[1][k]
    assert np.array_equal(once[0]["iter_cam_from_world"][0], once[1]["iter_cam_from_world"][0])
    assert once[0]["iter_accepted"] == [False]
    renders = []
    real = raster.render
    monkeypatch.setattr(raster, "render", lambda *a, **k: renders.append(1) or real(*a, **k))
    out = refine.refine_query(g, rgb, cam, far, refine.RefineConfig(iterations=3), get_matcher("sift"))
    assert len(renders) == 1
    rec = out["record"]
    assert rec["iter_accepted"] == [False] * 3 and rec["iter_num_inliers"] == once[0]["iter_num_inliers"] * 3
    assert all(np.array_equal(P, far) for P in rec["iter_cam_from_world"]) and np.array_equal(out["pose"], far)
    near = perturb({name: gt[name]}, 3.0, 1.0)[name]  # every iteration accepted: all three are run
    renders.clear()
    out = refine.refine_query(g, rgb, cam, np.asarray(near.matrix()), refine.RefineConfig(iterations=3),
                              get_matcher("sift"))
    assert out["record"]["iter_accepted"] == [True] * 3 and len(renders) == 3


def test_a_querys_sift_features_are_detected_once_in_a_process(small_room, tmp_path, monkeypatch):
    """Issue 50: refine runs once for the first start and again for localize's retry; the query's SIFT features are
    detected on the first and taken from the process's cache on the second (each render is still detected), and
    the second run's poses are those of a run that detects everything."""
    from stages.matchers import sift
    from stages.pnp import read_results

    gt = read_poses(small_room / "gt_test.txt")
    names = sorted(gt)[:2]
    poses = tmp_path / "start.txt"
    write_poses(poses, perturb({n: gt[n] for n in names}, 3.0, 1.0))
    queries = tmp_path / "q.txt"
    queries.write_text("".join(line for line in (small_room / "queries_with_intrinsics.txt").read_text().splitlines(True)
                               if line.split()[0] in names))
    shapes = []
    real = sift.SiftMatcher.detect
    monkeypatch.setattr(sift.SiftMatcher, "detect", lambda self, rgb: shapes.append(rgb.shape) or real(self, rgb))
    cfg = refine.RefineConfig(iterations=2)
    args = (poses, small_room / "scene.ply", small_room / "images")
    refine.run(cfg, *args, tmp_path / "a.h5", queries=queries)
    first = len(shapes)
    assert first == 2 * len(names) + len(names)  # a render an iteration, a query once
    again = refine.run(cfg, *args, tmp_path / "b.h5", queries=queries)
    assert len(shapes) - first == 2 * len(names)  # the renders only
    sift.QUERY_FEATURES.clear()
    fresh = refine.run(cfg, *args, tmp_path / "c.h5", queries=queries)
    assert len(shapes) - first == 2 * len(names) + 3 * len(names)
    a, b = read_results(again), read_results(fresh)
    for n in names:
        assert a[n]["success"] and np.array_equal(a[n]["cam_from_world"], b[n]["cam_from_world"])


def test_confirmed_needs_the_last_iteration_accepted():
    """H-RV: a start holds when its last iteration was accepted; an accepted iteration followed by a rejected one
    (the render at the pose it reached refuted it) does not, nor does a start with none accepted."""
    rec = lambda *acc: {"iter_accepted": list(acc)}
    assert refine.confirmed(rec(True, True, True)) and refine.confirmed(rec(True))
    assert not refine.confirmed(rec(True, False, False)) and not refine.confirmed(rec(True, True, False))
    assert not refine.confirmed(rec(False, False, False)) and not refine.confirmed(rec())
    assert refine.last_accepted(rec(True, True, False)) == 1 and refine.last_accepted(rec(False)) == -1


def test_a_pose_whose_render_matches_nothing_is_not_verified(small_room, tmp_path, monkeypatch):
    """H-RV: an iteration accepted at a pose where the render shows nothing of the query (here its solve is sent 5 m
    off, as a false match set at the gate of 12 inliers did on room115's test/024) leaves the query unverified,
    with the next iteration's inliers as the reason, and localize's verified() says so."""
    from stages import localize
    from stages.pnp import PoseResult, read_results

    gt = read_poses(small_room / "gt_test.txt")
    name = sorted(gt)[0]
    poses = tmp_path / "start.txt"
    write_poses(poses, perturb({name: gt[name]}, 3.0, 1.0))
    queries = tmp_path / "q.txt"
    queries.write_text("".join(line for line in (small_room / "queries_with_intrinsics.txt").read_text()
                               .splitlines(True) if line.split()[0] == name))
    args = (poses, small_room / "scene.ply", small_room / "images")
    honest = read_results(refine.run(refine.RefineConfig(), *args, tmp_path / "a.h5", queries=queries))[name]
    assert localize.verified(honest)
    real, sent = refine.solve, []

    def first_sent_far(kp, X, cam, cfg):
        r = real(kp, X, cam, cfg)
        if r.success and not sent:
            sent.append(1)
            M = r.cam_from_world.copy()
            M[:, 3] += [0.0, 0.0, -5.0]  # the scene 5 m further off: nothing of the query in view
            return PoseResult(True, "", r.num_matches, r.num_inliers, M, r.inlier_mask)
        return r

    monkeypatch.setattr(refine, "solve", first_sent_far)
    res = read_results(refine.run(refine.RefineConfig(), *args, tmp_path / "b.h5", queries=queries))[name]
    with h5py.File(tmp_path / "b.h5") as f:
        assert f[name]["iter_accepted"][...].tolist() == [True, False, False]
        after = int(f[name]["iter_num_inliers"][1])
    assert res["success"] and not localize.verified(res) and after < 12
    assert res["reason"] == f"unverified: the render at the refined pose gave {after} SIFT inliers (12 needed)"
