import json

import cv2
import numpy as np
import pycolmap
import pytest

from conftest import SHARED_DATA, need
from stages import evaluate, pnp
from stages.artifacts import BatchWriter
from stages.geometry import camera_to_text, parse_camera, read_poses, rigid_from_wxyz_t, rotmat_from_wxyz

CAM = "PINHOLE 640 480 525 525 320 240"


def project(cam, rigid, X):
    Xc = (rigid.matrix()[:, :3] @ X.T).T + rigid.matrix()[:, 3]
    return cam.img_from_cam(Xc), Xc[:, 2]


def scene_points(rng, n, size=4.0):
    return rng.uniform(-size / 2, size / 2, (n, 3)) + [0, 0, 5]


def write_matches(path, queries: dict):
    with BatchWriter(path, "matches", config={}, inputs={}, scene_id="s", model_id="m") as w:
        for name, (kp, X, cam) in queries.items():
            w.add(name, {"keypoints": kp.astype(np.float32), "points3D": X.astype(np.float32),
                         "scores": np.ones(len(kp), np.float32)}, {"camera": camera_to_text(cam)})
    return path


@pytest.mark.parametrize("camera", [CAM, "OPENCV 640 480 500 510 322 238 -0.2 0.05 0.001 -0.001"])
def test_pnp_recovers_pose_with_outliers_and_noise(tmp_path, rng, camera):
    cam = parse_camera(camera)
    gt = rigid_from_wxyz_t([0.95, 0.1, -0.2, 0.05], [0.3, -0.2, 0.5])
    # a room-sized scene seen from inside: points at 1-4 m in front of the camera, over the whole image
    uv0 = rng.uniform([0, 0], [640, 480], (600, 2))
    Xc = np.c_[cam.cam_from_img(uv0), np.ones(600)] * rng.uniform(1, 4, (600, 1))
    M = gt.matrix()
    X = (Xc - M[:, 3]) @ M[:, :3]  # world = R^T (X_cam - t)
    uv, z = project(cam, gt, X)
    assert np.allclose(uv, uv0, atol=1e-6) and (z > 0).all()
    size = float(np.linalg.norm(X.max(0) - X.min(0)))
    uv = uv + rng.normal(0, 1.0, uv.shape)
    n_out = int(0.3 * len(X))
    uv[:n_out] = rng.uniform([0, 0], [640, 480], (n_out, 2))  # 30% outliers
    m = write_matches(tmp_path / "m.h5", {"q.png": (uv, X, cam), "few.png": (uv[:3], X[:3], cam)})
    out = pnp.run(pnp.PnPConfig(), m, tmp_path / "p.h5")
    res = pnp.read_results(out)
    r = res["q.png"]
    assert r["success"] and r["num_matches"] == len(X)
    assert abs(r["num_inliers"] - (len(X) - n_out)) <= 0.05 * len(X)
    est = pycolmap.Rigid3d(pycolmap.Rotation3d(r["cam_from_world"][:, :3]), r["cam_from_world"][:, 3])
    from stages.geometry import camera_center

    assert np.linalg.norm(camera_center(est) - camera_center(gt)) < 1e-3 * size
    assert not res["few.png"]["success"] and "only 3 matches" in res["few.png"]["reason"]
    assert res["few.png"]["cam_from_world"] is None
    txt = (tmp_path / "p.txt").read_text().splitlines()
    assert "# few.png: not localized (only 3 matches (need 4))" in txt
    back = read_poses(tmp_path / "p.txt")
    assert list(back) == ["q.png"] and np.allclose(back["q.png"].matrix(), r["cam_from_world"], atol=1e-9)


def test_pnp_garbage_fails_without_a_pose(tmp_path, rng):
    cam = parse_camera(CAM)
    uv = rng.uniform([0, 0], [640, 480], (40, 2))
    X = scene_points(rng, 40)
    m = write_matches(tmp_path / "m.h5", {"g.png": (uv, X, cam)})
    r = pnp.read_results(pnp.run(pnp.PnPConfig(min_inliers=15, max_error=2.0), m, tmp_path / "p.h5"))["g.png"]
    assert not r["success"] and r["cam_from_world"] is None and r["reason"]


