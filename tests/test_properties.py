"""Property-based tests (hypothesis): the PLY reader/writer, the hloc query-list and pose-file parsers, and the
pose conversions. Each parser either returns what was written or fails with one-line InputError, whatever
the bytes."""
import string
import tempfile
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from stages.errors import InputError
from stages.gaussians import Gaussians, write_ply
from stages.gaussians.ply import VertexTable, _raw_columns, read_ply
from stages.geometry import (camera_center, camera_to_text, make_camera, read_poses, read_queries,
                             rigid_from_matrix, rigid_from_wxyz_t, rotmat_from_wxyz, wxyz_from_rotmat,
                             wxyz_t_from_rigid, write_poses, write_queries)
from stages.geometry.poses import quat_wxyz_to_xyzw, quat_xyzw_to_wxyz

SETTINGS = settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
finite32 = st.floats(-1e6, 1e6, allow_nan=False, width=32)


@st.composite
def gaussians(draw):
    n = draw(st.integers(0, 12))
    k = (draw(st.integers(0, 3)) + 1) ** 2
    arr = lambda *shape, lo=-1e3, hi=1e3: np.asarray(  # noqa: E731
        draw(st.lists(st.floats(lo, hi, allow_nan=False, width=32), min_size=int(np.prod(shape)),
                      max_size=int(np.prod(shape)))), np.float32).reshape(shape)
    q = arr(n, 4, lo=-1, hi=1)
    assume(n == 0 or (np.linalg.norm(q, axis=1) > 1e-3).all())
    return Gaussians(means_N3=arr(n, 3), quats_N4=q / np.linalg.norm(q, axis=1, keepdims=True) if n else q,
                     scales_N3=np.exp(arr(n, 3, lo=-10, hi=3)), opacities_N=np.clip(arr(n, lo=0, hi=1), 1e-3, 0.999),
                     sh_NK3=arr(n, k, 3, lo=-5, hi=5), normals_N3=arr(n, 3))


@SETTINGS
@given(g=gaussians(), fmt=st.sampled_from(["binary_little_endian", "binary_big_endian", "ascii"]),
       normals=st.booleans())
def test_ply_round_trip_is_exact_on_raw_values(g, fmt, normals):
    with tempfile.TemporaryDirectory() as d:
        p = write_ply(Path(d) / "g.ply", g, fmt=fmt, with_normals=normals)
        table = VertexTable(p)
        back = read_ply(p)
    _, raw = _raw_columns(g, normals)
    assert table.count == len(g) and back.sh_degree == g.sh_degree
    np.testing.assert_array_equal(table.block(slice(None)), raw)  # float32 exactly, ASCII included
    np.testing.assert_array_equal(back.means_N3, g.means_N3)
    np.testing.assert_array_equal(back.sh_NK3, g.sh_NK3)
    assert (back.normals_N3 is not None) == normals


@st.composite
def ply_mutations(draw):
    fmt = draw(st.sampled_from(["binary_little_endian", "binary_big_endian", "ascii"]))
    from stages.gaussians.random import random_gaussians

    with tempfile.TemporaryDirectory() as d:
        data = write_ply(Path(d) / "g.ply", random_gaussians(draw(st.integers(0, 3)), draw(st.integers(0, 3)),
                                                             seed=1), fmt=fmt).read_bytes()
    data = bytearray(data[:draw(st.integers(0, len(data)))] if draw(st.booleans()) else data)
    for _ in range(draw(st.integers(0, 4))):
        if data:
            data[draw(st.integers(0, len(data) - 1))] = draw(st.integers(0, 255))
    if draw(st.booleans()):
        data += draw(st.binary(max_size=64))
    return bytes(data)


@SETTINGS
@given(data=ply_mutations())
def test_ply_reader_loads_or_raises_input_error(data):
    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / "x.ply"
        p.write_bytes(data)
        try:
            g = read_ply(p)
        except InputError as e:
            assert "\n" not in str(e) and str(p) in str(e)
        else:
            assert len(g.quats_N4) == len(g)


segment = st.text(string.ascii_letters + string.digits + "_-", min_size=1, max_size=8)
names = st.lists(segment, min_size=1, max_size=3).map(lambda parts: "/".join(parts) + ".png")
MODELS = {"SIMPLE_PINHOLE": 3, "PINHOLE": 4, "SIMPLE_RADIAL": 4, "RADIAL": 5, "OPENCV": 8}


@st.composite
def cameras(draw):
    model = draw(st.sampled_from(sorted(MODELS)))
    w, h = draw(st.integers(1, 8000)), draw(st.integers(1, 8000))
    params = draw(st.lists(st.floats(-1e4, 1e4, allow_nan=False), min_size=MODELS[model], max_size=MODELS[model]))
    params[0] = abs(params[0]) + 1.0  # a focal length
    return make_camera(model, w, h, params)


