import numpy as np
import plyfile
import pytest

from conftest import GUITAR, SH3_FIXTURE, need
from stages.errors import InputError
from stages.gaussians import (SH_C0, load_gaussians, read_ply, read_splat, resolve_scene_path, write_ply,
                              write_splat)
from stages.gaussians.model import activate, deactivate, sigmoid
from stages.gaussians.random import random_gaussians


def assert_same(a, b, atol=1e-6):
    for name in ("means_N3", "quats_N4", "scales_N3", "opacities_N", "sh_NK3"):
        np.testing.assert_allclose(getattr(a, name), getattr(b, name), atol=atol, rtol=1e-5, err_msg=name)


@pytest.mark.parametrize("fmt", ["binary_little_endian", "ascii", "binary_big_endian"])
@pytest.mark.parametrize("degree", [0, 1, 2, 3])
def test_ply_round_trip(tmp_path, fmt, degree):
    g = random_gaussians(300, sh_degree=degree, seed=degree)
    p = write_ply(tmp_path / "g.ply", g, fmt=fmt)
    back = read_ply(p)
    assert back.sh_degree == degree and len(back) == 300
    assert_same(g, back, atol=1e-5)
    assert np.array_equal(back.source_index_N, np.arange(300))


def test_f_rest_is_channel_major(tmp_path):
    """f_rest_i for i < K-1 are red coefficients, the next K-1 green, then blue (INRIA layout)."""
    g = random_gaussians(4, sh_degree=2)
    p = write_ply(tmp_path / "g.ply", g, fmt="ascii")
    v = plyfile.PlyData.read(str(p))["vertex"]
    k1 = 8  # degree 2: 9 coefficients, 8 beyond DC
    for c in range(3):
        for j in range(k1):
            np.testing.assert_allclose(v[f"f_rest_{c * k1 + j}"], g.sh_NK3[:, 1 + j, c], rtol=1e-6)
    np.testing.assert_allclose(v["f_dc_1"], g.sh_NK3[:, 0, 1], rtol=1e-6)


def test_fast_path_equals_plyfile(tmp_path):
    g = random_gaussians(1000, sh_degree=3, seed=5)
    fast = read_ply(write_ply(tmp_path / "le.ply", g))
    slow = read_ply(write_ply(tmp_path / "be.ply", g, fmt="binary_big_endian"))  # plyfile path
    assert_same(fast, slow, atol=0)


def test_activations():
    x = np.array([-100.0, -2.0, 0.0, 2.0, 100.0], np.float32)
    np.testing.assert_allclose(sigmoid(x), 1.0 / (1.0 + np.exp(-x.astype(np.float64))), rtol=1e-6, atol=1e-37)
    op, sc, q = activate(x, np.log(np.array([[0.5, 1.0, 2.0]])), np.array([[2.0, 0.0, 0.0, 0.0]]))
    np.testing.assert_allclose(sc, [[0.5, 1.0, 2.0]], rtol=1e-6)
    np.testing.assert_allclose(q, [[1, 0, 0, 0]])
    raw_op, raw_s, _ = deactivate(np.array([0.25, 0.9]), np.array([[0.1, 1, 10]]), q)
    np.testing.assert_allclose(raw_op, np.log([0.25 / 0.75, 0.9 / 0.1]), rtol=1e-5)
    np.testing.assert_allclose(raw_s, np.log([[0.1, 1, 10]]), rtol=1e-5)


def test_extra_properties_ignored_with_note(tmp_path):
    g = random_gaussians(10, sh_degree=0)
    p = write_ply(tmp_path / "g.ply", g, fmt="ascii")
    v = plyfile.PlyData.read(str(p))["vertex"].data
    import numpy.lib.recfunctions as rfn
    v2 = rfn.append_fields(v, "semantic_id", np.arange(10, dtype=np.float32), usemask=False)
    plyfile.PlyData([plyfile.PlyElement.describe(v2, "vertex")]).write(str(tmp_path / "x.ply"))
    back = read_ply(tmp_path / "x.ply")
    assert any("semantic_id" in n for n in back.notes)
    assert_same(g, back, atol=1e-5)


def test_normals_optional(tmp_path):
    g = random_gaussians(50, sh_degree=1)
    back = read_ply(write_ply(tmp_path / "g.ply", g, with_normals=False))
    assert back.normals_N3 is None
    assert_same(g, back)