def test_pnp_draws_the_ransac_samples_it_is_told(tmp_path, rng, monkeypatch):
    """RANSAC runs at least 1,000 samples by default (pycolmap's 100 stopped on a random one of a network's
    near-equal consensus sets); --min-trials reaches pycolmap, and a minimum above the maximum is refused."""
    from typer.testing import CliRunner

    from gsvisloc_cli.app import app

    seen = []
    real = pycolmap.estimate_and_refine_absolute_pose

    def spy(points2D, points3D, camera, est, ref):
        seen.append((est.ransac.min_num_trials, est.ransac.max_num_trials))
        return real(points2D, points3D, camera, est, ref)

    monkeypatch.setattr(pycolmap, "estimate_and_refine_absolute_pose", spy)
    cam = parse_camera(CAM)
    X = scene_points(rng, 60)
    uv, _ = project(cam, rigid_from_wxyz_t([1, 0, 0, 0], [0, 0, 0]), X)
    m = write_matches(tmp_path / "m.h5", {"q.png": (uv, X, cam)})
    res = pnp.read_results(pnp.run(pnp.PnPConfig(), m, tmp_path / "p.h5"))
    assert res["q.png"]["success"] and seen == [(1000, 10_000)]
    runner = CliRunner()
    r = runner.invoke(app, ["pnp", str(m), "-o", str(tmp_path / "p2.h5"), "--min-trials", "300", "-q"])
    assert r.exit_code == 0, r.output
    assert seen[-1] == (300, 10_000)
    r = runner.invoke(app, ["pnp", str(m), "-o", str(tmp_path / "p3.h5"), "--min-trials", "20000", "-q"])
    assert r.exit_code == 2 and "--min-trials 20000" in r.stderr, r.output
    assert not (tmp_path / "p3.h5").exists()


def _rot_about_axis(deg, axis):
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    return rotmat_from_wxyz([np.cos(np.radians(deg) / 2), *(np.sin(np.radians(deg) / 2) * axis)])


def test_evaluate_against_hand_computation(tmp_path):
    gt, est = {}, {}
    offsets = {"a": (0.5, 0.5), "b": (3.0, 1.5), "c": (7.0, 4.0), "d": (30.0, 1.0)}  # (cm, deg)
    for i, (name, (t_cm, r_deg)) in enumerate(offsets.items()):
        R = _rot_about_axis(20 * i, [0, 1, 0])
        c = np.array([i, 0.0, 1.0])
        gt[name] = np.c_[R, -R @ c]
        R2 = _rot_about_axis(r_deg, [1, 2, 3]) @ R
        c2 = c + np.array([0, 0, t_cm / 100])
        est[name] = np.c_[R2, -R2 @ c2]
    gt["e"] = gt["a"]
    est["e"] = None  # failed
    m = evaluate.evaluate(est, gt, sorted(gt), evaluate.EvalConfig())
    pq = m["per_query"]
    for name, (t_cm, r_deg) in offsets.items():
        assert pq[name]["t_cm"] == pytest.approx(t_cm, abs=1e-6) and pq[name]["r_deg"] == pytest.approx(r_deg, abs=1e-6)
    assert pq["e"]["t_cm"] == np.inf
    assert m["median_t_cm"] == pytest.approx(7.0) and m["median_r_deg"] == pytest.approx(1.5)
    r = m["recall"]
    assert r["1cm_1deg"] == pytest.approx(1 / 5) and r["5cm_5deg"] == pytest.approx(2 / 5)
    assert r["10cm_5deg"] == pytest.approx(3 / 5) and r["50cm_5deg"] == pytest.approx(4 / 5)
    assert r["25cm_2deg"] == pytest.approx(2 / 5)  # d: 30 cm is not < 25
    # strict thresholds: exactly 5 cm is not within 5 cm
    est["a"] = np.c_[gt["a"][:, :3], gt["a"][:, 3] - gt["a"][:, :3] @ np.array([0, 0, 0.05])]
    assert evaluate.evaluate(est, gt, ["a"], evaluate.EvalConfig())["recall"]["5cm_5deg"] == 0.0
    # units: a scene in centimetres (100 units per metre)
    m2 = evaluate.evaluate({"b": est["b"]}, {"b": gt["b"]}, ["b"], evaluate.EvalConfig(units_per_metre=100))
    assert m2["per_query"]["b"]["t_cm"] == pytest.approx(0.03)


