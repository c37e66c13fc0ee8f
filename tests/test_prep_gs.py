import json
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest
from typer.testing import CliRunner

from conftest import GUITAR, SH3_FIXTURE, need
from gsvisloc_cli.app import app
from stages import prep_gs
from stages.errors import InputError
from stages.gaussians import write_ply
from stages.gaussians.random import random_gaussians

runner = CliRunner()


def sig64(x):
    return 1.0 / (1.0 + np.exp(-np.asarray(x, np.float64)))


def _blake3_id(path):
    """The scene_id prep-gs must write: BLAKE3 of the file's bytes, here by the package's one-thread hasher."""
    import blake3

    return "blake3:" + blake3.blake3(Path(path).read_bytes()).hexdigest()


@pytest.fixture
def ply(tmp_path):
    g = random_gaussians(5000, sh_degree=3, seed=7)
    return write_ply(tmp_path / "scene.ply", g), g


def test_filter_counts_and_content(tmp_path, ply):
    path, g = ply
    out = prep_gs.run(prep_gs.PrepConfig(min_opacity=0.6, max_gaussians=0), path, tmp_path / "s.h5")
    want = np.flatnonzero(g.opacities_N >= 0.6)
    with h5py.File(out) as f:
        assert f.attrs["format"] == "scene" and f.attrs["scene_id"] == _blake3_id(path)
        idx = f["gaussians/source_index"][...]
        assert np.array_equal(idx, want)
        np.testing.assert_allclose(f["gaussians/means"][...], g.means_N3[want])
        np.testing.assert_allclose(f["gaussians/opacities"][...], g.opacities_N[want], atol=1e-6)
        np.testing.assert_allclose(f["gaussians/scales"][...], g.scales_N3[want], rtol=1e-5)
        np.testing.assert_allclose(f["gaussians/sh"][...], g.sh_NK3[want], atol=1e-6)
        assert f["gaussians"].attrs["num_kept"] == len(want)
        assert f["gaussians"].attrs["sh_degree"] == 3
        assert f["gaussians"].attrs["opacity_hist"].sum() == 5000
        inputs = json.loads(f.attrs["inputs"])
        assert "blake3:" + inputs["scene_ply"]["blake3"] == _blake3_id(path)
        assert json.loads(f.attrs["config"]) == {"min_opacity": 0.6, "max_gaussians": 0, "seed": 0}


def test_nonfinite_dropped(tmp_path):
    g = random_gaussians(100, sh_degree=1, seed=1)
    g.opacities_N[:] = 0.95
    g.means_N3[3, 1] = np.nan
    g.sh_NK3[10, 2, 0] = np.inf
    g.scales_N3[20, 0] = np.inf  # log-scale inf
    path = write_ply(tmp_path / "x.ply", g)
    out = prep_gs.run(prep_gs.PrepConfig(), path, tmp_path / "s.h5")
    s = prep_gs.summary(out)
    assert s["counts"]["num_nonfinite"] == 3 and s["counts"]["num_kept"] == 97
    with h5py.File(out) as f:
        assert not np.isin([3, 10, 20], f["gaussians/source_index"][...]).any()


def test_subsample_seeded_uniform_and_ordered(tmp_path, ply):
    path, g = ply
    runs = {}
    for seed in (0, 0, 1):
        out = prep_gs.run(prep_gs.PrepConfig(min_opacity=0.0, max_gaussians=1000, seed=seed), path,
                          tmp_path / f"s{seed}.h5", overwrite=True)
        with h5py.File(out) as f:
            runs.setdefault(seed, []).append(f["gaussians/source_index"][...])
    a, b = runs[0]
    assert np.array_equal(a, b) and len(a) == 1000
    assert not np.array_equal(a, runs[1][0])
    assert np.all(np.diff(a) > 0)  # file order kept, no repeats
    # uniform: the kept rows spread over the file (each fifth of the file holds about a fifth)
    counts = np.histogram(a, bins=5, range=(0, 5000))[0]
    assert counts.min() > 150