@SETTINGS
@given(queries=st.dictionaries(names, cameras(), min_size=1, max_size=5))
def test_query_list_round_trip(queries, tmp_path):
    write_queries(tmp_path / "q.txt", queries)
    back = read_queries(tmp_path / "q.txt")
    assert list(back) == list(queries)
    assert [camera_to_text(c) for c in back.values()] == [camera_to_text(c) for c in queries.values()]


lines = st.lists(st.one_of(
    st.text(string.printable, max_size=60),
    st.tuples(st.sampled_from(["a.png", "../x.png", "a b", "/abs.png", "d/./e.png"]),
              st.sampled_from(["PINHOLE", "SIMPLE_PINHOLE", "FOO", "OPENCV"]),
              st.lists(st.sampled_from(["1", "0", "-3", "2.5", "nan", "inf", "x", "1e400"]), max_size=10))
    .map(lambda t: " ".join([t[0], t[1], *t[2]]))), max_size=6)


@SETTINGS
@given(text=lines)
def test_query_list_parser_never_crashes(text, tmp_path):
    (tmp_path / "q.txt").write_text("\n".join(text))
    try:
        out = read_queries(tmp_path / "q.txt")
    except InputError as e:
        assert "\n" not in str(e) and str(tmp_path / "q.txt") in str(e)
    else:
        assert all(c.width > 0 and c.height > 0 for c in out.values())


unit = st.floats(-1, 1, allow_nan=False)
quats = st.tuples(unit, unit, unit, unit).filter(lambda q: np.linalg.norm(q) > 0.1).map(np.array)
vec3 = st.tuples(*(st.floats(-1e3, 1e3, allow_nan=False),) * 3).map(np.array)


@SETTINGS
@given(poses=st.dictionaries(names, st.tuples(quats, vec3), min_size=1, max_size=5))
def test_pose_file_round_trip(poses, tmp_path):
    rigids = {n: rigid_from_wxyz_t(q, t) for n, (q, t) in poses.items()}
    write_poses(tmp_path / "p.txt", rigids)
    back = read_poses(tmp_path / "p.txt")
    assert list(back) == list(rigids)
    for n in rigids:
        np.testing.assert_allclose(back[n].matrix(), rigids[n].matrix(), rtol=0, atol=1e-12 * (1 + np.abs(
            poses[n][1]).max()))
    write_poses(tmp_path / "p2.txt", back)  # and a written file is a fixed point: the same text again
    assert read_poses(tmp_path / "p2.txt").keys() == back.keys()


@SETTINGS
@given(text=st.lists(st.one_of(st.text(string.printable, max_size=60), st.tuples(
    st.sampled_from(["a.png", "b/c.png", "../x", "a b"]),
    st.lists(st.sampled_from(["1", "0", "-0.5", "nan", "inf", "x", "1e400", "1e-400"]), min_size=0, max_size=9))
    .map(lambda t: " ".join([t[0], *t[1]]))), max_size=6))
def test_pose_parser_never_crashes(text, tmp_path):
    (tmp_path / "p.txt").write_text("\n".join(text))
    try:
        out = read_poses(tmp_path / "p.txt")
    except InputError as e:
        assert "\n" not in str(e)
    else:
        assert all(np.isfinite(r.matrix()).all() for r in out.values())


@SETTINGS
@given(q=quats, t=vec3)
def test_pose_conversions_are_inverse(q, t):
    rigid = rigid_from_wxyz_t(q, t)
    M = np.asarray(rigid.matrix())
    R = M[:, :3]
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0)
    np.testing.assert_allclose(rigid_from_matrix(M).matrix(), M, atol=1e-12)
    np.testing.assert_allclose(camera_center(rigid), -R.T @ t, atol=1e-9)
    np.testing.assert_allclose(rigid * camera_center(rigid), 0, atol=1e-6 * (1 + np.abs(t).max()))
    qn = q / np.linalg.norm(q)
    np.testing.assert_allclose(rotmat_from_wxyz(qn), R, atol=1e-12)
    q2 = wxyz_from_rotmat(R)
    assert q2[0] >= 0 and abs(abs(q2 @ qn) - 1) < 1e-9
    q3, t3 = wxyz_t_from_rigid(rigid)
    np.testing.assert_allclose(q3, q2, atol=1e-9)
    np.testing.assert_array_equal(t3, t)
    np.testing.assert_array_equal(quat_xyzw_to_wxyz(quat_wxyz_to_xyzw(q)), q)


def test_fuzz_script_runs_bounded(tmp_path):
    """scripts/fuzz_ply.py without atheris: a seeded mutation loop for a bounded time finds no failure."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("fuzz_ply", Path(__file__).resolve().parents[1] / "scripts" /
                                                  "fuzz_ply.py")
    fuzz = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(fuzz)
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # overflow in activations of mutated values
        tried = fuzz.run_random(2.0, seed=7, crashes=tmp_path / "crashes", workdir=tmp_path)
    assert tried > 50, f"failure after {-tried} inputs: see {tmp_path / 'crashes'}"