def test_evaluate_run_files_and_plot(tmp_path):
    from stages.geometry import write_poses

    gt = {f"q{i}.png": rigid_from_wxyz_t([1, 0.01 * i, 0, 0], [0, 0, i]) for i in range(6)}
    est = {k: rigid_from_wxyz_t(v.rotation.quat[[3, 0, 1, 2]], np.asarray(v.translation) + [0.01, 0, 0])
           for k, v in list(gt.items())[:5]}
    write_poses(tmp_path / "gt.txt", gt)
    write_poses(tmp_path / "est.txt", est)
    m = evaluate.run(evaluate.EvalConfig(), tmp_path / "est.txt", tmp_path / "gt.txt", tmp_path / "m.json",
                     queries=tmp_path / "gt.txt", plot=tmp_path / "cdf.png")
    assert m["num_queries"] == 6 and m["num_localized"] == 5
    assert m["median_t_cm"] == pytest.approx(1.0, abs=1e-6)
    saved = json.loads((tmp_path / "m.json").read_text())
    assert saved["per_query"]["q5.png"]["t_cm"] == "inf"
    img = cv2.imread(str(tmp_path / "cdf.png"))
    assert img.shape == (410, 1040, 3) and (img < 128).any()


def test_gt_from_colmap_model(tmp_path):
    rec = pycolmap.Reconstruction()
    cam = parse_camera(CAM)
    cam.camera_id = 1
    rec.add_camera_with_trivial_rig(cam)
    pose = rigid_from_wxyz_t([0.9, 0.1, 0.2, 0.3], [1, 2, 3])
    rec.add_image_with_trivial_frame(pycolmap.Image(name="seq/a.png", camera_id=1, image_id=1), pose)
    rec.write(str(tmp_path))
    gt = evaluate.load_gt(tmp_path)
    assert np.allclose(gt["seq/a.png"], pose.matrix())


@pytest.mark.realdata
def test_gt_from_transforms_json():
    path = need(SHARED_DATA / "posed-images" / "ingp-fox" / "transforms.json")
    gt = evaluate.load_gt(path)
    frames = json.loads(path.read_text())["frames"]
    assert len(gt) == len(frames) == 8
    for fr in frames:
        c2w = np.array(fr["transform_matrix"])
        M = gt[fr["file_path"]]
        assert np.allclose(-M[:, :3].T @ M[:, 3], c2w[:3, 3])  # same camera centre
        assert np.allclose(M[:, :3].T[:, 2], -c2w[:3, 2])  # OpenCV +z is OpenGL -z


