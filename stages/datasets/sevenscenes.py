"""Microsoft 7-Scenes, as downloaded (https://www.microsoft.com/en-us/research/project/rgb-d-dataset-7-scenes/).

Layout of one scene folder (e.g. ``stairs/``): ``TrainSplit.txt`` and ``TestSplit.txt`` name sequences as
``sequenceN`` (-> ``seq-0N``); ``seq-XX/frame-NNNNNN.color.png`` (640x480 RGB), ``.depth.png`` (uint16 mm,
0 and 65535 invalid, from the uncalibrated depth camera), ``.pose.txt`` (4x4 camera-to-world, metres).
RGB intrinsics: the dataset gives none; the usual values (focal 525, centre (320, 240)) are used, as hloc,
DSAC* and ACE do.

With ``pgt_dir`` the SfM pseudo ground truth of Brachmann et al. (ICCV 2021), used by the GSVisLoc paper and
by ACE, replaces the original poses: ``{scene}_train.txt`` / ``{scene}_test.txt`` with lines
``name qw qx qy qz tx ty tz f`` (world-to-camera, f the focal length in pixels of the 640x480 image). Its
frames are in the SfM model's world, not in the original one, so the two are never mixed.
"""
from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from .views import View
from ..errors import InputError
from .layout import Adapted

FOCAL, CX, CY, WIDTH, HEIGHT = 525.0, 320.0, 240.0, 640, 480
DEPTH_FOCAL = 585.0  # the Kinect depth camera's focal length (depth images are not registered to RGB)


def _split(root: Path, name: str) -> list[str]:
    path = root / name
    if not path.is_file():
        raise InputError(f"no {name}: not a 7-Scenes scene folder (expected TrainSplit.txt, TestSplit.txt, "
                         "seq-XX/)", root)
    seqs = []
    for num, line in enumerate(path.read_text().splitlines(), 1):
        s = line.strip()
        if not s:
            continue
        m = re.fullmatch(r"sequence(\d+)", s)
        if not m:
            raise InputError(f"line {num}: expected 'sequenceN', got {s!r}", path)
        seqs.append(f"seq-{int(m.group(1)):02d}")
    return seqs


def _colour_file(seq_dir: Path, stem: str) -> Path | None:
    for ext in (".png", ".jpg"):  # the original is PNG; some redistributions recompress to JPEG
        p = seq_dir / f"{stem}.color{ext}"
        if p.is_file():
            return p
    return None


def _read_pose(path: Path) -> np.ndarray:
    try:
        c2w = np.loadtxt(path, dtype=np.float64)
    except ValueError as e:
        raise InputError(f"not a 4x4 pose matrix ({e})", path) from None
    if c2w.shape != (4, 4) or not np.all(np.isfinite(c2w)):
        raise InputError("not a finite 4x4 camera-to-world matrix", path)
    # KinectFusion's rotations are orthonormal only to about 1e-4: use the nearest rotation (SVD), keep the centre
    U, _, Vt = np.linalg.svd(c2w[:3, :3])
    R = (U @ Vt).T  # world-to-camera
    if np.linalg.det(R) < 0:
        raise InputError("the rotation part is a reflection", path)
    return np.concatenate([R, (-R @ c2w[:3, 3])[:, None]], 1)


def _frames(root: Path, seqs: list[str]) -> list[tuple[str, Path, Path]]:
    out = []
    for seq in seqs:
        d = root / seq
        if not d.is_dir():
            raise InputError(f"{seq} is listed in the split but its folder is missing", root)
        for pose in sorted(d.glob("frame-*.pose.txt")):
            stem = pose.name[: -len(".pose.txt")]
            colour = _colour_file(d, stem)
            if colour is None:
                raise InputError(f"{stem}: pose without a colour image", d)
            out.append((f"{seq}/{colour.name}", colour, pose))
    return out


def _read_pgt(path: Path) -> dict[str, tuple[np.ndarray, float]]:
    from ..geometry import rigid_from_wxyz_t

    if not path.is_file():
        raise InputError("pseudo ground truth file missing", path)
    out = {}
    for num, line in enumerate(path.read_text().splitlines(), 1):
        w = line.split()
        if not w or w[0].startswith("#"):
            continue
        if len(w) != 9:
            raise InputError(f"line {num}: expected 'name qw qx qy qz tx ty tz f' (9 fields), got {len(w)}", path)
        try:
            v = np.array([float(x) for x in w[1:]])
            out[w[0]] = (np.asarray(rigid_from_wxyz_t(v[:4], v[4:7]).matrix()), float(v[7]))
        except ValueError as e:
            raise InputError(f"line {num}: {e}", path) from None
    return out


