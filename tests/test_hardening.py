"""Bad input of every kind ends in exit code 2 with one line (file, fault, hint); internal errors in 1; no
traceback without --debug; checkpoints are never unpickled. (PLY faults of the header and body are in
test_bad_input.py; interruption, resume and locks with real processes in test_interrupt.py.)"""
import json
import pickle
import re
from pathlib import Path

import cv2
import h5py
import numpy as np
import pytest
from typer.testing import CliRunner

from gsvisloc_cli.app import app
from stages import prep_gs
from stages.errors import InputError
from stages.gaussians import load_gaussians, write_ply
from stages.gaussians.random import random_gaussians

runner = CliRunner()
ROOT = Path(__file__).resolve().parents[1]


def _one_line_exit_2(r, *needles):
    assert r.exit_code == 2, r.output
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in r.stderr, r.stderr
    for n in needles:
        assert n in lines[0], lines[0]
    return lines[0]


# --- PLY values: NaN/Inf, zero or negative scales, zero quaternions; ASCII and big-endian files -----------

def _opaque(n=300, seed=2):
    g = random_gaussians(n, sh_degree=1, seed=seed)
    g.opacities_N[:] = 0.95
    return g


def _raw_ply(tmp_path, edit, fmt="binary_little_endian"):
    """A PLY whose raw rows 0..9 are edited by ``edit(raw_rows, names)`` before writing."""
    from stages.gaussians.ply import _raw_columns

    g = _opaque()
    names, raw = _raw_columns(g, True)
    edit(raw, names)
    p = tmp_path / f"edited_{fmt}.ply"
    if fmt == "binary_little_endian":
        head = "ply\nformat binary_little_endian 1.0\n" + f"element vertex {len(raw)}\n"
        head += "".join(f"property float {n}\n" for n in names) + "end_header\n"
        p.write_bytes(head.encode() + raw.astype("<f4").tobytes())
    else:
        import plyfile

        arr = np.empty(len(raw), dtype=[(n, ">f4") for n in names])
        for j, n in enumerate(names):
            arr[n] = raw[:, j]
        plyfile.PlyData([plyfile.PlyElement.describe(arr, "vertex")], text=fmt == "ascii",
                        byte_order=">").write(str(p))
    return p


def _set(cols, value, rows=slice(0, 10)):
    def edit(raw, names):
        for c in cols:
            raw[rows, names.index(c)] = value
    return edit


VALUE_FAULTS = {
    "nan_position": _set(["x"], np.nan),
    "inf_sh": _set(["f_dc_1"], np.inf),
    "zero_scale": _set(["scale_0"], -np.inf),            # log-scale of a zero scale
    "vanishing_scale": _set(["scale_2"], -200.0),        # exp(-200) = 0 in float32
    "huge_scale": _set(["scale_1"], 120.0),
    "zero_quaternion": _set(["rot_0", "rot_1", "rot_2", "rot_3"], 0.0),
}


@pytest.mark.parametrize("fmt", ["binary_little_endian", "binary_big_endian", "ascii"])
@pytest.mark.parametrize("fault", list(VALUE_FAULTS))
def test_broken_gaussians_dropped_and_counted(tmp_path, fault, fmt):
    p = _raw_ply(tmp_path, VALUE_FAULTS[fault], fmt)
    g, counts, _ = prep_gs.prepare(prep_gs.PrepConfig(max_gaussians=0), p)
    assert counts["num_nonfinite"] == 10 and counts["num_kept"] == 290
    assert np.isfinite(g.scales_N3).all() and (g.scales_N3 > 0).all() and np.isfinite(g.means_N3).all()
    assert np.isfinite(g.sh_NK3).all() and set(g.source_index_N.tolist()) == set(range(10, 300))
    # the full scene for refine/render leaves them out too (the rasterizer cannot draw them)
    full = load_gaussians(p)
    assert len(full) == 290 and "left out 10" in full.notes[-1]


def test_splat_nonpositive_scales_dropped(tmp_path):
    from stages.gaussians import write_splat

    g = _opaque(100)
    g.scales_N3[:5, 0] = 0.0
    g.scales_N3[5:8, 1] = -0.1
    _, counts, _ = prep_gs.prepare(prep_gs.PrepConfig(max_gaussians=0, min_opacity=0.5),
                                   write_splat(tmp_path / "s.splat", g))
    assert counts["num_nonfinite"] == 8 and counts["num_kept"] == 92