def test_pnp_anatomy_script_measures_matches_against_truth(tmp_path, rng):
    """scripts/research/pnp_anatomy.py on matches whose errors are known: 60 % within 1 px, 40 % 20-40 px off; half the
    correct ones scored above and half below the wrong ones (an AUC of exactly 0.5); a fourth query PnP cannot
    pose. The shares, the AUC, the threshold pnp recorded and the oracle PnP follow from that construction."""
    import importlib.util
    from pathlib import Path

    spec = importlib.util.spec_from_file_location("pnp_anatomy", Path(__file__).resolve().parents[1] / "scripts" / "research" / "pnp_anatomy.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    pos, neg = rng.normal(1, 1, 50), rng.normal(0, 1, 70)
    assert mod.auc(pos, neg) == pytest.approx(np.mean(pos[:, None] > neg[None, :]))
    assert mod.auc(np.ones(3), np.ones(4)) == 0.5
    cam = parse_camera(CAM)
    gts, queries = {}, {}
    for q in range(4):
        gt = rigid_from_wxyz_t(np.r_[1.0, rng.normal(0, 0.05, 3)], rng.normal(0, 0.2, 3))
        uv0 = rng.uniform([20, 20], [620, 460], (400, 2))
        M = gt.matrix()
        X = (np.c_[cam.cam_from_img(uv0), np.ones(400)] * rng.uniform(2, 5, (400, 1)) - M[:, 3]) @ M[:, :3]
        kp = uv0 + rng.uniform(-0.7, 0.7, uv0.shape)
        wrong = np.arange(400) >= 240
        ang = rng.uniform(0, 2 * np.pi, wrong.sum())
        kp[wrong] += rng.uniform(20, 40, wrong.sum())[:, None] * np.c_[np.cos(ang), np.sin(ang)]
        n = 400 if q < 3 else 3  # the last query: too few matches for PnP
        queries[f"q{q}.png"] = (kp[:n], X[:n], cam)
        gts[f"q{q}.png"] = gt
    with BatchWriter(tmp_path / "matches.h5", "matches", config={}, inputs={}, scene_id="s", model_id="m") as w:
        for name, (kp, X, c) in queries.items():
            i = np.arange(len(kp))
            score = np.where(i >= 240, 0.5, np.where(i < 120, 0.9, 0.2)).astype(np.float32)
            w.add(name, {"keypoints": kp.astype(np.float32), "points3D": X.astype(np.float32), "scores": score},
                  {"camera": camera_to_text(c)})
    pnp.run(pnp.PnPConfig(max_error=5.0), tmp_path / "matches.h5", tmp_path / "poses.h5")
    gt_txt = tmp_path / "gt.txt"
    gt_txt.write_text("".join(f"{n} {' '.join(map(str, r.rotation.quat[[3, 0, 1, 2]]))} {' '.join(map(str, r.translation))}\n"
                              for n, r in gts.items()))
    res = mod.analyse(tmp_path, gt_txt, correct_px=8.0)
    assert res["queries"] == 4 and res["posed_queries"] == 3
    assert res["threshold_px"] == 5.0  # the threshold pnp recorded, not the script's own
    n_all = 3 * 400 + 3
    assert res["correct_share_all"] == pytest.approx((3 * 240 + 3) / n_all, abs=1e-6)
    assert res["error_share_all"][0] == pytest.approx((3 * 240 + 3) / n_all, abs=1e-4)  # every correct one within 2 px
    assert sum(res["error_share_all"][4:6]) == pytest.approx(3 * 160 / n_all, abs=1e-4)  # the rest 16-64 px
    assert res["correct_share_inliers"] > 0.99
    assert res["score_auc_mean_per_query"] == pytest.approx(0.5)  # 120 correct above the wrong, 120 below
    assert res["median_inlier_shift_px"] < 0.5
    for key in ("all", "correct", "score_top_half", "correct_in_top_half", "correct_random_as_many"):  # the fourth query fails in each
        assert res["pnp"][key]["recall_5cm_5deg"] == 0.75 and res["pnp"][key]["queries"] == 4
    assert res["pnp"]["all"]["matches"] == n_all and res["pnp"]["correct"]["correct_share"] == 1.0
    # by score, best first, a full view is 120 correct (0.9), 160 wrong (0.5), 120 correct (0.2): its quarters of
    # 100 hold 100, 20, 20 and 100 correct; the 3-match view (all 0.9) puts one each in the first three
    assert [q["correct_share"] for q in res["score_quarters"]] == pytest.approx([1.0, 61 / 301, 61 / 301, 1.0])
    assert all(2 - 1e-6 <= q["median_depth"] <= 5 + 1e-6 for q in res["score_quarters"])  # drawn in 2-5
    # the control: as many correct matches as the top half holds (120 a full view, 1 of 3), drawn from the correct
    assert res["pnp"]["correct_random_as_many"]["matches"] == 3 * 120 + 1
    assert res["pnp"]["correct_random_as_many"]["correct_share"] == 1.0
    assert mod.analyse(tmp_path, gt_txt, max_error=3.0)["threshold_px"] == 3.0
    # a per-view cut of 30 %: 120 of each full view's 400 go, the 0.2-scored correct ones (below the wrong
    # ones' 0.5); of the 3-match view floor(0.9) = none; 90 %: 360 go, leaving the 40 best (all correct), and
    # floor(2.7) = 2 of the 3
    cut = mod.analyse(tmp_path, gt_txt, score_cuts=(0.3, 0.9))["pnp"]
    assert cut["drop_lowest_30pct"]["matches"] == 3 * 280 + 3
    assert cut["drop_lowest_30pct"]["correct_share"] == pytest.approx((3 * 120 + 3) / (3 * 280 + 3))
    assert cut["drop_lowest_90pct"]["matches"] == 3 * 40 + 1 and cut["drop_lowest_90pct"]["correct_share"] == 1.0
    assert cut["drop_lowest_90pct"]["recall_5cm_5deg"] == 0.75
    with pytest.raises(SystemExit, match="between 0 and 1"):
        mod.analyse(tmp_path, gt_txt, score_cuts=(1.5,))


def _seen_and_hidden(small_room, rng):
    """A test view of the synthetic room and its matches (scripts/bench_pose.py's ``hidden_problem``): 300 of points
    on the surface its depth render shows, then 150 of points hidden behind it with keypoints 3 px off."""
    import importlib.util
    from pathlib import Path

    from stages.gaussians import load_gaussians
    from stages.geometry import read_queries
    from stages.raster import render

    path = Path(__file__).resolve().parents[1] / "scripts" / "bench_pose.py"
    spec = importlib.util.spec_from_file_location("bench_pose", path)
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    name, pose = next(iter(read_poses(small_room / "gt_test.txt").items()))
    cam = read_queries(small_room / "queries_with_intrinsics.txt")[name]
    g = load_gaussians(small_room / "scene.ply")
    M = pose.matrix()
    kp, X = bench.hidden_problem(render(g, cam, M).depth_HW, cam, M, rng)
    return name, cam, M, g, kp, X


def test_visibility_resolve_drops_the_matches_of_hidden_points(small_room, tmp_path, rng):
    """With the scene, PnP solves again on the matches whose point the 3DGS shows at the pose: the hidden points'
    matches are dropped and the pose is nearer the truth than PnP on every match."""
    name, cam, M, g, kp, X = _seen_and_hidden(small_room, rng)
    seen = np.arange(len(X)) < 300
    cfg = pnp.PnPConfig(max_error=8.0)
    plain = pnp.solve(kp, X, cam, cfg)
    vis = pnp.solve_visible(kp, X, cam, cfg, g)
    assert plain.success and vis.success and plain.visible_mask is None
    assert vis.visible_mask.shape == vis.inlier_mask.shape == (len(X),)
    assert vis.visible_mask[seen].mean() > 0.95 and vis.visible_mask[~seen].mean() < 0.05
    assert not (vis.inlier_mask & ~vis.visible_mask).any()
    assert plain.inlier_mask[~seen].mean() > 0.9  # the hidden points' matches are inliers of the plain solve
    e_plain, e_vis = (evaluate.pose_errors(r.cam_from_world, M)[0] for r in (plain, vis))
    assert e_vis < 0.5 * e_plain, (e_vis, e_plain)
    # no passes: the plain solve
    off = pnp.solve_visible(kp, X, cam, pnp.PnPConfig(max_error=8.0, visibility_passes=0), g)
    assert np.allclose(off.cam_from_world, plain.cam_from_world) and off.visible_mask is None


def test_pnp_run_with_the_scene_records_the_check_and_refuses_another_scene(small_room, tmp_path, rng):
    from typer.testing import CliRunner

    from gsvisloc_cli.app import app
    from stages.artifacts import open_h5, read_meta, scene_digest

    name, cam, M, g, kp, X = _seen_and_hidden(small_room, rng)
    ply = small_room / "scene.ply"
    m = tmp_path / "m.h5"
    with BatchWriter(m, "matches", config={}, inputs={}, scene_id=scene_digest(ply), model_id="m") as w:
        w.add(name, {"keypoints": kp.astype(np.float32), "points3D": X.astype(np.float32),
                     "scores": np.ones(len(kp), np.float32)}, {"camera": camera_to_text(cam)})
    runner = CliRunner()
    r = runner.invoke(app, ["pnp", str(m), "-o", str(tmp_path / "v.h5"), "--scene", str(ply), "-q"])
    assert r.exit_code == 0, r.output
    r = runner.invoke(app, ["pnp", str(m), "-o", str(tmp_path / "p.h5"), "-q"])
    assert r.exit_code == 0, r.output
    default = pnp.PnPConfig()
    with open_h5(tmp_path / "v.h5", "poses") as f:
        c = read_meta(f)["config"]
        assert (c["visibility_passes"], c["visibility_tol"]) == (default.visibility_passes, default.visibility_tol)
        assert default.visibility_passes > 0
        assert "scene_ply" in read_meta(f)["inputs"]
        visible = f[name]["visible_mask"][...]
    with open_h5(tmp_path / "p.h5", "poses") as f:
        assert read_meta(f)["config"]["visibility_passes"] == 0 and "visible_mask" not in f[name]
    assert visible[:300].mean() > 0.95 and visible[300:].mean() < 0.05
    e = {k: evaluate.pose_errors(pnp.read_results(tmp_path / f"{k}.h5")[name]["cam_from_world"], M)[0]
         for k in ("v", "p")}
    assert e["v"] < e["p"], e
    r = runner.invoke(app, ["pnp", str(m), "-o", str(tmp_path / "one.h5"), "--scene", str(ply), "-q",
                            "--visibility-passes", "1", "--visibility-tol", "0.05"])
    assert r.exit_code == 0, r.output
    with open_h5(tmp_path / "one.h5", "poses") as f:
        c = read_meta(f)["config"]
        assert (c["visibility_passes"], c["visibility_tol"]) == (1, 0.05)
    # localize's default is pnp's (each CLI default is a literal: the CLI imports no stage at start-up)
    import inspect

    from gsvisloc_cli.cmd_localize import localize_cmd
    from stages.localize import LocalizeConfig

    cli = inspect.signature(localize_cmd).parameters["visibility_passes"].default.default
    assert cli == LocalizeConfig().visibility_passes == default.visibility_passes
    # matches of another scene: refused, not solved against the wrong geometry
    other = write_matches(tmp_path / "other.h5", {name: (kp, X, cam)})
    r = runner.invoke(app, ["pnp", str(other), "-o", str(tmp_path / "o.h5"), "--scene", str(ply), "-q"])
    assert r.exit_code != 0 and "not the scene these matches were made against" in r.output
    assert not (tmp_path / "o.h5").exists()


def test_query_set_summary_metric_and_relative_to_depth_hand_computed():
    """The learning curve's cells: recall at 5 cm/5° (10 cm/10°) and views beyond 1 m on a metric scene; in % of the
    median depth at 2.5 %/2.5° (1 %/1°) and beyond 20 % on a capture; far views without a reason counted apart."""
    from stages.protocols import set_summary

    per = {"a": (1.0, 0.5), "b": (8.0, 1.0), "c": (150.0, 3.0), "d": (float("inf"), float("inf")), "e": (4.0, 6.0)}
    m = {"per_query": {n: {"t_cm": t, "r_deg": r} for n, (t, r) in per.items()}}
    s = set_summary(m, None, {"c": "", "d": "no initial pose"})
    assert s["unit"] == "cm" and s["median_t"] == 8.0 and s["median_r_deg"] == 3.0
    assert s["recall"] == 1 / 5 and s["recall_tight"] == 3 / 5  # a; a, b, e
    assert s["far"] == 2 and s["far_silent"] == 1  # c (no reason) and d
    # a capture in SfM units with median depth 2: t_cm / 2 is % of the depth (1 unit = 100 "cm" = 50 %)
    r = set_summary(m, 2.0)
    assert r["median_t"] == 4.0 and r["recall"] == 1 / 5 and r["recall_tight"] == 1 / 5  # a: 0.5 %, 0.5°
    assert r["far"] == 2 and r["far_silent"] == 0  # c: 75 %, d; no reasons given


def test_the_visibility_test_reads_the_depth_render_it_does_not_make_whole(small_room, rng):
    """Issue 50: visible_points renders the depth only at the pixels its points fall in, and says what the test
    against the whole depth render (visible_matches) says, at the render's own size and at visibility_side, for
    the points the view sees, those hidden behind the surface, behind the camera and outside the image."""
    from stages.geometry.cameras import scaled_camera
    from stages.raster import render

    name, cam, M, g, kp, X = _seen_and_hidden(small_room, rng)
    R, t = np.asarray(M)[:, :3], np.asarray(M)[:, 3]
    centre = -R.T @ t
    X = np.r_[X, [centre - 2.0 * R[2], centre + 50.0 * R[0] + R[2]]]  # behind the camera; far outside the frame
    for side in (0, 160):
        dcam = cam if side == 0 else scaled_camera(cam, 160, round(cam.height * 160 / cam.width))
        want = pnp.visible_matches(X, cam, M, render(g, dcam, M).depth_HW, 0.05)
        got = pnp.visible_points(g, cam, M, X, 0.05, side)
        assert 100 < want.sum() < len(X) - 2 and not want[-2:].any()
        assert np.array_equal(got, want), side
