"""localize, merge and demo end to end."""
import json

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
    for name in ("scene.h5", "scene_feats.h5", "matches.0-of-2.h5", "poses.1-of-2.h5", "refined.0-of-2.h5"):
        assert (out / name).exists(), name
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


def test_demo_with_oracle_matches(tmp_path):
    r = runner.invoke(app, ["demo", "--oracle-matches", "--work", str(tmp_path), "--refine-iterations", "1",
                            "--json"])
    assert r.exit_code == 0, r.output
    assert "ORACLE MATCHES" in r.stderr
    res = json.loads(r.stdout)
    assert res["oracle"] and res["final"]["num_localized"] == 10
    assert res["pnp"]["median_t_cm"] < 0.1 and res["final"]["median_t_cm"] < 0.1  # sub-millimetre
    assert (tmp_path / "oracle" / "cdf.png").exists()
    assert set(read_poses(tmp_path / "oracle" / "poses.txt")) == set(read_poses(tmp_path / "scene" / "gt_test.txt"))


def test_demo_without_model_says_how(tmp_path):
    r = runner.invoke(app, ["demo", "--work", str(tmp_path)])
    assert r.exit_code == 2 and "--oracle-matches" in r.stderr