def _init_points(frames, every: int, per_frame: int, rng) -> tuple[np.ndarray, np.ndarray]:
    """A coarse coloured cloud for 3DGS initialisation: depth pixels of every ``every``-th training frame,
    back-projected with the depth camera's intrinsics and the frame pose (depth and colour are not
    registered in 7-Scenes, so colours are approximate; 3DGS only needs a starting point)."""
    import cv2

    from ..images import read_rgb

    pts, cols = [], []
    for name, colour, pose in frames[::every]:
        depth_path = colour.with_name(colour.name.split(".color")[0] + ".depth.png")
        depth = cv2.imread(str(depth_path), cv2.IMREAD_UNCHANGED)
        if depth is None:
            continue
        ok = np.flatnonzero(((depth > 0) & (depth < 65535)).ravel())
        if not len(ok):
            continue
        pick = rng.choice(ok, min(per_frame, len(ok)), replace=False)
        v, u = np.divmod(pick, depth.shape[1])
        z = depth.ravel()[pick].astype(np.float64) / 1000.0
        Xc = np.stack([(u + 0.5 - CX) / DEPTH_FOCAL * z, (v + 0.5 - CY) / DEPTH_FOCAL * z, z], 1)
        c2w = np.loadtxt(pose)
        pts.append(Xc @ c2w[:3, :3].T + c2w[:3, 3])
        rgb = read_rgb(colour)
        cols.append(rgb[np.minimum(v, rgb.shape[0] - 1), np.minimum(u, rgb.shape[1] - 1)])
    if not pts:
        return np.zeros((0, 3)), np.zeros((0, 3), np.uint8)
    return np.concatenate(pts), np.concatenate(cols).astype(np.uint8)


def read_7scenes(root: str | Path, pgt_dir: str | Path | None = None, init_points: int = 100_000,
                 seed: int = 0) -> Adapted:
    """Train/test views of one 7-Scenes scene folder; ``init_points`` > 0 back-projects that many depth
    pixels (over the training frames) as the initial point cloud of sparse/0."""
    from ..geometry import make_camera

    root = Path(root)
    scene = root.name
    train_frames = _frames(root, _split(root, "TrainSplit.txt"))
    test_frames = _frames(root, _split(root, "TestSplit.txt"))
    notes = []
    if pgt_dir is None:
        cam = make_camera("PINHOLE", WIDTH, HEIGHT, [FOCAL, FOCAL, CX, CY])
        mk = lambda fr: [View(n, c, cam, _read_pose(p)) for n, c, p in fr]  # noqa: E731
        train, test = mk(train_frames), mk(test_frames)
        notes.append("poses: original 7-Scenes (KinectFusion) camera-to-world, inverted (rotations orthonormalized)")
    else:
        pgt_dir = Path(pgt_dir)
        train, test = [], []
        for split, frames, dst in (("train", train_frames, train), ("test", test_frames, test)):
            pgt = _read_pgt(pgt_dir / f"{scene}_{split}.txt")
            by_stem = {k.rsplit(".", 1)[0]: v for k, v in pgt.items()}  # .color.png listed, .jpg on disk
            for n, c, _ in frames:
                hit = pgt.get(n) or by_stem.get(n.rsplit(".", 1)[0])
                if hit is None:
                    continue  # frames the SfM did not register have no pseudo ground truth
                M, f = hit
                dst.append(View(n, c, make_camera("SIMPLE_PINHOLE", WIDTH, HEIGHT, [f, CX, CY]), M))
        notes.append(f"poses: SfM pseudo ground truth from {pgt_dir}")
    pts = cols = None
    if init_points > 0 and pgt_dir is None:
        every = max(1, len(train_frames) // 200)
        per = max(1, init_points // max(1, len(train_frames[::every])))
        pts, cols = _init_points(train_frames, every, per, np.random.default_rng(seed))
        notes.append(f"sparse/0/points3D: {len(pts)} back-projected depth pixels (rough, for 3DGS initialisation)")
    elif init_points > 0:
        notes.append("no initial points with pseudo ground truth (the depth is in the original frame): use the "
                     "pGT SfM model's points3D for 3DGS initialisation")
    return Adapted("7scenes", scene, train, test, pts, cols, notes)
