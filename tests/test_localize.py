"""localize, merge and demo end to end."""
import json
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch
import warnings
from typer.testing import CliRunner

from gsvisloc_cli.app import app
from stages import localize
from stages.geometry import read_poses, read_queries
from stages.nets.config import preset
from stages.nets.model import GSVisLoc
from stages.nets.weights import save_model

runner = CliRunner()


@pytest.fixture(scope="module")
def tiny_model(tmp_path_factory):
    cfg = preset("cpu").with_(num_gaussians=4000, num_points=300, image_width=160, image_height=120)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.manual_seed(0)
        return save_model(GSVisLoc(cfg), tmp_path_factory.mktemp("m") / "m.safetensors")


def test_localize_sharded_then_merged(small_room, tiny_model, tmp_path):
    q = small_room / "queries_with_intrinsics.txt"
    for k in range(2):
        r = runner.invoke(app, ["localize", "--scene", str(small_room / "scene.ply"), "--queries", str(q), "--images",
                                str(small_room / "images"), "--model", str(tiny_model), "-o", str(tmp_path / "out"),
                                "--shard", f"{k}/2", "--refine-iterations", "1", "--json", "-q"])
        assert r.exit_code == 0, r.output
        s = json.loads(r.stdout)
        assert len(s["queries"]) == 2  # 4 test views, every second one
    out = tmp_path / "out"
    for name in ("scene.h5", "scene_feats.h5", "matches.0-of-2.h5", "poses.1-of-2.h5", "matches_guided.0-of-2.h5",
                 "poses_guided.1-of-2.h5", "poses_guided.1-of-2.txt", "refined.0-of-2.h5"):
        assert (out / name).exists(), name
    # the guided match takes the first PnP's poses as its prior, and refinement starts from the guided PnP
    with h5py.File(out / "matches_guided.0-of-2.h5") as f:
        assert json.loads(f.attrs["inputs"])["prior"]["path"] == str((out / "poses.0-of-2.h5").resolve())
    with h5py.File(out / "refined.0-of-2.h5") as f:
        assert str((out / "poses_guided.0-of-2.h5").resolve()) in f.attrs["inputs"]
    r = runner.invoke(app, ["merge", str(out / "refined.0-of-2.h5"), str(out / "refined.1-of-2.h5"),
                            "-o", str(out / "refined.h5"), "--json", "-q"])
    assert r.exit_code == 0, r.output
    assert json.loads(r.stdout)["num_queries"] == 4
    # random weights rarely localize; the failures are recorded as failures, never as made-up poses
    with h5py.File(out / "refined.h5") as f:
        for n in read_queries(q):
            g = f[n]
            assert bool(g["success"][()]) == ("cam_from_world" in g)
    r = runner.invoke(app, ["merge", str(out / "refined.0-of-2.h5"), str(out / "refined.0-of-2.h5"),
                            "-o", str(out / "x.h5")])
    assert r.exit_code == 2 and "is in both" in r.stderr


@pytest.fixture(scope="module")
def demo_work(tmp_path_factory):
    """The demo's work folder: its scene is made by the first demo run and reused by the next."""
    return tmp_path_factory.mktemp("demo")


def test_demo_with_oracle_matches(demo_work):
    r = runner.invoke(app, ["demo", "--oracle-matches", "--work", str(demo_work), "--refine-iterations", "1",
                            "--json"])
    assert r.exit_code == 0, r.output
    assert "ORACLE MATCHES" in r.stderr
    res = json.loads(r.stdout)
    assert res["oracle"] and res["final"]["num_localized"] == 19
    assert res["pnp"]["median_t_cm"] < 0.1 and res["final"]["median_t_cm"] < 0.1  # sub-millimetre
    run_dir = Path(res["run_dir"])
    assert run_dir.parent == demo_work and (run_dir / "cdf.png").exists()
    assert set(read_poses(run_dir / "poses.txt")) == set(read_poses(demo_work / "scene" / "gt_test.txt"))


def test_demo_folder_follows_the_stages_default_settings(monkeypatch):
    """A demo rerun after an upgrade that changed a stage's default gets a new folder: its old artifacts, made
    with the old settings, would be refused on resume (and the demo has no --overwrite)."""
    from dataclasses import dataclass

    from stages import demo, pnp

    before = demo._settings_digest()
    assert demo._settings_digest() == before  # stable

    @dataclass(frozen=True)
    class Changed(pnp.PnPConfig):
        visibility_passes: int = 1

    monkeypatch.setattr(pnp, "PnPConfig", Changed)
    assert demo._settings_digest() != before


