"""Virtual training views rendered off the mapping path (stages/training/novel.py)."""
from __future__ import annotations

import json

import numpy as np
import pytest

from conftest import TINY


def _scene(folder):
    from stages.data.scenes import load_scene_data
    from stages.training.data import load_train_scene

    return load_train_scene(load_scene_data(folder), 0.05, keep_full=True)


def test_novel_views_ground_truth_is_the_projection_of_the_rendered_depth(small_room, tmp_path):
    """Each virtual view re-renders to its cached image and depth from its recorded pose and camera; it moved off its
    photo by no more than the settings allow; and its ground-truth matches are scene points whose projection through
    the recorded pose lands in their cell where the rendered depth equals their camera z (5 %)."""
    from stages.data.gt import gt_matches
    from stages.images import read_rgb
    from stages.raster import render
    from stages.raster.views import to_uint8
    from stages.training.config import TrainConfig
    from stages.training.novel import novel_views, scene_depth

    s = _scene(small_room)
    cfg = TrainConfig.for_preset("cpu", novel_ratio=2.0)
    views = novel_views(cfg, s, 0, tmp_path / "novel", lambda v: np.load(v.depth_path))
    assert len(views) == 2 * len(s.data.train) == 4
    m = json.loads((tmp_path / "novel" / "views.json").read_text())
    photos = {v.name: v for v in s.data.train}
    d_scene = scene_depth([np.load(v.depth_path) for v in s.data.train])
    centre = lambda P: -P[:, :3].T @ P[:, 3]  # noqa: E731
    net_wh = (160, 120)
    for v, rec in zip(views, m["views"]):
        D = np.load(v.depth_path)
        assert D.shape == (v.camera.height, v.camera.width) and (D > 0).mean() >= 0.85
        again = render(s.full, v.camera, v.cam_from_world)
        np.testing.assert_allclose(again.depth_HW, D, rtol=1e-5, atol=1e-5)
        np.testing.assert_array_equal(to_uint8(again.rgb_HW3), read_rgb(v.image_path))
        base = photos[rec["base"]]
        moved = np.linalg.norm(centre(v.cam_from_world) - centre(base.cam_from_world))
        assert moved > 1e-3
        if rec["kind"] == "moved":
            assert moved <= cfg.novel_shift * d_scene * np.sqrt(1 + 0.25 + 4) + 1e-9
        gt = gt_matches(s.full.means_N3, v.cam_from_world, v.camera, net_wh, D, 0.05)
        assert len(gt.i_ids) > 100
        K = np.asarray(v.camera.calibration_matrix())
        Xc = s.full.means_N3[gt.j_ids] @ v.cam_from_world[:, :3].T + v.cam_from_world[:, 3]
        uv = (Xc @ K.T)[:, :2] / Xc[:, 2:3]
        xy = uv * [net_wh[0] / v.camera.width, net_wh[1] / v.camera.height]
        np.testing.assert_allclose(gt.xy, xy, atol=1e-3)
        cell = np.floor(gt.xy[:, 1] / 8) * (net_wh[0] // 8) + np.floor(gt.xy[:, 0] / 8)
        np.testing.assert_array_equal(cell.astype(int), gt.i_ids)
        d = D[np.floor(uv[:, 1]).astype(int), np.floor(uv[:, 0]).astype(int)]
        assert np.all(np.abs(d - Xc[:, 2]) <= 0.05 * d + 1e-6)


def test_trainer_mixes_the_virtual_views_into_its_batches_and_a_resume_reuses_them(tiny_synth, tmp_path):
    from stages.train import TrainConfig, Trainer

    cfg = TrainConfig.for_preset("cpu", novel_ratio=0.5, steps=2, batch_size=2, val_views=1)
    tr = Trainer(cfg, [tiny_synth], tmp_path / "run", model_config=TINY)
    names = [v.name for v in tr.train_scenes[0].data.train]
    assert len(names) == 6 and sum(n.startswith("novel_") for n in names) == 2
    assert len(tr.steps) == 6
    rec = tr.train_step(0, 0)
    assert np.isfinite(rec["loss"])
    manifest = next((tmp_path / "run" / "cache" / "novel").glob("*/views.json"))
    stamp = manifest.stat().st_mtime_ns
    tr2 = Trainer(cfg, [tiny_synth], tmp_path / "run", model_config=TINY)
    assert [v.name for v in tr2.train_scenes[0].data.train] == names
    assert manifest.stat().st_mtime_ns == stamp  # read back, not rendered again


@pytest.mark.parametrize("bad", [dict(novel_ratio=-1), dict(novel_zoom=0.5), dict(novel_orbit=120)])
def test_bad_novel_settings_are_input_errors(bad):
    from stages.errors import InputError
    from stages.training.config import TrainConfig

    with pytest.raises(InputError):
        TrainConfig.for_preset("cpu", **bad)
