"""The scene-frame transform (stages/gaussians/transform.py) and training's frame augmentation (issue 14)."""
import warnings

import numpy as np
import pytest

from stages.geometry.poses import wxyz_from_rotmat as quat_from_matrix
from stages.gaussians.transform import (random_similarity, sh_basis, sh_rotation, transform_camera_pose,
                                        transform_gaussians)


def _rot(axis, deg):
    a = np.radians(deg)
    k = np.asarray(axis, float) / np.linalg.norm(axis)
    Kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(a) * Kx + (1 - np.cos(a)) * Kx @ Kx


def test_sh_rotation_moves_view_dependent_colour_with_the_frame():
    R = _rot([0.3, -1.0, 0.5], 73.0)
    rng = np.random.default_rng(1)
    c = rng.normal(size=16)
    d = rng.normal(size=(50, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    M = sh_rotation(R)
    # colour'(R d) == colour(d): the same surface seen from the rotated direction
    np.testing.assert_allclose(sh_basis(d @ R.T) @ (M @ c), sh_basis(d) @ c, atol=1e-9)
    assert abs(M[0, 0] - 1) < 1e-12 and np.abs(M[0, 1:]).max() < 1e-12  # DC untouched
    assert np.abs(M[1:4, 1:4] - np.eye(3)).max() > 0.1  # degree 1 does change


def test_quat_from_matrix_round_trip():
    from stages.gaussians.transform import quat_multiply

    R = _rot([1, 2, 3], 140.0)
    q = quat_from_matrix(R)
    w, x, y, z = q
    back = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])
    np.testing.assert_allclose(back, R, atol=1e-12)
    np.testing.assert_allclose(quat_multiply(q, np.array([[1.0, 0, 0, 0]]))[0], q)


def test_transformed_scene_and_camera_render_the_same_view(tiny_synth):
    """The whole transform at once: scene and camera moved by a similarity render the same colours (SH included)
    and depths times the scale."""
    from stages.data.scenes import load_scene_data
    from stages.gaussians import load_gaussians
    from stages.raster import render

    data = load_scene_data(tiny_synth)
    g = load_gaussians(data.ply)
    assert g.sh_NK3.shape[1] > 1  # view-dependent colour is part of what is checked
    v = data.train[0]
    scale, R, t = 1.7, _rot([0.2, 0.9, -0.4], 61.0), np.array([0.5, -2.0, 3.0])
    a = render(g, v.camera, v.cam_from_world, backend="cpu")
    b = render(transform_gaussians(g, scale, R, t), v.camera, transform_camera_pose(v.cam_from_world, scale, R, t),
               backend="cpu")
    np.testing.assert_allclose(b.rgb_HW3, a.rgb_HW3, atol=2e-3)
    np.testing.assert_allclose(b.depth_HW, scale * a.depth_HW, rtol=1e-3, atol=1e-4)
    # without rotating the SH the colours differ: the check above sees view-dependent colour
    gr = transform_gaussians(g, scale, R, t)
    gr.sh_NK3[:, 1:] = g.sh_NK3[:, 1:]
    c = render(gr, v.camera, transform_camera_pose(v.cam_from_world, scale, R, t), backend="cpu")
    assert np.abs(c.rgb_HW3 - a.rgb_HW3).max() > 1e-2


def test_transform_refuses_a_reflection(tiny_synth):
    from stages.data.scenes import load_scene_data
    from stages.gaussians import load_gaussians

    g = load_gaussians(load_scene_data(tiny_synth).ply)
    with pytest.raises(ValueError, match="proper rotation"):
        transform_gaussians(g, 1.0, np.diag([1.0, 1.0, -1.0]), np.zeros(3))


def test_random_similarity_is_a_rotation_and_a_bounded_scale():
    rng = np.random.default_rng(0)
    for _ in range(20):
        s, R, t = random_similarity(rng, 1.0)
        assert 0.5 <= s <= 2.0 and np.allclose(R @ R.T, np.eye(3)) and np.linalg.det(R) == pytest.approx(1.0)