def test_the_shipped_model_is_there_and_small():
    from gsvisloc_cli.weights import default_model, resolve_model
    from stages.nets.weights import load_model

    path = default_model()
    assert path is not None and resolve_model(None) == path
    size = path.stat().st_size + path.with_suffix(".json").stat().st_size
    assert size <= 50 * 2 ** 20
    model, model_id = load_model(path)
    assert model.cfg.name == "cpu" and len(model_id) == 64
    assert "scripts/default_model.sh" in json.loads(path.with_suffix(".json").read_text())["provenance"]["note"]
    from gsvisloc_cli.weights import shipped_model

    room = shipped_model("demo_room")  # the demo's single-scene model, with how it was made
    assert room is not None and load_model(room)[0].cfg.name == "cpu"
    note = json.loads(room.with_suffix(".json").read_text())["provenance"]["note"]
    assert "scripts/demo_model.sh" in note and "--minutes 30" in note


def test_commands_take_the_shipped_model_by_default(small_room, tmp_path):
    from gsvisloc_cli.weights import default_model
    from stages.artifacts import sha256_file

    r = runner.invoke(app, ["match", "--scene", str(small_room / "scene.ply"), "--query",
                            str(small_room / "images" / "test" / "000.png"), "--camera",
                            "PINHOLE 320 240 262.5 262.5 160 120", "-o", str(tmp_path / "m.h5"), "--json", "-q"])
    assert r.exit_code == 0, r.output
    with h5py.File(tmp_path / "m.h5") as f:
        assert f.attrs["model_id"] == sha256_file(default_model())
    args = ["localize", "--scene", str(small_room / "scene.ply"), "--query",
            str(small_room / "images" / "test" / "000.png"), "--refine-iterations", "0", "-o", str(tmp_path / "loc"),
            "-q"]
    r = runner.invoke(app, args + ["--image-size", "240x320"])  # portrait network input
    assert r.exit_code == 0, r.output
    with h5py.File(tmp_path / "loc" / "matches.h5") as f:
        cfg = json.loads(f.attrs["config"])
        assert (cfg["image_width"], cfg["image_height"]) == (240, 320)
    r = runner.invoke(app, args + ["--image-size", "240"])
    assert r.exit_code == 2 and "expected WxH" in r.stderr


def test_a_missing_shipped_model_is_a_clear_error(monkeypatch, small_room, tmp_path):
    import gsvisloc_cli.weights as w

    monkeypatch.setattr(w, "HERE", tmp_path)
    for cmd in (["demo", "--work", str(tmp_path)],
                ["localize", "--scene", str(small_room / "scene.ply"), "--query",
                 str(small_room / "images" / "test" / "000.png"), "-o", str(tmp_path / "o")]):
        r = runner.invoke(app, cmd)
        assert r.exit_code == 2 and "shipped model is missing" in r.stderr, r.output


@pytest.mark.slow
def test_demo_localizes_its_held_out_views_with_the_rooms_model_and_with_the_default_one(demo_work):
    """`gsvisloc demo` runs the network chain with the demo room's single-scene model on the room's 19 held-out
    mapping views (README, "Run the demo"; older figures: EXPERIMENTS.md, Appendix A); `--unseen` (also spelled
    `--cross-scene`) with the shipped default model, trained on another room, and beside it the training-free
    render map. The floor (half the views after
    refinement)
    sits well below the measured figure so that a last-bit change of the CPU's arithmetic cannot flip it."""
    from gsvisloc_cli.weights import default_model, shipped_model
    from stages.artifacts import sha256_file

    r = runner.invoke(app, ["demo", "--work", str(demo_work), "--json"])
    assert r.exit_code == 0, r.output
    res = json.loads(r.stdout)
    room = shipped_model("demo_room")
    assert not res["oracle"] and res["model"] == str(room) and "single-scene" in res["what"]
    assert res["final"]["num_queries"] == 19 and res["pnp"]["num_queries"] == 19
    assert res["guided"]["num_queries"] == 19  # the guided match and PnP ran, and were scored apart
    assert res["final"]["recall"]["5cm_5deg"] >= 0.5
    assert "ORACLE" not in r.stderr and "before refine" in r.stderr and "after refine" in r.stderr
    assert "\n  guided " in r.stderr
    assert Path(res["run_dir"]).name.startswith(f"run_{sha256_file(room)[:12]}_")
    with h5py.File(Path(res["run_dir"]) / "matches.h5") as f:  # the network's matches
        found = []
        f.visititems(lambda name, obj: found.append(name) if name.endswith("/keypoints") else None)
        assert len(found) == 19 and f.attrs["model_id"] == sha256_file(room)
    r = runner.invoke(app, ["demo", "--work", str(demo_work), "--cross-scene", "--refine-iterations", "1", "--json"])
    assert r.exit_code == 0, r.output
    res = json.loads(r.stdout)
    assert res["model"] == str(default_model()) and "default model" in res["what"]
    assert res["final"]["num_queries"] == 19
    # beside it the training-free render map from the .ply alone (measured: 63 % first PnP, 74 % guided, 100 % after)
    rm = res["render_map"]
    assert rm["pnp"]["num_queries"] == 19 and rm["guided"]["num_queries"] == 19
    assert rm["final"]["recall"]["5cm_5deg"] >= 0.5
    assert "render map, guided" in r.stderr and "render map, refined" in r.stderr


