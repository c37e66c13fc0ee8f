"""Every bad input ends with exit code 2, one line naming the file and the fault, and no output file."""
import pytest
from typer.testing import CliRunner

from gsvisloc_cli.app import app
from stages.gaussians import write_ply
from stages.gaussians.random import random_gaussians

runner = CliRunner()


def _good(tmp_path, n=200, **kw):
    return write_ply(tmp_path / "good.ply", random_gaussians(n, sh_degree=1, seed=2), **kw)


def _split(path):
    data = path.read_bytes()
    i = data.index(b"end_header\n") + len(b"end_header\n")
    return data[:i].decode(), data[i:]


def truncated(tmp_path):
    p = _good(tmp_path)
    p.write_bytes(p.read_bytes()[:-50])
    return p, "truncated body"


def header_mismatch(tmp_path):
    p = _good(tmp_path)
    head, body = _split(p)
    p.write_bytes(head.replace("property float nz\n", "").encode() + body)  # body still has nz
    return p, "header does not match body"


def missing_property(tmp_path):
    p = _good(tmp_path)
    head, body = _split(p)
    p.write_bytes(head.replace("property float opacity\n", "property float opacityX\n").encode() + body)
    return p, "missing required properties opacity"


def impossible_count(tmp_path):
    p = _good(tmp_path)
    head, body = _split(p)
    p.write_bytes(head.replace("element vertex 200", "element vertex 99999999999").encode() + body)
    return p, "impossible for a file of"


def not_ply(tmp_path):
    p = tmp_path / "photo.ply"
    p.write_bytes(b"\xff\xd8\xff\xe0" + bytes(100))
    return p, "not a PLY file"


def ascii_truncated(tmp_path):
    p = _good(tmp_path, fmt="ascii")
    text = p.read_text().splitlines()
    p.write_text("\n".join(text[:-20]) + "\n")
    return p, "cannot parse PLY body"


def bad_f_rest(tmp_path):
    p = _good(tmp_path)
    head, body = _split(p)
    p.write_bytes(head.replace("property float f_rest_8\n", "property float other\n").encode() + body)
    return p, "8 f_rest properties"


def empty_after_filter(tmp_path):
    g = random_gaussians(100, sh_degree=0)
    g.opacities_N[:] = 0.5
    return write_ply(tmp_path / "faint.ply", g), "nothing left after filtering"


def missing_file(tmp_path):
    return tmp_path / "nope.ply", "no such file"


CASES = [truncated, header_mismatch, missing_property, impossible_count, not_ply, ascii_truncated, bad_f_rest,
         empty_after_filter, missing_file]


@pytest.mark.parametrize("make", CASES, ids=[c.__name__ for c in CASES])
def test_bad_input_exit_2(tmp_path, make):
    path, fault = make(tmp_path)
    out = tmp_path / "out" / "scene.h5"
    r = runner.invoke(app, ["prep-gs", str(path), "-o", str(out)])
    assert r.exit_code == 2, r.output
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1, r.stderr
    assert str(path) in lines[0] and fault in lines[0], lines[0]
    assert not out.exists()
    assert not out.parent.exists() or not list(out.parent.iterdir())  # no temporary file either


def test_bad_flags_exit_2(tmp_path):
    p = _good(tmp_path)
    r = runner.invoke(app, ["prep-gs", str(p), "-o", str(tmp_path / "s.h5"), "--min-opacity", "1.5"])
    assert r.exit_code == 2 and "outside [0, 1]" in r.stderr
    r = runner.invoke(app, ["prep-gs", str(p)])  # no -o
    assert r.exit_code == 2


def test_not_an_artifact(tmp_path):
    from stages.prep_gs import load_scene
    from stages.errors import InputError

    (tmp_path / "x.h5").write_bytes(b"junk")
    with pytest.raises(InputError, match="not an HDF5 file"):
        load_scene(tmp_path / "x.h5")
    p = _good(tmp_path)
    r = runner.invoke(app, ["prep-gs", str(p), "-o", str(tmp_path / "x.h5")])
    assert r.exit_code == 2 and "not a valid scene artifact" in r.stderr and "--overwrite" in r.stderr


@pytest.mark.parametrize("command", ["match", "localize"])
def test_query_flags_checked_alike_by_match_and_localize(tmp_path, command):
    """One parser for the query flags: both commands refuse the same mixes, before any model or scene is read."""
    (tmp_path / "q.txt").write_text("a.png PINHOLE 64 48 50 50 32 24\n")
    base = [command, "--scene", str(tmp_path / "none.ply"), "-o", str(tmp_path / "out")]
    cases = [([], "give exactly one of --query IMG or --queries LIST"),
             (["--queries", str(tmp_path / "q.txt")], "--queries needs --images DIR"),
             (["--queries", str(tmp_path / "q.txt"), "--images", str(tmp_path), "--camera",
               "PINHOLE 64 48 50 50 32 24"], "--camera is for --query")]
    for extra, message in cases:
        r = runner.invoke(app, base + extra)
        assert r.exit_code == 2 and message in r.stderr, (extra, r.output)
    assert not (tmp_path / "out").exists()