def test_frame_augmentation_moves_scene_cameras_and_depths_together(tiny_synth, tmp_path):
    """Under frame augmentation, points moved into the epoch's frame and seen by the view's moved camera and
    scaled depth give exactly the ground truth of the original frame; the scene input is in the new frame, and
    validation (epoch -1) sees the scene's own frame."""
    from conftest import TINY
    from stages.data.gt import gt_matches
    from stages.gaussians.transform import transform_gaussians
    from stages.train import TrainConfig, Trainer

    def trainer(p, run):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            return Trainer(TrainConfig(epochs=1, frame_aug=p, colour_jitter=0.0), [tiny_synth], tmp_path / run,
                           model_config=TINY)

    plain, aug = trainer(0.0, "a"), trainer(1.0, "b")
    s = aug.train_scenes[0]
    frame = aug._frame(0, 0)
    assert frame is not None and plain._frame(0, 0) is None and aug._frame(0, -1) is None
    P, Pn = s.gaussians.means_N3, transform_gaussians(s.gaussians, *frame).means_N3
    total = 0
    for view in s.data.train:
        cam, depth = aug._view_geometry(s, 0, 0, view)
        ref = gt_matches(P, view.cam_from_world, view.camera, aug.net_wh, np.load(view.depth_path), rel_tol=0.4)
        got = gt_matches(Pn, cam, view.camera, aug.net_wh, depth, rel_tol=0.4)
        total += len(ref.j_ids)
        np.testing.assert_array_equal(got.j_ids, ref.j_ids)
        np.testing.assert_array_equal(got.i_ids, ref.i_ids)
        np.testing.assert_allclose(got.xy, ref.xy, atol=1e-3)
    assert total > 50  # the comparison saw matches
    pa, pb = plain._scene_input(plain.train_scenes[0], 0, 0), aug._scene_input(s, 0, 0)
    assert pa.pyramid.points[0].shape == pb.pyramid.points[0].shape
    assert not np.allclose(pa.pyramid.points[0], pb.pyramid.points[0], atol=1e-2)
    assert aug.train_step(0, 0, update=False)["num_gt"] > 5
    va, vb = plain._scene_input(plain.train_scenes[0], 0, -1), aug._scene_input(s, 0, -1)
    np.testing.assert_array_equal(va.pyramid.points[0], vb.pyramid.points[0])


def test_colour_transform_recolours_every_view_direction_as_the_image_map_does():
    from stages.gaussians.random import random_gaussians
    from stages.gaussians.transform import colour_transform
    from stages.training.data import apply_colour

    g = random_gaussians(40, 3, seed=3)
    gain, bias, sat = 1.15, -0.07, 0.8
    h = colour_transform(g, gain, bias, sat)
    rng = np.random.default_rng(2)
    d = rng.normal(size=(30, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    Y = sh_basis(d)  # (30, 16)
    c = np.einsum("dk,nkc->ndc", Y, g.sh_NK3) + 0.5  # (N, D, 3): each Gaussian's colour in each direction
    c2 = np.einsum("dk,nkc->ndc", Y, h.sh_NK3) + 0.5
    lin = c * gain + bias
    grey = lin.mean(-1, keepdims=True)
    np.testing.assert_allclose(c2, grey + sat * (lin - grey), atol=1e-5)
    inside = (c2 > 0) & (c2 < 1)  # where the image map does not clip, it is the same map
    assert inside.mean() > 0.3
    np.testing.assert_allclose(apply_colour(c, (gain, bias, sat))[inside], c2[inside], atol=1e-5)
    np.testing.assert_array_equal(h.means_N3, g.means_N3)
    assert not np.allclose(h.sh_NK3, g.sh_NK3)


def test_colour_augmentation_recolours_a_scene_and_its_images_together(tiny_synth, tmp_path):
    from conftest import TINY
    from stages.train import TrainConfig, Trainer
    from stages.training.data import apply_colour, load_view, rng_for

    def trainer(p, run):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            return Trainer(TrainConfig(epochs=1, colour_aug=p), [tiny_synth], tmp_path / run, model_config=TINY)

    plain, aug = trainer(0.0, "a"), trainer(1.0, "b")
    colour = aug._colour(0, 0)
    assert colour is not None and plain._colour(0, 0) is None and aug._colour(0, -1) is None
    assert colour == aug._colour(0, 0) and colour != aug._colour(0, 1)  # one per scene and epoch
    gain, bias, sat = colour
    assert 0.8 <= gain <= 1.2 and -0.1 <= bias <= 0.1 and 0.8 <= sat <= 1.2
    pa, pb = plain._scene_input(plain.train_scenes[0], 0, 0), aug._scene_input(aug.train_scenes[0], 0, 0)
    np.testing.assert_array_equal(pa.pyramid.points[0], pb.pyramid.points[0])  # the same Gaussians, recoloured
    ca, cb = pa.features_NF[:, 2:5] / 2 + 0.5, pb.features_NF[:, 2:5] / 2 + 0.5  # DC colours
    lin = ca * gain + bias
    grey = lin.mean(1, keepdims=True)
    np.testing.assert_allclose(cb, grey + sat * (lin - grey), atol=1e-4)
    view = aug.train_scenes[0].data.train[0]
    img0, _ = load_view(plain.cfg, view, aug.net_wh, None)
    img, _ = load_view(aug.cfg, view, aug.net_wh, rng_for(0, 0, 0, 7), colour)
    np.testing.assert_allclose(img, apply_colour(img0, colour), atol=1e-6)
    assert aug.train_step(0, 0, update=False)["num_gt"] > 5
    va = aug._scene_input(aug.train_scenes[0], 0, -1)  # validation: the scene's own colours
    np.testing.assert_array_equal(va.features_NF, plain._scene_input(plain.train_scenes[0], 0, -1).features_NF)