def test_shipped_model_scripts_orbit_eval_package(tiny_synth, tiny_model, tmp_path):
    """scripts/orbit_views.py -> a scene folder; scripts/eval_unseen.py localizes it; package_model.py copies a
    checkpoint with its threshold and fine read-out set."""
    import subprocess
    import sys
    from pathlib import Path

    from stages.artifacts import sha256_file
    from stages.geometry import camera_center
    from stages.nets.weights import read_model_json

    scripts = Path(__file__).resolve().parents[1] / "scripts"
    views = tmp_path / "views"
    r = subprocess.run([sys.executable, str(scripts / "orbit_views.py"), str(tiny_synth / "scene.ply"), "--out",
                        str(views), "--views", "3", "--up", "0,0,1", "--distance", "3", "--min-coverage", "0",
                        "--camera", "PINHOLE 160 120 131.25 131.25 80 60"], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr[-2000:]
    poses = read_poses(views / "gt_test.txt")
    assert sorted(poses) == [f"test/{k:03d}.png" for k in range(3)]
    assert set(read_queries(views / "queries_with_intrinsics.txt")) == set(poses)
    centres = np.array([camera_center(p) for p in poses.values()])
    dists = np.linalg.norm(centres - centres.mean(0), axis=1)
    assert np.all(dists > 0.5) and all((views / "images" / n).is_file() for n in poses)
    for p in poses.values():  # each camera looks at the orbit's centre, up in the image is world +z
        R = p.rotation.matrix()
        assert R[1] @ np.array([0, 0, 1.0]) < 0  # the camera's y (down) points against world up
    r = subprocess.run([sys.executable, str(scripts / "eval_unseen.py"), str(views), "--out", str(tmp_path / "ev"),
                        "--model", str(tiny_model), "--localize-args", "--threshold 0 --refine-iterations 0"],
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr[-2000:]
    res = json.loads((tmp_path / "ev" / "eval_unseen.json").read_text())
    assert res["pooled"]["pnp"]["num_queries"] == 3 and "views" in res["per_scene"]
    out = tmp_path / "pkg" / "m.safetensors"
    want = "mean" if read_model_json(tiny_model).get("fine_readout", "mean") == "peak" else "peak"  # the other one
    r = subprocess.run([sys.executable, str(scripts / "package_model.py"), str(tiny_model), "--threshold", "0.1",
                        "--fine-readout", want, "--note", "test", "--out", str(out)], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr[-2000:]
    assert sha256_file(out) == sha256_file(tiny_model) and read_model_json(out)["threshold"] == 0.1
    assert read_model_json(out)["fine_readout"] == want
    assert json.loads(out.with_suffix(".json").read_text())["provenance"]["note"] == "test"


def test_heldout_loss_is_chance_for_a_model_that_scores_every_pair_alike(tiny_synth, tiny_model, tmp_path):
    """scripts/research/heldout_loss.py: with the coarse projections zeroed every (cell, point) pair scores alike, so the
    dual-softmax is uniform and the loss must equal log(cells) + log(points); the random model's loss differs."""
    import subprocess
    import sys
    from pathlib import Path

    from stages.nets.weights import load_model

    net, _ = load_model(tiny_model)
    with torch.no_grad():
        for lin in (net.coarse.proj_img, net.coarse.proj_pts):
            lin.weight.zero_()
            lin.bias.zero_()
    flat = save_model(net, tmp_path / "flat.safetensors")
    script = Path(__file__).resolve().parents[1] / "scripts" / "research" / "heldout_loss.py"
    got = {}
    for tag, model in (("flat", flat), ("random", tiny_model)):
        r = subprocess.run([sys.executable, str(script), str(model), "--scenes", str(tiny_synth), "--views", "2",
                            "--json", str(tmp_path / f"{tag}.json")], capture_output=True, text=True)
        assert r.returncode == 0, r.stderr[-2000:]
        got[tag] = json.loads((tmp_path / f"{tag}.json").read_text())["scenes"][0]
    flat_r, rand_r = got["flat"], got["random"]
    assert flat_r["views"] == 2 and flat_r["num_gt"] > 0
    n_points = flat_r["chance"] - np.log(20 * 15)  # 160 x 120 network image: 20 x 15 cells
    assert 10 < np.exp(n_points) < 400  # about the model's 300 points
    assert abs(flat_r["coarse_loss"] - flat_r["chance"]) < 1e-3
    assert abs(rand_r["coarse_loss"] - rand_r["chance"]) > 1e-2 and 0 <= rand_r["top1"] <= rand_r["top1_within1"] <= 1


def test_unverified_views_get_a_second_hypothesis_and_say_why(small_room, tiny_model, tmp_path):
    """Random weights give poses that refinement cannot verify: those queries, and only those, are matched again
    against the scene encoded as --retry-samples subsamples, solved and refined; the ones still unverified keep their
    pose with the reason, in the table and the JSON summary. --retry-samples 0: no retry."""
    from stages.pnp import read_results

    q = small_room / "queries_with_intrinsics.txt"
    args = ["localize", "--scene", str(small_room / "scene.ply"), "--queries", str(q), "--images",
            str(small_room / "images"), "--model", str(tiny_model), "--refine-iterations", "1", "--scene-samples", "1"]
    r = runner.invoke(app, args + ["-o", str(tmp_path / "out"), "--retry-samples", "2", "--json"])
    assert r.exit_code == 0, r.output
    out = tmp_path / "out"
    first = read_results(out / "poses_guided.h5")
    refined = read_results(out / "refined.h5")
    retried = read_results(out / "refined_retry.h5")
    unverified = {n for n, x in refined.items() if x["reason"]}  # no pose, or one refinement could not verify
    assert unverified and set(retried) <= set(first)
    assert set(retried) == unverified | {n for n, x in refined.items() if x["retry"]}
    with h5py.File(out / "scene_feats_retry.h5") as f:
        assert len(f.attrs["sample_sizes"]) == 2
    s = json.loads(r.stdout)
    t = s["timing"]  # this call's time, the scene's preparation apart
    assert t["queries"] == len(refined) and 0 < t["preparation_s"] < t["total_s"]
    assert t["per_query_s"] == pytest.approx((t["total_s"] - t["preparation_s"]) / len(refined), abs=2e-3)
    for n in unverified:
        assert s["queries"][n]["reason"].startswith("unverified: no iteration improved" if refined[n]["success"]
                                                    else "no initial pose")
    assert len(read_poses(out / "poses.txt")) == sum(x["success"] for x in refined.values())  # poses kept
    # a rerun of a finished output, after a retry was kept for a view, redoes nothing and keeps it
    kept = sorted(retried)[0]
    localize.replace_queries(out / "refined.h5", out / "refined_retry.h5", [kept], {"retry": "scene samples 2"})
    r = runner.invoke(app, args + ["-o", str(out), "--retry-samples", "2", "-q"])
    assert r.exit_code == 0, r.output
    assert read_results(out / "refined.h5")[kept]["retry"] == "scene samples 2"
    r = runner.invoke(app, args + ["-o", str(tmp_path / "table")])
    assert r.exit_code == 0 and all(refined[n]["reason"][:20] in r.stderr.replace("\n", "") for n in unverified)
    assert f"{len(refined)} queries in " in r.stderr and " s a query, after the scene's one-off preparation" in r.stderr
    r = runner.invoke(app, args + ["-o", str(tmp_path / "none"), "--retry-samples", "0", "-q"])
    assert r.exit_code == 0 and not (tmp_path / "none" / "matches_retry.h5").exists()


def test_replace_queries_swaps_groups_and_marks_them(small_room, tiny_model, tmp_path):
    """The retry's result replaces a query's group in refined.h5 (nested names too), with the retry attribute."""
    from stages.pnp import read_results, write_poses_txt

    out = tmp_path / "out"
    q = small_room / "queries_with_intrinsics.txt"
    r = runner.invoke(app, ["localize", "--scene", str(small_room / "scene.ply"), "--queries", str(q), "--images",
                            str(small_room / "images"), "--model", str(tiny_model), "--refine-iterations", "1",
                            "--scene-samples", "1", "--retry-samples", "0", "-o", str(out), "-q"])
    assert r.exit_code == 0, r.output
    a, b = out / "refined.h5", out / "poses.h5"  # two poses files of the same queries
    names = sorted(read_results(a))
    localize.replace_queries(a, b, names[:1], {"retry": "scene samples 2"})
    ra, rb = read_results(a), read_results(b)
    assert ra[names[0]]["retry"] == "scene samples 2" and ra[names[0]]["num_inliers"] == rb[names[0]]["num_inliers"]
    assert all(ra[n]["retry"] == "" for n in names[1:]) and sorted(ra) == names
    write_poses_txt(a, tmp_path / "p.txt")
    assert (tmp_path / "p.txt").read_text().count("\n") >= len(names)
