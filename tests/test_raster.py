"""The rasterizer (stages.raster) against analytic values, a plain reference, real data, and the CLI."""
from __future__ import annotations

import json
import math

import cv2
import numpy as np
import pytest
from typer.testing import CliRunner

from stages.gaussians import SH_C0, Gaussians, write_ply
from stages.gaussians.random import random_gaussians
from stages.geometry import parse_camera, rigid_from_wxyz_t, rotmat_from_wxyz
from stages.raster import render
from stages.raster.reference import real_sh_basis, render_reference

from conftest import GUITAR, need

CAM = "PINHOLE 96 72 80 80 48 36"


def gaussians(means, scales, opacities, colors=None, quats=None, sh=None) -> Gaussians:
    """Gaussians from plain values; ``colors`` (N, 3) are the rendered colours of a DC-only SH."""
    means = np.atleast_2d(np.asarray(means, np.float32))
    n = len(means)
    if sh is None:
        colors = np.ones((n, 3)) if colors is None else np.atleast_2d(colors)
        sh = ((np.asarray(colors, np.float32) - 0.5) / SH_C0)[:, None, :]
    quats = np.tile([1.0, 0, 0, 0], (n, 1)) if quats is None else np.atleast_2d(quats)
    return Gaussians(means_N3=means, quats_N4=np.asarray(quats, np.float32),
                     scales_N3=np.broadcast_to(np.asarray(scales, np.float32), (n, 3)).copy(),
                     opacities_N=np.broadcast_to(np.asarray(opacities, np.float32), (n,)).copy(),
                     sh_NK3=np.asarray(sh, np.float32))