def _header_edit(tmp_path, fmt, old, new):
    p = write_ply(tmp_path / f"h_{fmt}.ply", _opaque(50), fmt=fmt)
    data = p.read_bytes()
    i = data.index(b"end_header\n")
    p.write_bytes(data[:i].replace(old, new, 1) + data[i:])
    return p


@pytest.mark.parametrize("fmt", ["ascii", "binary_big_endian"])
@pytest.mark.parametrize("case", ["absurd_count", "truncated", "missing_property", "duplicate_property"])
def test_ascii_and_big_endian_faults_exit_2(tmp_path, fmt, case):
    if case == "absurd_count":  # would make plyfile allocate terabytes
        p, fault = _header_edit(tmp_path, fmt, b"element vertex 50", b"element vertex 1099511627776"), "impossible"
    elif case == "truncated":
        p = write_ply(tmp_path / "t.ply", _opaque(50), fmt=fmt)
        p.write_bytes(p.read_bytes()[:-300])
        fault = "truncated body" if fmt == "binary_big_endian" else "cannot parse PLY body"
    elif case == "missing_property":
        p, fault = _header_edit(tmp_path, fmt, b"property float scale_1\n", b""), "missing required properties"
    else:
        p, fault = _header_edit(tmp_path, fmt, b"property float y\n", b"property float x\n"), "occurs twice"
    out = tmp_path / "o" / "s.h5"
    _one_line_exit_2(runner.invoke(app, ["prep-gs", str(p), "-o", str(out)]), str(p), fault)
    assert not out.exists()


# --- images ---------------------------------------------------------------------------------------------

@pytest.fixture
def rgb():
    return np.random.default_rng(5).integers(0, 256, (48, 64, 3), dtype=np.uint8)


def test_image_kinds_read_as_stored_rgb(tmp_path, rgb):
    from PIL import Image

    from stages.images import read_rgb

    Image.fromarray(rgb).save(tmp_path / "c.png")
    assert np.array_equal(read_rgb(tmp_path / "c.png"), rgb)
    Image.fromarray(rgb[:, :, 0]).save(tmp_path / "g.png")  # grayscale
    assert np.array_equal(read_rgb(tmp_path / "g.png"), np.repeat(rgb[:, :, :1], 3, 2))
    Image.fromarray(np.dstack([rgb, np.zeros_like(rgb[:, :, 0])])).save(tmp_path / "a.png")  # RGBA: alpha dropped
    assert np.array_equal(read_rgb(tmp_path / "a.png"), rgb)
    cv2.imwrite(str(tmp_path / "c16.png"), rgb[:, :, ::-1].astype(np.uint16) * 257)  # 16-bit RGB
    assert np.array_equal(read_rgb(tmp_path / "c16.png"), rgb)
    cv2.imwrite(str(tmp_path / "g16.png"), (rgb[:, :, 0].astype(np.uint16) << 8) | 0x7F)  # 16-bit gray: not clipped
    assert np.array_equal(read_rgb(tmp_path / "g16.png")[:, :, 1], rgb[:, :, 0])
    ex = Image.Exif()
    ex[0x0112] = 6  # "rotate 90 degrees": not applied, pixels and size as stored (COLMAP's convention)
    Image.fromarray(rgb).save(tmp_path / "r.jpg", exif=ex, quality=95)
    assert read_rgb(tmp_path / "r.jpg").shape == (48, 64, 3)


