import numpy as np
import pycolmap
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from stages.errors import InputError
from stages.geometry import (camera_center, camera_to_text, format_pose, make_camera, parse_camera, read_poses,
                             read_queries, rigid_from_matrix, rigid_from_wxyz_t, rotmat_from_wxyz, scaled_camera,
                             wxyz_from_rotmat, wxyz_t_from_rigid, write_poses, write_queries)

unit = st.floats(-1, 1, allow_nan=False)


@settings(max_examples=50, deadline=None)
@given(st.tuples(unit, unit, unit, unit).filter(lambda q: np.linalg.norm(q) > 0.1),
       st.tuples(unit, unit, unit))
def test_wxyz_text_order_matches_pycolmap(q, t):
    q = np.array(q) / np.linalg.norm(q)
    rigid = rigid_from_wxyz_t(q, t)
    # pycolmap stores xyzw: the w we gave must be its last component (up to sign)
    xyzw = rigid.rotation.quat
    assert np.allclose(xyzw, [q[1], q[2], q[3], q[0]]) or np.allclose(xyzw, -np.array([q[1], q[2], q[3], q[0]]))
    # our matrix from wxyz equals pycolmap's rotation matrix
    assert np.allclose(rotmat_from_wxyz(q), rigid.rotation.matrix(), atol=1e-9)
    q2, t2 = wxyz_t_from_rigid(rigid)
    assert q2[0] >= 0 and np.allclose(np.abs(q2 @ q), 1.0)
    assert np.allclose(t2, t)
    assert np.allclose(np.abs(wxyz_from_rotmat(rigid.rotation.matrix()) @ q), 1.0)


def test_cam_from_world_convention():
    # a camera at world (0, 0, -5) looking down +z: X_cam = X_world - c
    rigid = rigid_from_wxyz_t([1, 0, 0, 0], [0, 0, 5])
    assert np.allclose(camera_center(rigid), [0, 0, -5])
    X = np.array([1.0, 2.0, 3.0])
    assert np.allclose(rigid * X, X + [0, 0, 5])
    M = np.eye(4)[:3]
    M[:, 3] = [0, 0, 5]
    assert np.allclose(rigid_from_matrix(M).matrix(), rigid.matrix())


def test_parse_camera_validates():
    cam = parse_camera("PINHOLE 640 480 525 525 320 240")
    assert (cam.model.name, cam.width, cam.height) == ("PINHOLE", 640, 480)
    assert parse_camera(camera_to_text(cam)).todict()["params"].tolist() == [525, 525, 320, 240]
    with pytest.raises(InputError, match="unknown camera model"):
        parse_camera("PINHOL 640 480 525 525 320 240")
    with pytest.raises(InputError, match="takes 4 parameters"):
        parse_camera("PINHOLE 640 480 525 320 240")
    with pytest.raises(InputError, match="integers"):
        parse_camera("PINHOLE 640.5 480 525 525 320 240")
    with pytest.raises(InputError, match="not positive"):
        make_camera("PINHOLE", 0, 480, [1, 1, 0, 0])


def test_pixel_centre_convention():
    """u = fx X / Z + cx: a point on the optical axis lands at (cx, cy), the corner of pixel (320, 240)."""
    cam = parse_camera("PINHOLE 640 480 500 500 320 240")
    assert np.allclose(cam.img_from_cam(np.array([[0.0, 0.0, 1.0]])), [[320, 240]])


@pytest.mark.parametrize("text", ["SIMPLE_RADIAL 640 480 525 320 240 0.05", "PINHOLE 640 480 500 510 321 239",
                                  "OPENCV 640 480 500 510 320 240 0.1 0.01 0.001 0.002",
                                  "SIMPLE_PINHOLE 640 480 500 320 240"])
def test_scaled_camera_projects_scaled(text, rng):
    cam = parse_camera(text)
    small = scaled_camera(cam, 480, 480)
    X = np.c_[rng.uniform(-0.5, 0.5, (50, 2)), rng.uniform(1, 3, 50)]
    uv, uv2 = cam.img_from_cam(X), small.img_from_cam(X)
    assert np.allclose(uv2, uv * [480 / 640, 480 / 480], atol=1e-6)


def test_hloc_files_round_trip(tmp_path, rng):
    queries = {"seq-01/frame-000000.color.png": parse_camera("PINHOLE 640 480 525 525 320 240"),
               "b.jpg": parse_camera("SIMPLE_RADIAL 1919 1079 1500.5 959.5 539.5 -0.01")}
    write_queries(tmp_path / "q.txt", queries)
    back = read_queries(tmp_path / "q.txt")
    assert list(back) == list(queries)
    for k in queries:
        assert camera_to_text(back[k]) == camera_to_text(queries[k])
    poses = {}
    for i in range(5):
        q = rng.normal(size=4)
        poses[f"seq-0{i}/f.png"] = rigid_from_wxyz_t(q, rng.normal(size=3))
    write_poses(tmp_path / "p.txt", poses)
    line = (tmp_path / "p.txt").read_text().splitlines()[0].split()
    assert line[0] == "seq-00/f.png" and len(line) == 8
    assert float(line[1]) >= 0  # qw first, canonical sign
    back = read_poses(tmp_path / "p.txt")
    for k in poses:
        assert np.allclose(back[k].matrix(), poses[k].matrix(), atol=1e-12)
    assert format_pose(back["seq-00/f.png"]) == " ".join(line[1:])


@pytest.mark.parametrize("content,fault", [
    ("a.png PINHOLE 640 480 525 525 320\n", "line 1: camera model PINHOLE takes 4"),
    ("a.png FOO 640 480 525 525 320 240\n", "line 1: unknown camera model"),
    ("a.png PINHOLE 640 480 525 525 320 240\na.png PINHOLE 640 480 525 525 320 240\n", "line 2: duplicate"),
    ("# c\n\na.png PINHOLE\n", "line 3: expected"),
])
def test_bad_query_lists(tmp_path, content, fault):
    (tmp_path / "q.txt").write_text(content)
    with pytest.raises(InputError, match=fault) as e:
        read_queries(tmp_path / "q.txt")
    assert str(tmp_path / "q.txt") in str(e.value) and "\n" not in str(e.value)


@pytest.mark.parametrize("content,fault", [
    ("a.png 1 0 0 0 1 2\n", "8 fields"), ("a.png 1 0 0 0 1 2 x\n", "line 1"),
    ("a.png 0 0 0 0 1 2 3\n", "not a rotation"), ("a.png 1 0 0 0 nan 2 3\n", "non-finite"),
])
def test_bad_pose_files(tmp_path, content, fault):
    (tmp_path / "p.txt").write_text(content)
    with pytest.raises(InputError, match=fault):
        read_poses(tmp_path / "p.txt")


def test_names_with_spaces_refused(tmp_path):
    with pytest.raises(InputError, match="whitespace"):
        write_poses(tmp_path / "p.txt", {"a b.png": pycolmap.Rigid3d()})
    assert not (tmp_path / "p.txt").exists()