def look_at(eye, target, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """cam_from_world (3, 4) of a camera at ``eye`` whose +z looks at ``target``."""
    eye, target = np.asarray(eye, float), np.asarray(target, float)
    z = (target - eye) / np.linalg.norm(target - eye)
    x = np.cross(z, up)
    x /= np.linalg.norm(x)
    R = np.stack([x, np.cross(z, x), z])
    return np.hstack([R, (-R @ eye)[:, None]])


def world_point_at_pixel(cam_from_world, K, u, v, z) -> np.ndarray:
    """The world point seen at continuous pixel (u, v) at camera depth z."""
    R, t = cam_from_world[:, :3], cam_from_world[:, 3]
    x_cam = np.array([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z])
    return R.T @ (x_cam - t)


def test_one_gaussian_peak_and_footprint():
    cam = parse_camera(CAM)
    K = np.asarray(cam.calibration_matrix())
    pose = np.hstack([np.eye(3), np.zeros((3, 1))])
    z, u0, v0 = 4.0, 30.5, 40.5  # mean exactly at the centre of pixel (30, 40), off the optical axis
    mean = world_point_at_pixel(pose, K, u0, v0, z)
    q = np.array([0.9, 0.2, -0.3, 0.25]) / np.linalg.norm([0.9, 0.2, -0.3, 0.25])
    s = np.array([0.3, 0.12, 0.05])
    g = gaussians(mean, s, 0.8, colors=[[1.0, 0.5, 0.25]], quats=q)
    out = render(g, cam, pose)
    # peak at the pixel holding the projected mean, value o * colour there
    assert np.unravel_index(np.argmax(out.alpha_HW), out.alpha_HW.shape) == (40, 30)
    np.testing.assert_allclose(out.alpha_HW[40, 30], 0.8, atol=1e-6)
    np.testing.assert_allclose(out.rgb_HW3[40, 30], [0.8, 0.4, 0.2], atol=1e-6)
    np.testing.assert_allclose(out.depth_HW[40, 30], z, rtol=1e-6)
    # footprint: EWA covariance J R_cw Sigma R_cw^T J^T + 0.3 I, J of the perspective map at the mean
    Rg = rotmat_from_wxyz(q)
    sigma3 = Rg @ np.diag(s**2) @ Rg.T
    x, y = mean[0], mean[1]
    J = np.array([[K[0, 0] / z, 0, -K[0, 0] * x / z**2], [0, K[1, 1] / z, -K[1, 1] * y / z**2]])
    sigma2 = J @ sigma3 @ J.T + 0.3 * np.eye(2)
    # fit log(alpha / o) = -0.5 d^T A d over the covered pixels: recovers A = sigma2^-1 and the centre
    jj, ii = np.nonzero(out.alpha_HW > 0)
    du, dv = ii + 0.5 - u0, jj + 0.5 - v0
    rhs = np.log(out.alpha_HW[jj, ii] / 0.8)
    design = np.stack([-0.5 * du**2, -du * dv, -0.5 * dv**2, du, dv], axis=1)
    (a, b, c, lu, lv), *_ = np.linalg.lstsq(design, rhs, rcond=None)
    np.testing.assert_allclose(np.linalg.inv([[a, b], [b, c]]), sigma2, rtol=1e-3, atol=1e-3)
    np.testing.assert_allclose([lu, lv], 0.0, atol=1e-3)
    # the cut-off: covered exactly where o exp(power) >= 1/255 (within the tiles)
    d = np.stack([du, dv], 1)
    alpha_model = 0.8 * np.exp(-0.5 * np.einsum("pi,ij,pj->p", d, np.linalg.inv(sigma2), d))
    assert alpha_model.min() >= 1 / 255 - 1e-6
    assert len(jj) > 200


@pytest.mark.parametrize("degree", [0, 1, 2, 3])
def test_sh_colour_each_degree(degree, rng):
    cam = parse_camera(CAM)
    K = np.asarray(cam.calibration_matrix())
    pose = look_at([2.0, -3.0, 1.5], [0.2, 0.1, -0.3], up=(0.3, 0.1, 1.0))
    k = (degree + 1) ** 2
    sh = np.zeros((1, k, 3), np.float32)
    sh[0, 0] = rng.uniform(-0.5, 0.5, 3)
    sh[0, 1:] = rng.uniform(-0.6, 0.6, (k - 1, 3))
    mean = world_point_at_pixel(pose, K, 20.5, 50.5, 3.0)
    out = render(gaussians(mean, 0.05, 1.0, sh=sh), cam, pose, background=(0.1, 0.2, 0.3))
    campos = -pose[:, :3].T @ pose[:, 3]
    d = (mean - campos) / np.linalg.norm(mean - campos)
    colour = np.maximum(real_sh_basis(d[None], degree)[0] @ sh[0].astype(np.float64) + 0.5, 0.0)  # scipy's Y_lm
    want = 0.99 * colour + 0.01 * np.array([0.1, 0.2, 0.3])
    np.testing.assert_allclose(out.rgb_HW3[50, 20], want, atol=2e-6)
    if degree:
        assert np.abs(colour - (SH_C0 * sh[0, 0] + 0.5)).max() > 1e-2  # the higher degrees did matter


def test_depth_order_and_stop_rule():
    cam = parse_camera(CAM)
    pose = np.hstack([np.eye(3), np.zeros((3, 1))])
    # listed far to near: the renderer must sort. Layers 1-3 (z = 2, 3, 4) each take 0.95 of what is left;
    # layer 4 would bring T below 1e-4, so the pixel stops there: neither it nor layer 5 (faint, bright) counts
    means = [[z / 160, z / 160, z] for z in (6.0, 5.0, 4.0, 3.0, 2.0)]  # on the ray through pixel (48, 36)
    colors = [[0, 0, 1000.0], [0, 1000.0, 0], [0, 0, 1], [0, 1, 0], [1, 0, 0]]
    opac = [0.02, 0.95, 0.95, 0.95, 0.95]
    out = render(gaussians(means, 0.3, opac, colors), cam, pose, background=(0.5, 0.5, 0.5))
    w = 0.95 * np.array([1.0, 0.05, 0.0025])  # weights of the layers at z = 2, 3, 4
    T = 0.05**3
    centre = out.rgb_HW3[36, 48]
    np.testing.assert_allclose(centre, [w[0] + 0.5 * T, w[1] + 0.5 * T, w[2] + 0.5 * T], rtol=1e-4)
    np.testing.assert_allclose(out.alpha_HW[36, 48], 1 - T, rtol=1e-5)
    np.testing.assert_allclose(out.depth_acc_HW[36, 48], w @ [2.0, 3.0, 4.0], rtol=1e-5)
    np.testing.assert_allclose(out.depth_HW[36, 48], (w @ [2.0, 3.0, 4.0]) / w.sum(), rtol=1e-5)
    # a near opaque Gaussian hides a far one of another colour
    out = render(gaussians([[0.05, 0.05, 8.0], [2 / 160, 2 / 160, 2.0]], 0.4, [1.0, 0.9], [[0, 1, 0], [1, 0, 0]]),
                 cam, pose)
    np.testing.assert_allclose(out.rgb_HW3[36, 48], [0.9, 0.1 * 0.99, 0.0], atol=1e-6)


def test_background_and_empty_views():
    cam = parse_camera(CAM)
    pose = np.hstack([np.eye(3), np.zeros((3, 1))])
    bg = (0.2, 0.4, 0.6)
    # nothing at all; Gaussians behind the camera and in front of the near plane (z = 0.005)
    for g in (gaussians(np.zeros((0, 3)), 0.1, np.zeros(0)), gaussians([[0, 0, -2.0], [0, 0, 0.005]], 0.1, 1.0)):
        out = render(g, cam, pose, background=bg)
        np.testing.assert_array_equal(out.rgb_HW3, np.broadcast_to(np.float32(bg), (72, 96, 3)))
        assert not out.alpha_HW.any() and not out.depth_HW.any()
    out = render(gaussians([[3 / 160, 3 / 160, 3.0]], 0.2, 0.5, [[1.0, 0.0, 0.0]]), cam, pose, background=bg)
    np.testing.assert_allclose(out.rgb_HW3[36, 48], [0.5 + 0.1, 0.2, 0.3], atol=1e-6)
    np.testing.assert_allclose(out.rgb_HW3[0, 0], bg, atol=1e-6)  # 13 sigma away
    # footprints far larger than the image (float32 conics underflow) cover every pixel evenly
    for scale in (1e3, 1e12, 1e30):
        out = render(gaussians([[0, 0, 5.0]], scale, 0.5, [[0.0, 1.0, 0.0]]), cam, pose, background=bg)
        np.testing.assert_allclose(out.rgb_HW3, np.broadcast_to([0.1, 0.7, 0.3], (72, 96, 3)), atol=1e-5)


def random_scene(seed: int, n: int) -> Gaussians:
    g = random_gaussians(n, sh_degree=3, seed=seed, extent=2.0)
    g.scales_N3 *= np.float32(4.0)  # a few pixels to tens of pixels at this camera
    return g


@pytest.mark.parametrize("seed, camera, eye", [
    (0, "PINHOLE 75 53 70 66 40.3 24.8", (0.3, -3.2, 0.6)),          # odd size, off-centre principal point
    (1, "SIMPLE_PINHOLE 64 48 50 32 24", (1.4, 0.5, 0.1)),            # camera inside the cloud: near-plane cuts
    (2, "PINHOLE 48 80 90 90 20 40", (-2.5, 2.0, -1.0)),
])
def test_fast_path_matches_reference(seed, camera, eye):
    g = random_scene(seed, 500)
    cam = parse_camera(camera)
    pose = look_at(eye, (0.0, 0.0, 0.0), up=(0.2, 0.3, 1.0))
    bg = (0.1, 0.6, 0.3)
    out = render(g, cam, pose, background=bg, backend="cpu")
    K = np.asarray(cam.calibration_matrix())
    rgb, alpha, depth_acc = render_reference(g, K, pose[:, :3], pose[:, 3], cam.width, cam.height, bg)
    assert 0.3 < (alpha > 0.5).mean()  # the comparison sees covered pixels
    for fast, ref in ((out.rgb_HW3, rgb), (out.alpha_HW, alpha), (out.depth_acc_HW, depth_acc)):
        err = np.abs(fast - ref)
        assert err.mean() < 1e-4 and np.quantile(err, 0.999) < 2e-3 and err.max() < 0.05, (err.mean(), err.max())


def test_pose_forms_and_distorted_camera():
    g = random_scene(3, 200)
    cam = parse_camera("PINHOLE 64 48 60 60 32 24")
    pose = look_at((0.4, -3.0, 0.5), (0, 0, 0))
    import pycolmap

    rigid = pycolmap.Rigid3d(pycolmap.Rotation3d(pose[:, :3]), pose[:, 3])
    m44 = np.vstack([pose, [0, 0, 0, 1]])
    a, b, c = (render(g, cam, p).rgb_HW3 for p in (pose, rigid, m44))
    np.testing.assert_allclose(a, b, atol=1e-5)
    np.testing.assert_array_equal(a, c)
    radial = render(g, parse_camera("SIMPLE_RADIAL 64 48 60 32 24 0.1"), pose)
    np.testing.assert_array_equal(radial.rgb_HW3, a)
    assert any("distortion" in n for n in radial.notes)


@pytest.mark.realdata
def test_guitar_render():
    from stages.gaussians import load_gaussians

    g = load_gaussians(need(GUITAR))
    centre = (g.means_N3.min(0) + g.means_N3.max(0)) / 2
    half = (g.means_N3.max(0) - g.means_N3.min(0)) / 2
    eye = centre + np.array([6.0, 0, 0])  # outside the bounding box, facing the guitar's front
    assert eye[0] > g.means_N3[:, 0].max()
    cam = parse_camera("PINHOLE 320 240 250 250 160 120")
    out = render(g, cam, look_at(eye, centre), background=(1.0, 1.0, 1.0))
    covered = out.alpha_HW > 0.5
    assert 0.02 < covered.mean() < 0.3
    assert out.alpha_HW[:5].max() < 0.05 and out.alpha_HW[-5:].max() < 0.05  # the object does not fill the frame
    rgb = out.rgb_HW3[covered]
    r, gr, b = rgb.mean(0)
    assert r > gr > b and 0.15 < r < 0.8  # wood and sunburst: red over green over blue
    z = out.depth_HW[covered]
    assert np.all((z > 6.0 - half[0] - 0.2) & (z < 6.0 + half[0] + 0.2))
    assert np.allclose(out.rgb_HW3[~(out.alpha_HW > 0)], 1.0)  # white background where nothing is


def test_gsplat_parity():
    torch = pytest.importorskip("torch")
    if not torch.cuda.is_available():
        pytest.skip("no CUDA")
    pytest.importorskip("gsplat")
    g = random_scene(4, 3000)
    g.opacities_N = np.minimum(g.opacities_N, np.float32(0.98))  # below both alpha caps (0.99 here, 0.999 gsplat)
    cam = parse_camera("PINHOLE 160 120 140 140 80 60")
    pose = look_at((0.3, -3.2, 0.6), (0, 0, 0))
    a = render(g, cam, pose, background=(0.2, 0.2, 0.2), backend="cpu")
    b = render(g, cam, pose, background=(0.2, 0.2, 0.2), backend="gsplat")
    assert np.abs(a.rgb_HW3 - b.rgb_HW3).mean() < 2e-3
    assert np.abs(a.alpha_HW - b.alpha_HW).mean() < 2e-3
    covered = (a.alpha_HW > 0.5) & (b.alpha_HW > 0.5)
    assert np.abs(a.depth_HW - b.depth_HW)[covered].mean() < 1e-2


# --- the command line ---------------------------------------------------------------------------------------

def _cli(args):
    from gsvisloc_cli.app import app

    return CliRunner().invoke(app, args)


@pytest.fixture
def scene_ply(tmp_path):
    g = random_scene(5, 300)
    g.sh_NK3[:, 0] = [(1.0 - 0.5) / SH_C0, -0.5 / SH_C0, -0.5 / SH_C0]  # every Gaussian pure red
    g.sh_NK3[:, 1:] = 0.0
    path = tmp_path / "scene.ply"
    write_ply(path, g)
    return path


POSE = "0.7071067811865476 -0.7071067811865476 0 0 0 0 3.5"  # at y = 3.5, looking along world -y


def test_cli_single_view(scene_ply, tmp_path):
    from stages.gaussians import load_gaussians

    res = _cli(["render", "--scene", str(scene_ply), "--camera", CAM, "--pose", POSE, "-o", str(tmp_path / "v.png"),
                "--depth", str(tmp_path / "v.npy"), "--background", "0,0,1", "-q"])
    assert res.exit_code == 0, res.output
    bgr = cv2.imread(str(tmp_path / "v.png"), cv2.IMREAD_UNCHANGED)
    assert bgr.shape == (72, 96, 3) and bgr.dtype == np.uint8
    vals = np.array(POSE.split(), float)
    want = render(load_gaussians(scene_ply), parse_camera(CAM), rigid_from_wxyz_t(vals[:4], vals[4:]),
                  background=(0, 0, 1))
    want8 = np.round(np.clip(want.rgb_HW3, 0, 1) * 255).astype(np.uint8)
    np.testing.assert_array_equal(bgr[..., ::-1], want8)  # RGB on disk, not BGR
    assert bgr[..., 2].max() == 255 and bgr[..., 1].max() == 0  # red splats on a blue background
    np.testing.assert_array_equal(np.load(tmp_path / "v.npy"), want.depth_HW)
    again = _cli(["render", "--scene", str(scene_ply), "--camera", CAM, "--pose", POSE, "-o", str(tmp_path / "v.png")])
    assert again.exit_code == 2 and "--overwrite" in again.stderr  # an existing view is not replaced silently


def test_cli_batch_views(scene_ply, tmp_path):
    poses = tmp_path / "poses.txt"
    poses.write_text(f"seq-01/frame-000000.color.png {POSE}\nb.jpg {POSE.replace(' 3.5', ' 4.5')}\n")
    queries = tmp_path / "queries.txt"
    queries.write_text(f"seq-01/frame-000000.color.png {CAM}\nb.jpg SIMPLE_PINHOLE 40 30 40 20 15\nunused.png {CAM}\n")
    args = ["render", "--scene", str(scene_ply), "--poses", str(poses), "--queries", str(queries),
            "--out-dir", str(tmp_path / "out"), "--depth-dir", str(tmp_path / "depth"), "-q", "--json"]
    res = _cli(args)
    assert res.exit_code == 0, res.output
    a = cv2.imread(str(tmp_path / "out/seq-01/frame-000000.color.png"))
    b = cv2.imread(str(tmp_path / "out/b.png"))
    assert a.shape == (72, 96, 3) and b.shape == (30, 40, 3) and a.max() > 0
    assert np.load(tmp_path / "depth/seq-01/frame-000000.color.npy").shape == (72, 96)
    assert np.load(tmp_path / "depth/b.npy").max() > 3.0
    res = _cli(args)  # everything is there: skipped
    assert res.exit_code == 0 and json.loads(res.stdout)["num_skipped"] == 2
    res = _cli([*args, "--overwrite", "--shard", "2/2"])  # sorted names: b.jpg, seq-01/...; shard 2 is the second
    assert res.exit_code == 0 and list(json.loads(res.stdout)["views"]) == ["seq-01/frame-000000.color.png"]


@pytest.mark.parametrize("extra, needle", [
    (["--pose", "1 0 0 0 0 0", "-o", "x.png", "--camera", CAM], "--pose"),
    (["--pose", POSE, "-o", "x.png", "--camera", "PINHOLE 64 48 60"], "PINHOLE"),
    (["--pose", POSE, "-o", "x.png", "--camera", CAM, "--background", "0,0"], "--background"),
    (["--pose", POSE, "-o", "x.bmp", "--camera", CAM], ".bmp"),
    (["--pose", POSE, "-o", "x.png", "--camera", CAM, "--poses", "p.txt"], "--poses"),
])
def test_cli_bad_input(scene_ply, tmp_path, monkeypatch, extra, needle):
    monkeypatch.chdir(tmp_path)
    res = _cli(["render", "--scene", str(scene_ply), *extra])
    assert res.exit_code == 2
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and needle in lines[0] and "error" in lines[0], res.stderr
    assert not (tmp_path / "x.png").exists()


def test_cli_batch_missing_camera(scene_ply, tmp_path):
    (tmp_path / "poses.txt").write_text(f"a.png {POSE}\n")
    (tmp_path / "queries.txt").write_text(f"b.png {CAM}\n")
    res = _cli(["render", "--scene", str(scene_ply), "--poses", str(tmp_path / "poses.txt"), "--queries",
                str(tmp_path / "queries.txt"), "--out-dir", str(tmp_path / "out")])
    assert res.exit_code == 2 and "'a.png'" in res.stderr and not (tmp_path / "out").exists()


def test_sh_basis_reference_is_the_3dgs_basis():
    """The reference basis (scipy) against the closed forms for l = 1 and one l = 3 term."""
    d = np.array([[0.36, -0.48, 0.8]])
    b = real_sh_basis(d, 3)[0]
    c1 = math.sqrt(3 / (4 * math.pi))
    np.testing.assert_allclose(b[1:4], [-c1 * d[0, 1], c1 * d[0, 2], -c1 * d[0, 0]], atol=1e-12)
    x, y = d[0, 0], d[0, 1]
    np.testing.assert_allclose(b[15], -math.sqrt(35 / (32 * math.pi)) * x * (x * x - 3 * y * y), atol=1e-12)


def test_depth_sort_is_a_stable_argsort(rng):
    from stages.raster.kernels import argsort_positive

    for values in (rng.uniform(0.01, 50.0, 5000), np.repeat(rng.uniform(0.1, 3.0, 40), 25), np.zeros(0)):
        values = values.astype(np.float32)
        np.testing.assert_array_equal(argsort_positive(values), np.argsort(values, kind="stable"))


@pytest.mark.parametrize("seed, camera, eye", [
    (0, "PINHOLE 75 53 70 66 40.3 24.8", (0.3, -3.2, 0.6)),  # odd size: partial tiles at the right and bottom
    (1, "SIMPLE_PINHOLE 64 48 50 32 24", (1.4, 0.5, 0.1)),    # inside the cloud
])
def test_depth_at_some_pixels_is_the_full_renders_there(seed, camera, eye):
    """Issue 50: render_depth_at composites only the pixels asked for (PnP's visibility test reads one depth a
    point) and gives the full render's depth there, at every border, empty pixels (0) and repeated pixels
    included, in any order."""
    from stages.errors import InputError
    from stages.raster import render_depth_at

    g = random_scene(seed, 500)
    cam = parse_camera(camera)
    pose = look_at(eye, (0.0, 0.0, 0.0), up=(0.2, 0.3, 1.0))
    full = render(g, cam, pose, backend="cpu").depth_HW
    w, h = cam.width, cam.height
    rng = np.random.default_rng(seed)
    pix = np.r_[np.c_[rng.integers(0, w, 300), rng.integers(0, h, 300)],
                [[0, 0], [w - 1, 0], [0, h - 1], [w - 1, h - 1], [w - 1, h - 1], [w // 2, h - 1]]]
    got = render_depth_at(g, cam, pose, pix, backend="cpu")
    want = full[pix[:, 1], pix[:, 0]]
    assert (want > 0).mean() > 0.3 and (seed or (want == 0).any())  # covered (and from outside, empty) pixels
    assert np.array_equal(got == 0, want == 0)
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=0)
    assert render_depth_at(g, cam, pose, np.zeros((0, 2), int), backend="cpu").shape == (0,)
    with pytest.raises(InputError, match="outside"):
        render_depth_at(g, cam, pose, [[w, 0]], backend="cpu")