def test_splat_round_trip(tmp_path):
    g = random_gaussians(500, sh_degree=0, seed=3)
    g.sh_NK3[:] = np.clip(g.sh_NK3, -1.7, 1.7)  # inside the 8-bit colour range
    back = read_splat(write_splat(tmp_path / "g.splat", g))
    assert (tmp_path / "g.splat").stat().st_size == 32 * 500
    np.testing.assert_array_equal(back.means_N3, g.means_N3)
    np.testing.assert_array_equal(back.scales_N3, g.scales_N3)
    np.testing.assert_allclose(back.opacities_N, g.opacities_N, atol=0.5 / 255 + 1e-6)
    np.testing.assert_allclose(back.sh_NK3 * SH_C0, g.sh_NK3 * SH_C0, atol=0.5 / 255 + 1e-6)
    dots = np.abs((back.quats_N4 * g.quats_N4).sum(1))
    assert dots.min() > 0.99
    assert load_gaussians(tmp_path / "g.splat").sh_degree == 0
    (tmp_path / "bad.splat").write_bytes(b"x" * 33)
    with pytest.raises(InputError, match="multiple of 32"):
        read_splat(tmp_path / "bad.splat")


def test_inria_folder_latest_iteration(tmp_path):
    for it, n in ((7000, 10), (30000, 20), (500, 5)):
        d = tmp_path / "out" / "point_cloud" / f"iteration_{it}"
        d.mkdir(parents=True)
        write_ply(d / "point_cloud.ply", random_gaussians(n, 0))
    assert resolve_scene_path(tmp_path / "out").parent.name == "iteration_30000"
    assert len(load_gaussians(tmp_path / "out")) == 20
    with pytest.raises(InputError, match="no point_cloud.ply"):
        resolve_scene_path(tmp_path / "out" / "point_cloud")
    (tmp_path / "out" / "point_cloud" / "iteration_40000").mkdir()  # a save that never finished
    with pytest.raises(InputError, match="iteration_40000 holds no point_cloud.ply"):
        resolve_scene_path(tmp_path / "out")


@pytest.mark.realdata
def test_real_guitar():
    g = read_ply(need(GUITAR))
    assert len(g) == 90_854 and g.sh_degree == 0
    assert np.allclose(g.normals_N3, 0)
    assert np.isfinite(g.means_N3).all()
    assert np.allclose(np.linalg.norm(g.quats_N4, axis=1), 1, atol=1e-5)
    v = plyfile.PlyData.read(str(GUITAR))["vertex"]  # the slow reference reader
    np.testing.assert_array_equal(g.means_N3[:, 0], v["x"])
    np.testing.assert_allclose(g.opacities_N, 1 / (1 + np.exp(-v["opacity"].astype(np.float64))), rtol=1e-6)


@pytest.mark.realdata
def test_real_sh3_fixture():
    g = read_ply(need(SH3_FIXTURE))
    assert len(g) == 9_080 and g.sh_degree == 3 and g.sh_NK3.shape == (9080, 16, 3)
    v = plyfile.PlyData.read(str(SH3_FIXTURE))["vertex"]
    np.testing.assert_array_equal(g.sh_NK3[:, 1:, 0], np.stack([v[f"f_rest_{i}"] for i in range(15)], 1))
    np.testing.assert_array_equal(g.sh_NK3[:, 1:, 2], np.stack([v[f"f_rest_{30 + i}"] for i in range(15)], 1))
    assert 0.05 < g.opacities_N.mean() < 0.2  # the README's 0.12


def test_the_shared_3dgs_is_read_once_read_only_and_again_when_the_file_changes(tmp_path, monkeypatch):
    """Issue 50: localize's stages take the 3DGS that the stage before them read (one file read, not six); nobody can
    change the shared arrays, and a rewritten file is read again."""
    import os

    from stages import gaussians as G

    path = tmp_path / "s.ply"
    write_ply(path, random_gaussians(500, 2, seed=1))
    reads = []
    real = G.load_gaussians
    monkeypatch.setattr(G, "load_gaussians", lambda p: reads.append(p) or real(p))
    a = G.load_gaussians_shared(path)
    assert G.load_gaussians_shared(str(path)) is a and len(reads) == 1
    fresh = real(path)
    assert np.array_equal(a.means_N3, fresh.means_N3) and np.array_equal(a.sh_NK3, fresh.sh_NK3)
    with pytest.raises(ValueError):
        a.opacities_N[0] = 0.5
    write_ply(path, random_gaussians(500, 2, seed=2))
    st = path.stat()
    os.utime(path, ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))  # another mtime even within one clock tick
    b = G.load_gaussians_shared(path)
    assert len(reads) == 2 and not np.array_equal(b.means_N3, a.means_N3)
    G.clear_shared()
    assert G.load_gaussians_shared(path) is not b and len(reads) == 3
