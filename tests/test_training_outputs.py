"""A user's own 3DGS training output read as it is: INRIA (cameras.json, cfg_args, point_cloud/iteration_N) and
nerfstudio splatfacto (exported PLY + transforms.json + dataparser_transforms.json), written here from a synth
scene by scripts/user_scene.py as those tools write them; and evaluate's default query set."""
from __future__ import annotations

import importlib.util
import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from gsvisloc_cli.app import app
from stages.errors import InputError
from stages.geometry import read_poses, read_queries

ROOT = Path(__file__).resolve().parents[1]
runner = CliRunner()


def _layouts():
    spec = importlib.util.spec_from_file_location("user_scene", ROOT / "scripts" / "user_scene.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _max_rel_error(folder: Path, truth: Path) -> float:
    """Largest |got - want| / max|want| over the poses of gt_train + gt_test against truth.txt (same names)."""
    want = {n: np.asarray(r.matrix()) for n, r in read_poses(truth).items()}
    got = {n: np.asarray(r.matrix()) for f in ("gt_train.txt", "gt_test.txt") for n, r in read_poses(folder / f).items()}
    assert set(got) == set(want)
    return max(float(np.abs(got[n] - want[n]).max() / np.abs(want[n]).max()) for n in want)


@pytest.fixture
def inria(tiny_synth, tmp_path):
    out = tmp_path / "output" / "run1"
    out.parent.mkdir()
    _layouts().inria_layout(tiny_synth, out)
    return out


def test_inria_output_gives_every_pose_and_the_latest_ply(inria, tiny_synth, tmp_path):
    r = runner.invoke(app, ["dataset", "inria", str(inria), "-o", str(tmp_path / "d"), "--json", "-q"])
    assert r.exit_code == 0, r.output
    s = json.loads(r.stdout)
    assert (s["train_views"], s["test_views"]) == (5, 1)  # 6 views, every 8th held out: the first
    assert _max_rel_error(tmp_path / "d", inria / "truth.txt") < 1e-6
    assert (tmp_path / "d" / "scene.ply").resolve() == (tiny_synth / "scene.ply").resolve()
    assert (tmp_path / "d" / "scene.ply").readlink().parent.name == "iteration_30000"  # not 7000
    want = read_queries(tiny_synth / "queries_with_intrinsics.txt")["test/000.png"]
    cam = read_queries(tmp_path / "d" / "queries_with_intrinsics.txt")["test_000.png"]
    assert cam.model.name == "PINHOLE" and np.allclose(cam.params, want.params)
    # the training loader takes the output folder itself, with the same split
    from stages.data.scenes import load_scene_data

    sd = load_scene_data(inria)
    assert [v.name for v in sd.test] == ["test_000.png"] and len(sd.train) == 5
    assert sd.ply.parent.name == "iteration_30000" and sd.train[0].image_path.is_file()


def test_inria_without_sparse_uses_cameras_json(tiny_synth, tmp_path):
    out = tmp_path / "run"
    _layouts().inria_layout(tiny_synth, out, sparse=False)
    r = runner.invoke(app, ["dataset", "inria", str(out), "-o", str(tmp_path / "d"), "-q"])
    assert r.exit_code == 0, r.output
    assert _max_rel_error(tmp_path / "d", out / "truth.txt") < 1e-6
    cam = read_queries(tmp_path / "d" / "queries_with_intrinsics.txt")["test_000.png"]
    assert cam.model.name == "PINHOLE" and np.allclose(cam.params, [131.25, 131.25, 80, 60], rtol=1e-9)


def test_inria_sparse_cameras_win_and_keep_their_distortion(inria, tmp_path):
    txt = _source(inria) / "sparse" / "0" / "cameras.txt"
    lines = [ln if ln.startswith("#") else "1 OPENCV 160 120 131.25 131.25 80 60 0.05 -0.01 0 0"
             for ln in txt.read_text().splitlines()]
    txt.write_text("\n".join(lines) + "\n")
    r = runner.invoke(app, ["dataset", "inria", str(inria), "-o", str(tmp_path / "d"), "-q"])
    assert r.exit_code == 0, r.output
    cam = read_queries(tmp_path / "d" / "queries_with_intrinsics.txt")["test_000.png"]
    assert cam.model.name == "OPENCV" and np.allclose(cam.params[4:6], [0.05, -0.01])


def _source(inria: Path) -> Path:
    return inria.parent / f"{inria.name}_source"


def test_inria_bad_input_is_refused_with_the_reason(inria, tmp_path):
    from stages.datasets.inria import parse_cfg_args, read_inria

    good = json.loads((inria / "cameras.json").read_text())

    def refused(match):
        with pytest.raises(InputError, match=match):
            read_inria(inria)

    for edit, match in (
        (lambda c: c[0].pop("fx"), "missing fx"),
        (lambda c: c[1].__setitem__("rotation", [[1, 0, 0], [0, 2, 0], [0, 0, 1]]), "not a rotation matrix"),
        (lambda c: c[1].__setitem__("rotation", [[1, 0, 0], [0, 1, 0], [0, 0, -1]]), "not a rotation matrix"),
        (lambda c: c[2].__setitem__("img_name", "nope"), "names image 'nope', which is not in the image folder"),
    ):
        cams = json.loads(json.dumps(good))
        edit(cams)
        (inria / "cameras.json").write_text(json.dumps(cams))
        refused(match)
    (inria / "cameras.json").write_text(json.dumps(good))
    read_inria(inria)  # restored: reads again
    # cfg_args is parsed as literals, never run
    cfg = (inria / "cfg_args").read_text()
    for bad in ("__import__('os').system('touch PWNED')", "Namespace(source_path=__import__('os').getcwd())",
                "Namespace('x', eval=True)", "sh_degree=3"):
        (inria / "cfg_args").write_text(bad)
        with pytest.raises(InputError, match="Namespace"):
            parse_cfg_args(inria / "cfg_args")
    assert not Path("PWNED").exists()
    (inria / "cfg_args").write_text(cfg)
    # a renamed image: sparse/0 and cameras.json disagree on its pose
    images_txt = _source(inria) / "sparse" / "0" / "images.txt"
    text = images_txt.read_text()
    images_txt.write_text(text.replace("train_000.png", "TMP").replace("train_001.png", "train_000.png")
                          .replace("TMP", "train_001.png"))
    refused("disagree on its pose")
    images_txt.write_text(text)
    # an image the cameras name is gone
    gone = _source(inria) / "images" / "train_002.png"
    target = gone.readlink()
    gone.unlink()
    refused("'train_002', which is not in the image folder")
    gone.symlink_to(target)
    # the latest iteration folder without its PLY (an interrupted save)
    (inria / "point_cloud" / "iteration_40000").mkdir()
    r = runner.invoke(app, ["dataset", "inria", str(inria), "-o", str(tmp_path / "d")])
    assert r.exit_code == 2 and "iteration_40000 holds no point_cloud.ply" in r.stderr
    # trained elsewhere: source_path does not exist here
    shutil.rmtree(inria / "point_cloud" / "iteration_40000")
    (inria / "cfg_args").write_text(cfg.replace(str(_source(inria)), "/nowhere/data"))
    refused("--source DIR -o SCENE_DIR")
    r = runner.invoke(app, ["dataset", "inria", str(inria), "--source", str(_source(inria)), "-o", str(tmp_path / "d")])
    assert r.exit_code == 0, r.output  # --source says where the data is now


def test_train_and_localize_take_the_inria_output_folder(inria, tmp_path):
    run = tmp_path / "run"
    r = runner.invoke(app, ["train", "--scenes", str(inria), "-o", str(run), "--image-size", "160x120", "--minutes",
                            "0", "--set", "num_points=150", "--set", "num_gaussians=2000", "-q"])
    assert r.exit_code == 0, r.output
    assert json.loads((run / "last.json").read_text())["train"]["global_step"] == 1
    src = _source(inria)
    (tmp_path / "q.txt").write_text("train_003.png PINHOLE 160 120 131.25 131.25 80 60\n")
    r = runner.invoke(app, ["localize", "--scene", str(inria), "--queries", str(tmp_path / "q.txt"), "--images",
                            str(src / "images"), "-m", str(run / "last.safetensors"), "-o", str(tmp_path / "loc"),
                            "--refine-iterations", "0", "-q", "--json"])
    assert r.exit_code == 0, r.output
    assert list(json.loads(r.stdout)["queries"]) == ["train_003.png"]


def test_splatfacto_cameras_are_moved_into_the_exported_plys_frame(tiny_synth, tmp_path):
    ns = tmp_path / "ns"
    _layouts().splatfacto_layout(tiny_synth, ns, seed=3)
    # transforms.json holds the cameras in the frame before nerfstudio's transform: not the PLY's
    from stages.geometry.nerfstudio import read_transforms

    before = read_transforms(ns / "data" / "transforms.json")
    truth = {n: np.asarray(r.matrix()) for n, r in read_poses(ns / "truth.txt").items()}
    assert min(np.abs(before[n][0] - truth[n]).max() for n in truth) > 0.1
    r = runner.invoke(app, ["dataset", "splatfacto", str(ns / "run"), "--ply", str(ns / "export" / "splat.ply"),
                            "--data", str(ns / "data"), "-o", str(tmp_path / "d"), "--json", "-q"])
    assert r.exit_code == 0, r.output
    assert _max_rel_error(tmp_path / "d", ns / "truth.txt") < 1e-6
    s = json.loads(r.stdout)
    T = json.loads((ns / "run" / "dataparser_transforms.json").read_text())
    assert s["units_per_source_unit"] == pytest.approx(T["scale"]) and s["dataset"] == "splatfacto"
    # a transform that is not a rotation is refused
    T["transform"][0][0] *= 2
    (ns / "run" / "dataparser_transforms.json").write_text(json.dumps(T))
    r = runner.invoke(app, ["dataset", "splatfacto", str(ns / "run"), "--ply", str(ns / "export" / "splat.ply"),
                            "--data", str(ns / "data"), "-o", str(tmp_path / "d2")])
    assert r.exit_code == 2 and "not a rotation" in r.stderr


def test_the_frame_change_round_trips_and_keeps_projections():
    from stages.datasets.splatfacto import from_dataparser_frame, to_dataparser_frame
    from stages.geometry import rotmat_from_wxyz

    rng = np.random.default_rng(0)
    A = rotmat_from_wxyz([0.8, 0.1, -0.5, 0.3] / np.linalg.norm([0.8, 0.1, -0.5, 0.3]))
    T, s = np.c_[A, [0.3, -1.0, 2.0]], 0.37
    R = rotmat_from_wxyz([0.2, 0.9, 0.1, -0.4] / np.linalg.norm([0.2, 0.9, 0.1, -0.4]))
    M = np.c_[R, [0.5, 0.2, 1.5]]
    M2 = to_dataparser_frame(M, T, s)
    assert np.allclose(from_dataparser_frame(M2, T, s), M)
    X = rng.normal(size=(20, 3))
    X2 = s * (X @ A.T + T[:, 3])  # the same points in the dataparser frame
    p = X @ M[:, :3].T + M[:, 3]
    p2 = X2 @ M2[:, :3].T + M2[:, 3]
    assert np.allclose(p2, s * p)  # depths scale by s, so pixel projections are unchanged


# --- evaluate: which queries are scored ---------------------------------------------------------------------

def _thirty(tmp_path):
    from stages.geometry import rigid_from_matrix, rotmat_from_wxyz, write_poses

    rng = np.random.default_rng(5)
    gt = {}
    for i in range(30):
        q = rng.normal(size=4)
        gt[f"q{i:02d}.png"] = rigid_from_matrix(np.c_[rotmat_from_wxyz(q / np.linalg.norm(q)), rng.normal(size=3)])
    write_poses(tmp_path / "gt.txt", gt)
    names = sorted(gt)
    write_poses(tmp_path / "est.txt", {n: gt[n] for n in names[3:]})
    with open(tmp_path / "est.txt", "a") as f:  # one of the three is listed as a failure, as pnp writes them
        f.write(f"# {names[0]}: not localized (too few matches)\n")
    return gt


def test_evaluate_counts_every_ground_truth_query_by_default(tmp_path):
    _thirty(tmp_path)
    r = runner.invoke(app, ["evaluate", str(tmp_path / "est.txt"), "--gt", str(tmp_path / "gt.txt"), "--json"])
    assert r.exit_code == 0, r.output
    m = json.loads(r.stdout)
    assert m["num_queries"] == 30 and m["num_localized"] == 27 and m["num_missing"] == 3
    assert m["recall"]["5cm_5deg"] == pytest.approx(0.9)
    assert "every query of the ground truth (30)" in r.stderr


def test_evaluate_with_a_colmap_ground_truth_says_what_it_scored(tmp_path):
    from stages.datasets.layout import _colmap_model
    from stages.data.scenes import View
    from stages.geometry import make_camera

    gt = _thirty(tmp_path)
    cam = make_camera("PINHOLE", 64, 48, [50, 50, 32, 24])
    views = [View(n, tmp_path / n, cam, np.asarray(r.matrix())) for n, r in gt.items()]
    (tmp_path / "model").mkdir()
    _colmap_model(views, None, None).write_text(str(tmp_path / "model"))
    r = runner.invoke(app, ["evaluate", str(tmp_path / "est.txt"), "--gt", str(tmp_path / "model"), "--json"])
    assert r.exit_code == 0, r.output
    m = json.loads(r.stdout)
    assert m["num_queries"] == 27 and "queries of the estimates" in m["query_set"] and "--queries" in r.stderr
    r = runner.invoke(app, ["evaluate", str(tmp_path / "est.txt"), "--gt", str(tmp_path / "model"), "--queries",
                            str(tmp_path / "gt.txt"), "--json"])
    m = json.loads(r.stdout)
    assert m["num_queries"] == 30 and m["recall"]["5cm_5deg"] == pytest.approx(0.9)