def test_truncated_jpeg_refused(tmp_path, rgb):
    """OpenCV decodes a truncated JPEG with a grey bottom and only a libjpeg warning; it must be an error."""
    from stages.images import read_rgb

    cv2.imwrite(str(tmp_path / "x.jpg"), rgb)
    data = (tmp_path / "x.jpg").read_bytes()
    (tmp_path / "x.jpg").write_bytes(data[: len(data) // 2])
    with pytest.raises(InputError, match="corrupt or truncated image") as e:
        read_rgb(tmp_path / "x.jpg")
    assert str(tmp_path / "x.jpg") in str(e.value)
    (tmp_path / "n.png").write_bytes(b"\x89PNG\r\n\x1a\n" + bytes(40))
    with pytest.raises(InputError, match="not a readable image|corrupt"):
        read_rgb(tmp_path / "n.png")


def test_pixel_limit_checked_before_decoding(tmp_path, rgb, monkeypatch):
    from PIL import Image

    from stages import images

    Image.fromarray(rgb).save(tmp_path / "c.png")
    with pytest.raises(InputError, match=r"64x48 = 3,072 pixels, more than the limit of 3,000 \(raise it with "
                                         r"--max-image-pixels"):
        images.read_rgb(tmp_path / "c.png", max_pixels=3000)
    assert images.read_rgb(tmp_path / "c.png", max_pixels=0).shape == (48, 64, 3)
    loaded = []
    monkeypatch.setattr(Image.Image, "load", lambda self: loaded.append(1))
    with pytest.raises(InputError, match="more than the limit"):
        images.read_rgb(tmp_path / "c.png", max_pixels=3000)
    assert not loaded  # refused from the header: nothing was decoded


def test_image_faults_through_the_cli(tmp_path, rgb):
    """match reads the image before the model: exit 2 with one line for each image fault."""
    from PIL import Image

    Image.fromarray(rgb).save(tmp_path / "c.png")
    ex = Image.Exif()
    ex[0x0112] = 6
    Image.fromarray(rgb).save(tmp_path / "r.jpg", exif=ex)
    (tmp_path / "bad.png").write_bytes(b"not an image at all")
    base = ["match", "--scene", str(tmp_path / "none.ply"), "--model", str(tmp_path / "none.safetensors"),
            "-o", str(tmp_path / "m.h5")]
    _one_line_exit_2(runner.invoke(app, base + ["--query", str(tmp_path / "c.png"), "--max-image-pixels", "1000"]),
                     str(tmp_path / "c.png"), "more than the limit of 1,000")
    _one_line_exit_2(runner.invoke(app, base + ["--query", str(tmp_path / "bad.png")]), "not a readable image")
    # a camera for the rotated view of an EXIF-rotated photo: the hint says why the sizes differ
    line = _one_line_exit_2(runner.invoke(app, base + ["--query", str(tmp_path / "r.jpg"), "--camera",
                                                       "PINHOLE 48 64 50 50 24 32"]), "image is 64x48")
    assert "EXIF rotation" in line and "stored pixels" in line


# --- query lists: names that escape the image folder ------------------------------------------------------

@pytest.mark.parametrize("name,fault", [("../../x.png", "escapes the image folder"), ("a/../../x.png", "escapes"),
                                        ("/etc/passwd", "absolute path"), ("./a.png", "'.' path component"),
                                        ("a//b.png", "empty or '.' path component")])
def test_query_names_must_stay_inside_the_image_folder(tmp_path, name, fault):
    from stages.geometry import read_poses, read_queries

    (tmp_path / "q.txt").write_text(f"ok.png PINHOLE 64 48 50 50 32 24\n{name} PINHOLE 64 48 50 50 32 24\n")
    with pytest.raises(InputError, match=re.escape(fault)) as e:
        read_queries(tmp_path / "q.txt")
    assert "line 2" in str(e.value) and str(tmp_path / "q.txt") in str(e.value)
    (tmp_path / "p.txt").write_text(f"{name} 1 0 0 0 0 0 0\n")
    with pytest.raises(InputError, match=re.escape(fault)):
        read_poses(tmp_path / "p.txt")
    r = runner.invoke(app, ["localize", "--scene", str(tmp_path / "s.ply"), "--queries", str(tmp_path / "q.txt"),
                            "--images", str(tmp_path), "--model", str(tmp_path / "m.safetensors"), "-o",
                            str(tmp_path / "out")])
    _one_line_exit_2(r, str(tmp_path / "q.txt"), fault)


# --- artifacts: schema versions, scene_id mismatches, incomplete query groups -----------------------------

def _matches(path, scene_id="s1", drop=None):
    from stages.artifacts import query_group, write_h5

    def fill(f):
        g = query_group(f, "q.png")
        for k, v in {"keypoints": np.zeros((5, 2), np.float32), "points3D": np.zeros((5, 3), np.float32),
                     "scores": np.ones(5, np.float32)}.items():
            if k != drop:
                g.create_dataset(k, data=v)
        g.attrs["camera"] = "PINHOLE 64 48 50 50 32 24"

    return write_h5(path, "matches", config={}, inputs={}, scene_id=scene_id, fill=fill, model_id="m")


@pytest.mark.parametrize("version,hint", [(0, "older gsvisloc; rerun the stage"), (2, "newer gsvisloc; upgrade")])
def test_other_schema_versions_refused_with_a_hint(tmp_path, version, hint):
    p = _matches(tmp_path / "m.h5")
    with h5py.File(p, "a") as f:
        f.attrs["schema_version"] = version
    _one_line_exit_2(runner.invoke(app, ["pnp", str(p), "-o", str(tmp_path / "p.h5")]), str(p),
                     f"schema_version {version} is not supported", hint)
    assert not (tmp_path / "p.h5").exists()


def test_incomplete_query_group_is_bad_input_not_a_crash(tmp_path):
    p = _matches(tmp_path / "m.h5", drop="points3D")
    _one_line_exit_2(runner.invoke(app, ["pnp", str(p), "-o", str(tmp_path / "p.h5")]), str(p),
                     "query 'q.png' lacks datasets points3D")
    from stages.artifacts import write_h5

    bad = write_h5(tmp_path / "bad_poses.h5", "poses", config={}, inputs={}, scene_id="s",
                   fill=lambda f: f.create_group("q.png").attrs.__setitem__("query_name", "q.png"))
    (tmp_path / "gt.txt").write_text("q.png 1 0 0 0 0 0 0\n")
    _one_line_exit_2(runner.invoke(app, ["evaluate", str(bad), "--gt", str(tmp_path / "gt.txt")]),
                     "lacks datasets success")


def test_scene_id_mismatch_refused_everywhere(tmp_path):
    """Poses of one scene refined against another, with or without --queries; resuming a file of another
    scene; merging shards of two scenes."""
    from stages.artifacts import BatchWriter

    scene = write_ply(tmp_path / "scene.ply", _opaque(50))
    poses_a = tmp_path / "poses.h5"
    r = runner.invoke(app, ["pnp", str(_matches(tmp_path / "m.h5", scene_id="other-scene")), "-o", str(poses_a)])
    assert r.exit_code == 0, r.output
    (tmp_path / "q.txt").write_text("q.png PINHOLE 64 48 50 50 32 24\n")
    for extra in ([], ["--queries", str(tmp_path / "q.txt")]):
        r = runner.invoke(app, ["refine", str(poses_a), "--scene", str(scene), "--images", str(tmp_path),
                                "-o", str(tmp_path / "r.h5")] + extra)
        _one_line_exit_2(r, str(poses_a), "does not match the scene in use")
    with pytest.raises(InputError, match="cannot resume: scene_id .* does not match"):
        BatchWriter(tmp_path / "m.h5", "matches", config={}, inputs={}, scene_id="third-scene", model_id="m")
    _matches(tmp_path / "m2.h5", scene_id="s2")
    with h5py.File(tmp_path / "m2.h5", "a") as f:
        f.move("q.png", "q2.png")
        f["q2.png"].attrs["query_name"] = "q2.png"
    r = runner.invoke(app, ["merge", str(tmp_path / "m.h5"), str(tmp_path / "m2.h5"), "-o", str(tmp_path / "mm.h5")])
    _one_line_exit_2(r, str(tmp_path / "m2.h5"), "does not match")


# --- checkpoints: not safetensors, shapes that disagree, pickles never loaded ------------------------------

@pytest.fixture(scope="module")
def scene_h5(tmp_path_factory):
    d = tmp_path_factory.mktemp("scene_h5")
    return prep_gs.run(prep_gs.PrepConfig(), write_ply(d / "s.ply", _opaque(100)), d / "s.h5")


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    import torch
    import warnings

    from stages.nets.config import preset
    from stages.nets.model import GSVisLoc
    from stages.nets.weights import save_model

    cfg = preset("cpu").with_(num_gaussians=2000, num_points=200, image_width=64, image_height=48,
                              coarse_dim=32, fine_dim=16)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.manual_seed(0)
        return save_model(GSVisLoc(cfg), tmp_path_factory.mktemp("ckpt") / "m.safetensors")


class _Payload:
    """What a crafted checkpoint does when unpickled: create a file (any code could run instead)."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return (Path.touch, (Path(self.marker),))


@pytest.mark.parametrize("kind", ["pickle", "torch_save"])
def test_crafted_pickle_checkpoint_is_refused_unread(tmp_path, checkpoint, scene_h5, kind):
    import shutil

    import torch

    from stages.nets.weights import load_model

    marker = tmp_path / "PWNED"
    evil = tmp_path / "evil.safetensors"
    shutil.copy(checkpoint.with_suffix(".json"), evil.with_suffix(".json"))  # a valid config beside it
    if kind == "pickle":
        evil.write_bytes(pickle.dumps({"w": _Payload(marker)}))
    else:
        torch.save({"w": _Payload(marker)}, evil)
    with pytest.raises(InputError, match="never unpickles") as e:
        load_model(evil)
    assert str(evil) in str(e.value) and not marker.exists()
    r = runner.invoke(app, ["encode-scene", str(scene_h5), "--model", str(evil), "-o", str(tmp_path / "f.h5")])
    _one_line_exit_2(r, str(evil), "never unpickles")
    assert not marker.exists()
    if kind == "pickle":
        pickle.loads(evil.read_bytes())  # the file really was armed: unpickling it runs the payload
        assert marker.exists()


def test_backbone_weights_must_be_safetensors(tmp_path):
    import torch

    from stages.nets.image import create_backbone

    torch.save({"x": torch.zeros(1)}, tmp_path / "b.pth")
    with pytest.raises(InputError, match="never unpickles"):
        create_backbone("convformer_s18", tmp_path / "b.pth")
    (tmp_path / "b.bin").write_bytes(b"\x08\x00\x00\x00\x00\x00\x00\x00{}      ")
    with pytest.raises(InputError, match="must be a .safetensors file"):
        create_backbone("convformer_s18", tmp_path / "b.bin")


def test_checkpoint_faults_through_the_cli(tmp_path, checkpoint, scene_h5):
    import shutil

    base = ["encode-scene", str(scene_h5), "-o", str(tmp_path / "f.h5")]
    junk = tmp_path / "junk.safetensors"
    junk.write_bytes(b"\x00" * 64)
    shutil.copy(checkpoint.with_suffix(".json"), junk.with_suffix(".json"))
    _one_line_exit_2(runner.invoke(app, base + ["--model", str(junk)]), str(junk), "not a safetensors file")
    wrong = tmp_path / "wrong.safetensors"
    shutil.copy(checkpoint, wrong)
    meta = json.loads(checkpoint.with_suffix(".json").read_text())
    meta["model"]["coarse_dim"] = 64
    wrong.with_suffix(".json").write_text(json.dumps(meta))
    _one_line_exit_2(runner.invoke(app, base + ["--model", str(wrong)]), str(wrong), "weights do not fit the config",
                     "of the wrong shape")


def test_no_unsafe_deserialisation_in_the_code():
    """Weights only through safetensors: no pickle, no torch.load without weights_only=True, no eval/exec."""
    bad = []
    patterns = [r"\bimport pickle\b|\bpickle\.load", r"\btorch\.load\((?![^)]*weights_only\s*=\s*True)",
                r"(?<![\w.])eval\(", r"(?<![\w.])exec\(", r"allow_pickle\s*=\s*True", r"\byaml\.load\(",
                r"\bmarshal\.loads?\(", r"\bdill\b|\bjoblib\.load"]
    for folder in ("stages", "gsvisloc_cli", "scripts"):
        for path in sorted((ROOT / folder).rglob("*.py")):
            for num, line in enumerate(path.read_text().splitlines(), 1):
                code = line.split("#", 1)[0]
                for pat in patterns:
                    if re.search(pat, code) and "PICKLE_HINT" not in code and "torch.load(f, weights_only=True)" \
                            not in code:
                        bad.append(f"{path.relative_to(ROOT)}:{num}: {line.strip()}")
    assert not bad, "\n".join(bad)


# --- the error contract itself ------------------------------------------------------------------------------

def test_internal_error_exit_1_traceback_only_with_debug(tmp_path, monkeypatch):
    from stages import prep_gs as stage

    p = write_ply(tmp_path / "g.ply", _opaque(50))
    monkeypatch.setattr(stage, "_fill", lambda *a: (_ for _ in ()).throw(ZeroDivisionError("boom")))
    r = runner.invoke(app, ["prep-gs", str(p), "-o", str(tmp_path / "s.h5")])
    assert r.exit_code == 1
    assert r.stderr.strip().splitlines() == [
        "gsvisloc prep-gs: error: internal error: ZeroDivisionError: boom (rerun with --debug for the traceback)"]
    r = runner.invoke(app, ["prep-gs", str(p), "-o", str(tmp_path / "s.h5"), "--debug"])
    assert r.exit_code == 1 and isinstance(r.exception, ZeroDivisionError)  # the traceback is shown
    assert not (tmp_path / "s.h5").exists()


def test_warnings_are_single_lines(tmp_path):
    import warnings

    from gsvisloc_cli.app import guarded

    @guarded("x")
    def cmd(quiet=False):
        warnings.warn("something to know\nsecond line")

    import contextlib
    import io

    buf = io.StringIO()
    with contextlib.redirect_stderr(buf):
        cmd()
    assert buf.getvalue() == "warning: something to know\n"
    buf = io.StringIO()
    with contextlib.redirect_stderr(buf):
        cmd(quiet=True)
    assert buf.getvalue() == ""


@pytest.mark.parametrize("inner,code", [(KeyboardInterrupt, 130), ("terminated", 143), (ZeroDivisionError, 1)])
def test_a_signal_inside_compiled_code_still_stops_cleanly(inner, code):
    # Ctrl-C inside a numba kernel surfaces as a SystemError whose cause is the KeyboardInterrupt (seen in CI)
    import contextlib
    import io

    import typer

    from gsvisloc_cli.app import Terminated, guarded

    @guarded("x")
    def cmd():
        try:
            raise Terminated() if inner == "terminated" else inner()
        except BaseException as e:
            raise SystemError("CPUDispatcher(<function bin_tiles>) returned a result with an exception set") from e

    buf = io.StringIO()
    with contextlib.redirect_stderr(buf), pytest.raises(typer.Exit) as ex:
        cmd()
    assert ex.value.exit_code == code
    assert ("finished queries are kept" in buf.getvalue()) == (code != 1)


def test_batch_writer_keeps_pending_queries_on_ctrl_c(tmp_path):
    from stages.artifacts import BatchWriter, open_h5, query_names

    with pytest.raises(KeyboardInterrupt):
        with BatchWriter(tmp_path / "m.h5", "matches", config={}, inputs={}, scene_id="s", flush_every=100) as w:
            for i in range(3):
                w.add(f"q{i}.png", {"keypoints": np.zeros((1, 2), np.float32)})
            raise KeyboardInterrupt
    with open_h5(tmp_path / "m.h5", "matches") as f:
        assert query_names(f) == ["q0.png", "q1.png", "q2.png"]
    assert not (tmp_path / ".m.h5.lock").exists()


def test_scene_ids_before_blake3_still_read_and_compare_by_their_own_algorithm(tmp_path):
    """An artifact whose scene_id is a bare sha256 (gsvisloc before BLAKE3) is checked against the scene by
    sha256 and its chain keeps that id; a BLAKE3 id is checked by BLAKE3; ids of different algorithms that
    meet are refused with a message that says so, not as 'different scenes'."""
    import hashlib

    import blake3

    from stages.artifacts import open_h5, scene_digest

    scene = write_ply(tmp_path / "scene.ply", _opaque(50))
    data = scene.read_bytes()
    old_id, new_id = hashlib.sha256(data).hexdigest(), "blake3:" + blake3.blake3(data).hexdigest()
    assert scene_digest(scene) == new_id and scene_digest(scene, "sha256") == old_id
    (tmp_path / "q.txt").write_text("q.png PINHOLE 64 48 50 50 32 24\n")
    for sid in (old_id, new_id):
        poses = tmp_path / f"poses_{sid[:6]}.h5"
        r = runner.invoke(app, ["pnp", str(_matches(tmp_path / f"m_{sid[:6]}.h5", scene_id=sid)), "-o", str(poses)])
        assert r.exit_code == 0, r.output
        out = tmp_path / f"r_{sid[:6]}.h5"
        r = runner.invoke(app, ["refine", str(poses), "--scene", str(scene), "--images", str(tmp_path), "-o", str(out)])
        assert r.exit_code == 0, r.output
        with h5py.File(out) as f:
            assert f.attrs["scene_id"] == sid
            assert f.attrs["scene_id_algorithm"] == ("sha256" if sid == old_id else "blake3")
    with pytest.raises(InputError, match="sha256 digest and the scene in use has a blake3 one"):
        open_h5(tmp_path / f"poses_{old_id[:6]}.h5", "poses", scene_id=new_id)