def test_skip_existing_and_overwrite(tmp_path, ply):
    path, _ = ply
    out = tmp_path / "s.h5"
    prep_gs.run(prep_gs.PrepConfig(), path, out)
    mtime = out.stat().st_mtime_ns
    prep_gs.run(prep_gs.PrepConfig(), path, out)  # same inputs and settings: skipped
    assert out.stat().st_mtime_ns == mtime
    with pytest.raises(InputError, match="other inputs or settings"):
        prep_gs.run(prep_gs.PrepConfig(seed=3), path, out)
    prep_gs.run(prep_gs.PrepConfig(seed=3), path, out, overwrite=True)
    assert json.loads(h5py.File(out).attrs["config"])["seed"] == 3


def test_cli_prep_gs_json(tmp_path, ply):
    path, g = ply
    r = runner.invoke(app, ["prep-gs", str(path), "-o", str(tmp_path / "s.h5"), "--max-gaussians", "500", "--json"])
    assert r.exit_code == 0, r.output
    s = json.loads(r.stdout)
    assert s["counts"]["num_source"] == 5000
    assert s["counts"]["num_opaque"] == int((sig64(np.log(g.opacities_N / (1 - g.opacities_N))) >= 0.9).sum())
    assert s["counts"]["num_kept"] == 500 and s["sh_degree"] == 3
    assert "opacity >= 0.9" in r.stderr  # the rich summary goes to stderr


def test_cli_subprocess_does_not_import_torch(tmp_path, ply):
    path, _ = ply
    code = ("import sys; from gsvisloc_cli.app import app\n"
            "try:\n    app(sys.argv[1:], prog_name='gsvisloc')\nexcept SystemExit as e:\n    assert e.code == 0, e.code\n"
            "assert 'torch' not in sys.modules, 'prep-gs imported torch'\nprint('ok')")
    r = subprocess.run([sys.executable, "-c", code, "prep-gs", str(path), "-o", str(tmp_path / "s.h5"), "-q"],
                       capture_output=True, text=True)
    assert r.returncode == 0 and r.stdout.strip() == "ok", r.stderr
    r = subprocess.run(["gsvisloc", "prep-gs", str(path), "-o", str(tmp_path / "t.h5"), "--json", "-q"],
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["counts"]["num_source"] == 5000


@pytest.mark.realdata
def test_real_guitar_done_when(tmp_path):
    """The issue's check: the kept count equals #(sigmoid(opacity) >= 0.9), capped by --max-gaussians."""
    import plyfile

    src = need(GUITAR)
    raw = plyfile.PlyData.read(str(src))["vertex"]["opacity"]
    n_opaque = int((sig64(raw) >= 0.9).sum())
    r = runner.invoke(app, ["prep-gs", str(src), "-o", str(tmp_path / "g.h5"), "--json", "-q"])
    assert r.exit_code == 0, r.output
    assert json.loads(r.stdout)["counts"]["num_kept"] == min(n_opaque, 100_000)
    r = runner.invoke(app, ["prep-gs", str(src), "-o", str(tmp_path / "g2.h5"), "--json", "-q",
                            "--max-gaussians", "1000"])
    assert json.loads(r.stdout)["counts"]["num_kept"] == 1000
    g, meta = prep_gs.load_scene(tmp_path / "g2.h5")
    assert len(g) == 1000 and meta["scene_id"] == _blake3_id(src)


@pytest.mark.realdata
def test_real_sh3_fixture(tmp_path):
    out = prep_gs.run(prep_gs.PrepConfig(min_opacity=0.5), need(SH3_FIXTURE), tmp_path / "s.h5")
    s = prep_gs.summary(out)
    assert s["counts"]["num_source"] == 9080 and s["sh_degree"] == 3
    assert 0 < s["counts"]["num_kept"] < 9080
