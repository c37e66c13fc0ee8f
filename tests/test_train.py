"""Training: ground truth, losses, learning, resume."""
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch

from conftest import TINY
from stages.data.gt import gt_matches
from stages.errors import InputError
from stages.nets.losses import coarse_loss, fine_heatmap_loss, fine_loss
from stages.train import TrainConfig, Trainer



def test_gt_matches_hand_built_scene():
    from stages.geometry import parse_camera

    K = parse_camera("PINHOLE 160 120 100 100 80 60")
    pose = np.c_[np.eye(3), np.zeros(3)]
    depth = np.full((120, 160), 2.0, np.float32)  # a wall at z = 2
    pts = np.array([
        [0.0, 0.0, 2.0],     # on the wall: visible, projects to (80, 60)
        [0.0, 0.0, 4.0],     # behind the wall on the same ray: hidden
        [0.5, 0.2, 2.05],    # visible within 5 %
        [5.0, 0.0, 2.0],     # outside the image
        [0.0, 0.0, -2.0],    # behind the camera
    ])
    gt = gt_matches(pts, pose, K, (80, 60), depth)
    assert list(gt.j_ids) == [0, 2] and gt.num_in_view == 3
    # network image at half size: (80, 60) -> (40, 30), coarse cell (5, 3) of a 10-wide grid
    assert np.allclose(gt.xy[0], [40, 30]) and gt.i_ids[0] == 3 * 10 + 5
    u = (100 * 0.5 / 2.05 + 80) / 2
    v = (100 * 0.2 / 2.05 + 60) / 2
    assert np.allclose(gt.xy[1], [u, v], atol=1e-4) and gt.i_ids[1] == int(v // 8) * 10 + int(u // 8)


def test_gt_matches_follow_the_cameras_distortion():
    """Issue 13 bug: ground truth projected with K only put points where the undistorted camera sees them,
    while the photo (and PnP) see them through the distortion (here up to ~18 px at the image corners)."""
    from stages.geometry import parse_camera
    from stages.geometry.cameras import project

    cam = parse_camera("SIMPLE_RADIAL 640 480 500 320 240 0.2")
    pose = np.c_[np.eye(3), np.zeros(3)]
    rng = np.random.default_rng(0)
    pts = np.c_[rng.uniform(-1.6, 1.6, (200, 2)), np.full(200, 2.5)]
    depth = np.full((480, 640), 2.5, np.float32)
    gt = gt_matches(pts, pose, cam, (320, 240), depth)
    uv, _ = project(cam, pose, pts[gt.j_ids])
    np.testing.assert_allclose(gt.xy, uv / 2, atol=1e-3)  # the full model, then the resize
    pinhole = (pts[gt.j_ids, :2] / 2.5 * 500 + [320, 240]) / 2
    assert np.abs(gt.xy - pinhole).max() > 4  # so a K-only projection is measurably wrong here
    # an augmentation's affine map moves the targets with the image
    A = np.array([[0.4, -0.1, 30.0], [0.1, 0.4, -5.0]])
    ga = gt_matches(pts, pose, cam, (320, 240), depth, net_from_img=A)
    uva, _ = project(cam, pose, pts[ga.j_ids])
    np.testing.assert_allclose(ga.xy, uva @ A[:, :2].T + A[:, 2], atol=1e-3)
    assert ((ga.xy >= 0) & (ga.xy < [320, 240])).all()


def test_trainer_filters_gaussians_at_the_models_min_opacity(tiny_synth, tmp_path):
    """Issue 13 bug: train.py kept opacity >= 0.9 whatever the model config said (inference filters at the
    config's min_opacity, so training and inference saw different scenes)."""
    from stages.gaussians import load_gaussians

    g = load_gaussians(tiny_synth / "scene.ply")
    want = {th: int((g.opacities_N >= th).sum()) for th in (0.5, 0.9)}
    assert want[0.5] > want[0.9]  # the check below can fail
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        tr = Trainer(TrainConfig(epochs=1), [tiny_synth], tmp_path / "r", model_config=TINY.with_(min_opacity=0.5))
    assert len(tr.train_scenes[0].gaussians) == want[0.5]


def test_soft_coarse_target_and_dustbin_loss_hand_computed():
    from stages.nets.losses import dustbin_loss, neighbour_targets, soft_coarse_loss

    # a point at (9, 4) in a 3 x 2 grid of 8 px cells: cell (1, 0); neighbours (0, 0) (2, 0) (0, 1) (1, 1) (2, 1)
    xy, i = torch.tensor([[9.0, 4.0]]), torch.tensor([1])
    g, cells, w = neighbour_targets(xy, i, (3, 2), sigma=4.0)
    centres = {c: ((c % 3) * 8 + 4, (c // 3) * 8 + 4) for c in range(6)}
    raw = {c: np.exp(-((centres[c][0] - 9) ** 2 + (centres[c][1] - 4) ** 2) / 32) for c in range(6)}
    tot = sum(raw.values())
    assert sorted(cells.tolist()) == list(range(6)) and g.tolist() == [0] * 6
    for c, wc in zip(cells.tolist(), w.tolist()):
        assert wc == pytest.approx(raw[c] / tot, rel=1e-5)
    assert w[cells.tolist().index(1)] == w.max()  # its own cell weighs most
    logS = torch.log_softmax(torch.randn(1, 6, 4), 1).requires_grad_()
    loss = soft_coarse_loss(logS, torch.tensor([0]), i, torch.tensor([2]), xy, (3, 2), 4.0)
    want = -sum(raw[c] / tot * logS[0, c, 2].item() for c in range(6))
    assert loss.item() == pytest.approx(want, rel=1e-5)
    loss.backward()
    assert logS.grad[0, :, 2].abs().min() > 0 and logS.grad[0, :, 0].abs().max() == 0
    # dustbin: point 2 is seen (cell 1); points 0, 1, 3 and cells 0, 2..5 are negatives
    bp, bc = torch.log(torch.tensor([[0.5, 0.25, 0.1, 0.8]])), torch.log(torch.tensor([[0.9, 0.2, 0.5, 0.5, 0.5, 0.5]]))
    ln = dustbin_loss(bp, bc, torch.tensor([0]), i, torch.tensor([2]))
    want = (-(np.log(0.5) + np.log(0.25) + np.log(0.8)) / 3 - (np.log(0.9) + 4 * np.log(0.5)) / 5) / 2
    assert ln.item() == pytest.approx(want, rel=1e-5)


def test_lr_schedule_warms_up_and_decays_over_steps_or_minutes():
    from stages.train import lr_factor

    cfg = TrainConfig(schedule="cosine", warmup_steps=10, final_lr=0.05)
    assert lr_factor(cfg, 0, 100, 0.0) == pytest.approx(0.1 * 1.0, rel=1e-3)  # warm-up, cosine ~1 at the start
    assert lr_factor(cfg, 50, 100, 0.0) == pytest.approx(0.05 + 0.95 * 0.5)
    assert lr_factor(cfg, 100, 100, 0.0) == pytest.approx(0.05)
    timed = cfg.with_(minutes=10.0)  # the budget is the horizon when it comes first
    assert lr_factor(timed, 20, 1000, 300.0) == pytest.approx(0.05 + 0.95 * 0.5)
    stepped = cfg.with_(steps=40)  # so is a step budget
    assert lr_factor(stepped, 20, 1000, 0.0) == pytest.approx(0.05 + 0.95 * 0.5)
    assert lr_factor(stepped, 40, 1000, 0.0) == pytest.approx(0.05)
    assert lr_factor(TrainConfig(schedule="constant", warmup_steps=0), 7, 10, 1e9) == 1.0


def test_the_recipe_gives_the_learning_rate_unless_one_is_given_fine_tuning_too():
    from stages.training.config import RECIPES

    assert TrainConfig.for_preset("cpu").lr == RECIPES["cpu"]["lr"] == 1e-3
    assert TrainConfig.for_preset("cpu", init_from="ab" * 32).lr == 1e-3
    assert TrainConfig.for_preset("cpu", init_from="ab" * 32, lr=2e-3).lr == 2e-3
    assert TrainConfig.for_preset("paper", init_from="ab" * 32).lr == 1e-4
    # the cpu recipe trains the fine level on neighbour windows that hold the point too (H-FR); the paper's does not
    cpu, paper = TrainConfig.for_preset("cpu"), TrainConfig.for_preset("paper")
    assert (cpu.fine_jitter, cpu.fine_jitter_reach) == (0.3, True)
    assert (paper.fine_jitter, paper.fine_jitter_reach) == (0.0, False)
    assert TrainConfig.for_preset("cpu", fine_jitter=0.0).fine_jitter == 0.0
    # the first KPConv stage: frozen when the cpu recipe fine-tunes, never by the paper's recipe nor in a run from
    # before the setting existed; the resolved value is what a resume compares
    from stages.training.config import trajectory

    assert TrainConfig.for_preset("cpu", init_from="ab" * 32).stage0_frozen()
    assert not TrainConfig.for_preset("cpu").stage0_frozen()
    assert not TrainConfig.for_preset("cpu", init_from="ab" * 32, scene_encoder="linear").stage0_frozen()
    assert not TrainConfig.for_preset("paper", init_from="ab" * 32).stage0_frozen()
    old = TrainConfig.for_preset("cpu", init_from="ab" * 32).to_json()
    del old["freeze_scene_stage0"]
    assert not TrainConfig.from_json(old).stage0_frozen()
    auto = TrainConfig.for_preset("cpu", init_from="ab" * 32)
    assert trajectory(auto) == trajectory(auto.with_(freeze_scene_stage0=True))
    assert trajectory(auto) != trajectory(auto.with_(freeze_scene_stage0=False))
    # the fine loss: the heatmap cross-entropy for the cpu recipe, LoFTR's (the paper's) for the paper preset
    assert TrainConfig.for_preset("cpu").fine_target == "ce" and TrainConfig.for_preset("paper").fine_target == "l2"
    assert TrainConfig.from_json({"lr": 1e-3}).fine_target == "l2"  # a run from before the setting existed
    # the soft coarse target: sigma 2 px for the cpu recipe (EXPERIMENTS.md), the first 4 px otherwise
    assert TrainConfig.for_preset("cpu").soft_sigma == 2.0 and TrainConfig.for_preset("paper").soft_sigma == 4.0
    assert TrainConfig.for_preset("cpu", soft_sigma=4.0).soft_sigma == 4.0


def test_augmentation_moves_image_and_targets_together():
    """A bright dot in the photo lands, after the augmentation's warp, where the affine map sends its pixel."""
    from stages.training.data import augment_affine, warp_image

    cfg = TrainConfig(augment=1.0, aug_zoom=1.3, aug_rotate=10.0)
    rng = np.random.default_rng(5)
    for _ in range(5):
        img = np.zeros((480, 640, 3), np.uint8)
        u, v = rng.integers(200, 440), rng.integers(160, 320)
        img[v - 3:v + 3, u - 3:u + 3] = 255  # a 6 x 6 dot centred on (u, v) (pixel edges at integers)
        A = augment_affine(cfg, (640, 480), (320, 240), rng)
        assert not np.allclose(A, [[0.5, 0, 0], [0, 0.5, 0]])
        out = warp_image(img, A, (320, 240))
        want = A[:, :2] @ [u, v] + A[:, 2]
        if not ((want > 4) & (want < [316, 236])).all():
            continue
        ys, xs = np.nonzero(out[..., 0] > 0.2)
        w = out[ys, xs, 0]
        got = np.array([(xs + 0.5) @ w / w.sum(), (ys + 0.5) @ w / w.sum()])
        np.testing.assert_allclose(got, want, atol=0.35)
    plain = augment_affine(cfg.with_(augment=0.0), (640, 480), (320, 240), rng)
    np.testing.assert_array_equal(plain, [[0.5, 0, 0], [0, 0.5, 0]])


def test_losses_hand_computed_and_differentiable():
    logc = torch.log(torch.tensor([[[0.5, 0.1], [0.2, 0.25]]])).requires_grad_()
    b, i, j = torch.tensor([0, 0]), torch.tensor([0, 1]), torch.tensor([0, 1])
    lc = coarse_loss(logc, b, i, j)
    assert lc.item() == pytest.approx(-(np.log(0.5) + np.log(0.25)) / 2)
    lc.backward()
    assert logc.grad[0, 0, 0] == pytest.approx(-0.5) and logc.grad[0, 0, 1] == 0
    assert coarse_loss(logc, b[:0], i[:0], j[:0]).item() == 0
    xy = torch.tensor([[1.0, 1.0], [4.0, 0.0]], requires_grad=True)
    var = torch.tensor([1.0, 4.0])
    target = torch.tensor([[1.0, 0.0], [0.0, 0.0]])
    lf = fine_loss(xy, var, target)
    w = np.array([1.0, 0.25]) / 0.625
    assert lf.item() == pytest.approx((w[0] * 1 + w[1] * 4) / 2)
    lf.backward()
    assert xy.grad is not None and torch.isfinite(xy.grad).all()


def test_near_peak_read_out_ignores_mass_away_from_the_maximum():
    from stages.nets.matching import near_peak, window_coords

    w = 4
    heat = torch.zeros(1, w * w)
    heat[0, 0], heat[0, 1], heat[0, 15] = 0.4, 0.2, 0.4 - 1e-3  # two modes: (0, 0)+(1, 0) and the far corner
    heat[0, 5] = 1e-3
    h = near_peak(heat, w)
    assert h.sum().item() == pytest.approx(1.0) and h[0, 15] == 0 and h[0, 5] > 0
    xy = h @ window_coords(w)
    expected = (0.4 * torch.tensor([1.0, 1.0]) + 0.2 * torch.tensor([3.0, 1.0]) + 1e-3 * torch.tensor([3.0, 3.0])) / 0.601
    assert torch.allclose(xy[0], expected, atol=1e-5)
    assert (heat @ window_coords(w))[0, 0] > 3.0  # the plain expectation lies between the modes


def test_fine_heatmap_loss_hand_computed_and_its_optimum_is_the_target():
    from stages.nets.matching import window_coords

    w = 4
    origin = torch.tensor([[0.0, 0.0]])
    target = torch.tensor([[4.0, 3.0]])  # fine pixels (1.5, 1): half on pixel 5, half on pixel 6
    flat = torch.zeros(1, w * w)
    assert fine_heatmap_loss(flat, origin, target, w).item() == pytest.approx(np.log(16))
    peaked = flat.clone()
    peaked[0, [5, 6]] = 50.0
    assert fine_heatmap_loss(peaked, origin, target, w).item() == pytest.approx(np.log(2), abs=1e-6)
    wrong = flat.clone()
    wrong[0, 0] = 50.0
    assert fine_heatmap_loss(wrong, origin, target, w).item() > 40
    # the loss's minimum is a heatmap whose expected position (the fine level's read-out) is the target
    origin = torch.tensor([[8.0, -4.0], [0.0, 0.0]])
    target = torch.tensor([[11.3, 2.9], [1.0, 7.0]])  # the second: exactly the centres of fine pixels (0, 3)
    logits = torch.zeros(2, w * w, requires_grad=True)
    opt = torch.optim.Adam([logits], lr=0.1)
    for _ in range(500):
        opt.zero_grad()
        fine_heatmap_loss(logits, origin, target, w).backward()
        opt.step()
    xy = origin + torch.softmax(logits, -1) @ window_coords(w)
    assert torch.allclose(xy, target, atol=0.05)
    assert fine_heatmap_loss(flat[:0], origin[:0], target[:0], w).item() == 0


# constant learning rate, no warm-up: learning is visible within a few steps
def make_trainer(scene, run_dir, **kw):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        cfg = TrainConfig(**{**dict(epochs=2, lr=1e-3, val_views=2, checkpoint_every=1000, schedule="constant",
                                    warmup_steps=0), **kw})
        return Trainer(cfg, [scene], run_dir, model_config=TINY)


def test_a_few_steps_lower_the_loss(tiny_synth, tmp_path):
    tr = make_trainer(tiny_synth, tmp_path / "run", colour_jitter=0.0)
    before = tr.train_step(0, 0, update=False)
    assert before["num_gt"] > 5 and np.isfinite(before["loss"])
    for _ in range(12):
        tr.train_step(0, 0)
    after = tr.train_step(0, 0, update=False)
    assert after["loss_c"] < 0.9 * before["loss_c"]


def test_the_fine_weight_scales_the_fine_term_of_the_loss(tiny_synth, tmp_path):
    steps = [make_trainer(tiny_synth, tmp_path / f"run{w}", colour_jitter=0.0, fine_weight=w)
             .train_step(0, 0, update=False) for w in (1.0, 3.0)]
    assert steps[0]["loss_f"] > 0 and steps[1]["loss_f"] == pytest.approx(steps[0]["loss_f"], rel=1e-5)
    for w, s in zip((1.0, 3.0), steps):
        assert s["loss"] == pytest.approx(s["loss_c"] + s["loss_n"] + w * s["loss_f"], rel=1e-5)
    with pytest.raises(InputError, match="fine_weight"):
        TrainConfig(fine_weight=-1.0)


def test_heatmap_fine_loss_trains_and_jittered_windows_are_neighbours(tiny_synth, tmp_path):
    tr = make_trainer(tiny_synth, tmp_path / "run", colour_jitter=0.0, fine_target="ce", fine_jitter=1.0)
    before = tr.train_step(0, 0, update=False)
    for _ in range(12):
        tr.train_step(0, 0)
    after = tr.train_step(0, 0, update=False)
    assert np.isfinite(before["loss_f"]) and after["loss_f"] < 0.95 * before["loss_f"]
    wc, hc = tr.net_wh[0] // 8, tr.net_wh[1] // 8
    cells = np.arange(wc * hc)
    moved = tr._fine_cells(cells, np.random.default_rng(0))
    d = np.maximum(np.abs(moved % wc - cells % wc), np.abs(moved // wc - cells // wc))
    assert moved.min() >= 0 and moved.max() < wc * hc and d.max() == 1
    inner = (cells % wc > 0) & (cells % wc < wc - 1) & (cells // wc > 0) & (cells // wc < hc - 1)
    assert (d[inner] == 1).all()  # every window moved (at the border, a move off the grid is clipped back)
    off = make_trainer(tiny_synth, tmp_path / "off")
    np.testing.assert_array_equal(off._fine_cells(cells, np.random.default_rng(0)), cells)
    # fine_jitter_reach: only to a neighbour whose window holds the point, so that the target is in the window
    reach = make_trainer(tiny_synth, tmp_path / "reach", fine_jitter=1.0, fine_jitter_reach=True)
    rng = np.random.default_rng(1)
    xy = np.stack([cells % wc, cells // wc], 1) * 8 + rng.uniform(0, 8, (len(cells), 2))
    moved = reach._fine_cells(cells, rng, xy)
    fine = reach.model.fine
    origin = np.stack([moved % wc, moved // wc], 1) * 8 - 2 * fine._pads()[0]
    assert ((xy >= origin) & (xy < origin + 2 * fine.window)).all()
    d = np.maximum(np.abs(moved % wc - cells % wc), np.abs(moved // wc - cells // wc))
    assert (d[inner] == 1).all()
    side = np.sign(moved % wc - cells % wc)  # left or right, as the point lies left or right of the cell centre
    right = xy[:, 0] - (cells % wc) * 8 >= 4
    assert (side[inner & right] >= 0).all() and (side[inner & ~right] <= 0).all()
    assert (side[inner] != 0).any() and (side[inner] == 0).any()  # both kinds of move happen


def test_resume_takes_the_same_next_step(tiny_synth, tmp_path):
    a = make_trainer(tiny_synth, tmp_path / "a")
    for k in range(2):
        a.train_step(0, k)
        a.step_in_epoch, a.global_step = k + 1, k + 1
    a.save()
    next_a = a.train_step(0, 2)
    b = make_trainer(tiny_synth, tmp_path / "a")
    assert b.resume() and (b.epoch, b.step_in_epoch, b.global_step) == (0, 2, 2)
    next_b = b.train_step(0, 2)
    assert next_b["loss"] == pytest.approx(next_a["loss"], rel=1e-5)
    for (k, va), vb in zip(a.model.state_dict().items(), b.model.state_dict().values()):
        torch.testing.assert_close(va, vb, rtol=1e-4, atol=1e-6, msg=k)
    # a run of other settings (e.g. an older default recipe) is refused, naming each setting and its value
    with pytest.raises(InputError, match=r"settings: lr 0\.001 \(now 0\.0003\); use another -o"):
        make_trainer(tiny_synth, tmp_path / "a", lr=3e-4).resume()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        c = Trainer(TrainConfig(epochs=2, lr=1e-3, val_views=2, checkpoint_every=1000, schedule="constant",
                                warmup_steps=0), [tiny_synth], tmp_path / "a", model_config=TINY.with_(attn_pairs=2))
    with pytest.raises(InputError, match=r"settings: model\.attn_pairs 1 \(now 2\);"):
        c.resume()


def test_freezing_the_scene_encoders_first_stage_leaves_its_weights_and_warns_without_a_start(tiny_synth, tmp_path):
    with warnings.catch_warnings(), pytest.warns(UserWarning, match="keeps its random weights"):
        warnings.filterwarnings("ignore", message=".*no backbone weights given")  # the test model's own
        tr = Trainer(TrainConfig(epochs=1, batch_size=2, freeze_scene_stage0=True), [tiny_synth], tmp_path / "r",
                     model_config=TINY)
    s1 = {k: v.clone() for k, v in tr.model.scene_encoder.s1.state_dict().items()}
    s2 = {k: v.clone() for k, v in tr.model.scene_encoder.s2.state_dict().items()}
    tr.train_step(0, 0)
    tr.train_step(0, 1)
    for k, v in tr.model.scene_encoder.s1.state_dict().items():
        torch.testing.assert_close(v, s1[k], msg=k)
    assert any(not torch.equal(v, s2[k]) for k, v in tr.model.scene_encoder.s2.state_dict().items())


def test_a_step_budget_stops_the_run_and_a_resume_extends_it(tiny_synth, tmp_path):
    """steps=N stops after N steps over every invocation (snapshots every snapshot_steps); a resume with a larger
    budget takes the steps still to go; the CLI refuses a budget below one."""
    import json

    from typer.testing import CliRunner

    from gsvisloc_cli.app import app

    run = tmp_path / "run"
    tr = make_trainer(tiny_synth, run, epochs=50, steps=3, batch_size=1)  # 4 steps an epoch
    out = tr.fit(snapshot_steps=2)
    assert out["stopped"] == "step budget" and tr.global_step == 3 and (tr.epoch, tr.step_in_epoch) == (0, 3)
    assert [p.name for p in sorted((run / "snapshots").glob("*.safetensors"))] == ["step000002.safetensors"]
    assert json.loads((run / "last.json").read_text())["train"]["global_step"] == 3
    again = make_trainer(tiny_synth, run, epochs=50, steps=3, batch_size=1)
    assert again.resume() and again.fit()["stopped"] == "step budget" and again.global_step == 3  # spent: no step
    more = make_trainer(tiny_synth, run, epochs=50, steps=8, batch_size=1)  # ends with epoch 1
    out = more.resume() and more.fit()
    assert out["stopped"] == "step budget" and more.global_step == 8 and "val" in out
    lines = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in lines if "loss" in r] == list(range(1, 9))  # no step repeated, none past the budget
    assert [r["step"] for r in lines if "val" in r] == [4, 8]  # each epoch validated, the last one too
    r = CliRunner().invoke(app, ["train", "--scenes", str(tiny_synth), "-o", str(tmp_path / "zero"), "--steps", "0"])
    assert r.exit_code != 0 and "--steps 0 must be at least 1" in r.output


def test_fit_runs_an_epoch_with_validation_and_checkpoints(tiny_synth, tmp_path):
    import json

    tr = make_trainer(tiny_synth, tmp_path / "run", batch_size=2)  # epochs=2
    res = tr.fit()
    assert res["stopped"] == "done" and tr.epoch == 2
    lines = [json.loads(x) for x in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    vals = [x for x in lines if "val" in x]
    assert len(vals) == 2 and "th0.3" in vals[0]["val"]
    assert sum("loss" in x for x in lines) == 2 * tr.steps_per_epoch
    assert (tmp_path / "run" / "last.safetensors").exists() and (tmp_path / "run" / "best.safetensors").exists()
    from stages.nets.weights import load_model

    model, _ = load_model(tmp_path / "run" / "last.safetensors")
    assert model.cfg == TINY


def test_ddp_two_cpu_processes_end_with_identical_weights(tiny_synth, tmp_path):
    """`torchrun --nproc_per_node 2 ... train`: gloo on CPU, views sharded, gradients averaged."""
    import json
    import os
    import subprocess
    import sys

    from safetensors.torch import load_file

    run = tmp_path / "run"
    env = {**os.environ, "GSVISLOC_DDP_CHECK": "1", "OMP_NUM_THREADS": "1"}
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2", "-m",
           "gsvisloc_cli", "train", "--scenes", str(tiny_synth), "-o", str(run), "--epochs", "1",
           "--image-size", "160x120", "--lr", "1e-3", "--batch-size", "1", "--json", "-q"]
    r = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    out = json.loads(r.stdout[r.stdout.index("{"):])
    assert out["world_size"] == 2 and out["global_step"] == 2  # 4 views, 2 ranks, 1 view per step
    a, b = load_file(str(run / "ddp_rank0.safetensors")), load_file(str(run / "ddp_rank1.safetensors"))
    assert a.keys() == b.keys()
    for k in a:
        assert torch.equal(a[k], b[k]), k
    first = load_file(str(run / "last.safetensors"))
    assert all(torch.equal(first[k], a[k]) for k in a)  # rank 0's checkpoint is the shared state
    lines = (run / "metrics.jsonl").read_text().splitlines()
    assert sum('"loss"' in x for x in lines) == 2  # only rank 0 writes


def test_signal_stops_after_a_step_with_a_checkpoint(tiny_synth, tmp_path):
    """SIGTERM during `gsvisloc train` ends after the current step: exit 143, a checkpoint at exactly the last
    logged step (so --resume repeats nothing), and --resume then continues from there."""
    import json
    import signal
    import subprocess
    import sys
    import time

    scene = tiny_synth
    run = tmp_path / "run"
    cmd = [sys.executable, "-m", "gsvisloc_cli", "train", "--scenes", str(scene), "-o", str(run), "--epochs", "50",
           "--image-size", "160x120", "--json", "-q"]
    p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    metrics = run / "metrics.jsonl"
    deadline = time.monotonic() + 240
    while time.monotonic() < deadline and (not metrics.is_file() or len(metrics.read_text().splitlines()) < 2):
        time.sleep(0.2)
    p.send_signal(signal.SIGTERM)
    out, err = p.communicate(timeout=240)
    assert p.returncode == 143, err[-2000:]
    result = json.loads(out)
    assert result["stopped"] == "signal 15"
    steps = [json.loads(line)["step"] for line in metrics.read_text().splitlines() if "loss" in line]
    meta = json.loads((run / "last.json").read_text())["train"]
    assert meta["global_step"] == steps[-1] == result["global_step"]
    r = subprocess.run(cmd + ["--resume", "--minutes", "0.001"], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr[-2000:]
    steps2 = [json.loads(line)["step"] for line in metrics.read_text().splitlines() if "loss" in line]
    assert steps2[len(steps)] == steps[-1] + 1  # continued after the checkpoint, no step repeated


def test_snapshots_and_learning_curve(tiny_synth, tmp_path):
    """--snapshot-minutes keeps weights with their training minutes; scripts/learning_curve.py localizes the
    test views with each and tabulates accuracy against minutes."""
    import json
    import subprocess
    import sys
    from pathlib import Path

    run = tmp_path / "run"
    r = subprocess.run([sys.executable, "-m", "gsvisloc_cli", "train", "--scenes", str(tiny_synth), "-o", str(run),
                        "--epochs", "1", "--image-size", "160x120", "--batch-size", "1", "--snapshot-minutes", "0.0001",
                        "-q"],
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr[-2000:]
    snaps = sorted((run / "snapshots").glob("step*.safetensors"))
    assert len(snaps) == 4  # one per step: every step takes longer than 0.0001 minutes
    minutes = [json.loads(s.with_suffix(".json").read_text())["train"]["train_seconds"] for s in snaps]
    assert minutes == sorted(minutes) and minutes[0] > 0
    try:  # TensorBoard scalars beside metrics.jsonl when the package is installed
        from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
    except ImportError:
        assert not (run / "tensorboard").exists()
    else:
        ea = EventAccumulator(str(run / "tensorboard"))
        ea.Reload()
        assert [e.step for e in ea.Scalars("train/loss")] == [1, 2, 3, 4]
        assert "val_th0.0/recall_5cm_5deg" in ea.Tags()["scalars"]
    script = Path(__file__).resolve().parents[1] / "scripts" / "learning_curve.py"
    r = subprocess.run([sys.executable, str(script), str(run), "--scene", str(tiny_synth), "--out", str(tmp_path / "lc"),
                        "--localize-args", "--threshold 0 --refine-iterations 0"], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr[-2000:]
    points = json.loads((tmp_path / "lc" / "learning_curve.json").read_text())["points"]
    assert [p["step"] for p in points] == [1, 2, 3, 4]  # last.safetensors is step 4, counted once
    assert all(list(p["sets"]) == ["other-path"] for p in points)  # a synth folder's test views: another path
    assert all(p["sets"]["other-path"]["pnp"]["n"] == 2 for p in points)


def test_init_from_starts_at_the_checkpoints_weights(tiny_synth, tmp_path):
    from stages.artifacts import sha256_file

    a = make_trainer(tiny_synth, tmp_path / "a", seed=1)
    for k in range(2):
        a.train_step(0, k)
    ckpt = a.save()
    digest = sha256_file(ckpt)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        b = Trainer(TrainConfig(epochs=1, init_from=digest), [tiny_synth], tmp_path / "b", model_config=TINY,
                    init_from=ckpt)
        fresh = Trainer(TrainConfig(epochs=1), [tiny_synth], tmp_path / "c", model_config=TINY)
    for (k, va), vb, vf in zip(a.model.state_dict().items(), b.model.state_dict().values(),
                               fresh.model.state_dict().values()):
        torch.testing.assert_close(va, vb, rtol=0, atol=0, msg=k)
    assert any(not torch.equal(va, vf) for va, vf in zip(a.model.state_dict().values(), fresh.model.state_dict().values()))
    assert b.opt.state_dict()["state"] == {}  # a fresh optimizer
    # by default (auto) fine-tuning freezes the KPConv encoder's first stage, out of the optimizer too; training
    # from random weights does not, nor a run that asks it not to
    assert not any(p.requires_grad for p in b.model.scene_encoder.s1.parameters())
    assert all(p.requires_grad for p in fresh.model.scene_encoder.s1.parameters())
    optimised = {id(p) for g in b.opt.param_groups for p in g["params"]}
    assert optimised and not optimised & {id(p) for p in b.model.scene_encoder.s1.parameters()}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        trained = Trainer(TrainConfig(epochs=1, init_from=digest, freeze_scene_stage0=False), [tiny_synth],
                          tmp_path / "f", model_config=TINY, init_from=ckpt)
    assert all(p.requires_grad for p in trained.model.scene_encoder.s1.parameters())
    # a start whose model has no KPConv encoder (the run takes the checkpoint's model) has no stage to freeze
    linear = TINY.with_(scene_encoder="linear")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        lin = Trainer(TrainConfig(epochs=1), [tiny_synth], tmp_path / "g", model_config=linear).save()
        Trainer(TrainConfig(epochs=1, init_from=sha256_file(lin)), [tiny_synth], tmp_path / "h", model_config=linear,
                init_from=lin)
    with pytest.raises(InputError, match="freeze_scene_stage0 'False'"):  # a --set value that is no JSON boolean
        TrainConfig(freeze_scene_stage0="False")
    with pytest.raises(InputError, match="another checkpoint"):  # the config must name this checkpoint
        Trainer(TrainConfig(epochs=1, init_from="0" * 64), [tiny_synth], tmp_path / "d", model_config=TINY,
                init_from=ckpt)
    with pytest.raises(InputError, match="differs"):  # another architecture
        Trainer(TrainConfig(epochs=1, init_from=digest), [tiny_synth], tmp_path / "e",
                model_config=TINY.with_(coarse_dim=TINY.coarse_dim * 2), init_from=ckpt)


def test_init_from_a_checkpoint_with_other_inference_settings(tiny_synth, tmp_path):
    """theta_c, the image size and the fine read-out are inference settings: a checkpoint that keeps theta_c = 0.3,
    was trained at another size and reads out the window's mean fine-tunes into a theta_c = 0 run, which keeps its
    own settings."""
    import json

    from stages.artifacts import sha256_file
    from stages.nets.weights import read_model_json, save_model

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        a = Trainer(TrainConfig(epochs=1), [tiny_synth], tmp_path / "a",
                    model_config=TINY.with_(threshold=0.3, image_width=TINY.image_width * 2, fine_readout="mean"))
        ckpt = save_model(a.model, tmp_path / "theta03.safetensors")
        assert read_model_json(ckpt)["threshold"] == 0.3
        b = Trainer(TrainConfig(epochs=1, init_from=sha256_file(ckpt), minutes=0), [tiny_synth], tmp_path / "b",
                    model_config=TINY.with_(threshold=0.0), init_from=ckpt)
    for k, va in a.model.state_dict().items():
        torch.testing.assert_close(va, b.model.state_dict()[k], rtol=0, atol=0, msg=k)
    b.fit()
    meta = json.loads((tmp_path / "b" / "last.json").read_text())
    assert meta["model"]["threshold"] == 0.0 and meta["model"]["image_width"] == TINY.image_width
    assert TINY.fine_readout == "peak" and meta["model"]["fine_readout"] == "peak"


def test_cli_init_from_default_names_the_shipped_model(tiny_synth, tmp_path):
    """`--init-from default` fine-tunes the shipped model in its own architecture (which the preset's may come to
    differ from); a --set that changes it is refused; a path that does not exist is bad input, not the shipped
    model."""
    import json

    from typer.testing import CliRunner

    from gsvisloc_cli.app import app
    from gsvisloc_cli.weights import shipped_model
    from stages.artifacts import sha256_file
    from stages.nets.config import preset

    run = tmp_path / "run"
    r = CliRunner().invoke(app, ["train", "--scenes", str(tiny_synth), "-o", str(run), "--image-size", "160x120",
                                 "--minutes", "0", "--init-from", "default", "-q"])
    assert r.exit_code == 0, r.output
    meta = json.loads((run / "last.json").read_text())
    assert meta["train"]["config"]["init_from"] == sha256_file(shipped_model("default"))
    assert meta["train"]["global_step"] == 1 and meta["model"]["name"] == "cpu"
    assert meta["train"]["config"]["lr"] == 1e-3  # the recipe's rate
    # fine-tuning leaves the KPConv encoder's first stage as shipped (auto); the step moved the rest
    from safetensors.torch import load_file

    before, after = load_file(str(shipped_model("default"))), load_file(str(run / "last.safetensors"))
    s1 = [k for k in after if k.startswith("scene_encoder.s1.") and after[k].is_floating_point()]
    assert meta["train"]["config"]["freeze_scene_stage0"] is None and s1
    assert all(torch.equal(after[k], before[k]) for k in s1)
    assert any(not torch.equal(after[k], before[k]) for k in after if k.startswith("scene_encoder.s2."))
    # a fine-tuning folder made before that default (all trained; no such key) and before the recipe's fine
    # jitter resumes as it was, not refused
    old = tmp_path / "old"
    args = ["train", "--scenes", str(tiny_synth), "-o", str(old), "--image-size", "160x120", "--minutes", "0", "-q"]
    assert CliRunner().invoke(app, args + ["--set", "freeze_scene_stage0=false", "--set", "fine_jitter=0",
                                           "--set", "fine_jitter_reach=false"]).exit_code == 0
    meta = json.loads((old / "last.json").read_text())
    del meta["train"]["config"]["freeze_scene_stage0"]
    (old / "last.json").write_text(json.dumps(meta))
    r = CliRunner().invoke(app, args + ["--resume"])
    assert r.exit_code == 0, r.output
    assert json.loads((old / "last.json").read_text())["train"]["config"]["fine_jitter"] == 0.0
    # while a frozen run asked to train the stage on resume is refused, saying why
    r = CliRunner().invoke(app, ["train", "--scenes", str(tiny_synth), "-o", str(run), "--image-size", "160x120",
                                 "--minutes", "0", "--init-from", "default", "--resume", "-q", "--set",
                                 "freeze_scene_stage0=false"])
    assert r.exit_code == 2 and "freeze_scene_stage0 True (now False)" in r.output, r.output
    # the run has the shipped model's architecture, whatever the preset's is now, the preset's theta_c and fine
    # read-out, and the image size asked for
    shipped = json.loads(shipped_model("default").with_suffix(".json").read_text())["model"]
    assert meta["model"] == {**shipped, "threshold": preset("cpu").threshold, "fine_readout": "peak",
                             "image_width": 160, "image_height": 120}
    r = CliRunner().invoke(app, ["train", "--scenes", str(tiny_synth), "-o", str(tmp_path / "c"), "--image-size",
                                 "160x120", "--minutes", "0", "--init-from", "default", "--set",
                                 f"attn_pairs={shipped['attn_pairs'] + 1}", "-q"])
    assert r.exit_code == 2 and "differs from this run's (attn_pairs)" in r.output
    r = CliRunner().invoke(app, ["train", "--scenes", str(tiny_synth), "-o", str(tmp_path / "b"), "--init-from",
                                 str(tmp_path / "nope.safetensors"), "-q"])
    assert r.exit_code == 2 and "not found" in r.output


def test_cli_starts_from_the_shipped_model_unless_told_or_its_architecture_differs(tiny_synth, tmp_path):
    """`train` with no --init-from (auto) starts from the shipped default model: the run records its sha256 and,
    one warm-up step later, its weights are the shipped ones to within the step's size (random weights are not);
    `--init-from none`, a --set that changes the architecture, or --backbone-weights give random weights and
    say so; the adaptive point layout starts from the shipped object model (and `--init-from default` still
    fine-tunes the default model under it: no weight depends on the layout); a dustbin, a head that only adds a
    weight, neither blocks a start nor is needed by one; a folder made with random weights resumes under the auto
    default."""
    import json

    from safetensors.torch import load_file
    from typer.testing import CliRunner

    from gsvisloc_cli.app import app
    from gsvisloc_cli.weights import shipped_model
    from stages.artifacts import sha256_file

    shipped = load_file(str(shipped_model("default")))
    digest = sha256_file(shipped_model("default"))

    def run(name, *flags):
        r = CliRunner().invoke(app, ["train", "--scenes", str(tiny_synth), "-o", str(tmp_path / name),
                                     "--image-size", "160x120", "--minutes", "0", *flags])
        assert r.exit_code == 0, r.output
        meta = json.loads((tmp_path / name / "last.json").read_text())
        weights = load_file(str(tmp_path / name / "last.safetensors"))
        drift = max((weights[k].float() - shipped[k].float()).abs().max().item() for k in shipped
                    if k in weights and weights[k].shape == shipped[k].shape and shipped[k].is_floating_point()
                    and "running_" not in k)  # weights, not batch-norm statistics (a step may move those far)
        return r.output, meta["train"]["config"]["init_from"], drift

    out, init, drift = run("auto")
    assert "starting from the shipped default model" in out and init == digest
    assert drift < 1e-3  # one Adam step at the warm-up rate moves a weight by at most about that rate (<= 1e-3)
    out, init, drift = run("none", "--init-from", "none")
    assert init is None and drift > 0.05 and "shipped" not in out
    out, init, drift = run("arch", "--set", "attn_pairs=2")
    assert init is None and drift > 0.05
    assert "random initialisation (--init-from auto): this run's model differs from the shipped default's " \
           "(attn_pairs)" in out
    out, init, drift = run("layout", "--set", "point_layout=adaptive")  # auto: the start of that layout
    assert init == sha256_file(shipped_model("object")) and "starting from the shipped object model" in out
    assert drift > 0.05  # not the default's weights ...
    obj = load_file(str(shipped_model("object")))
    ran = load_file(str(tmp_path / "layout" / "last.safetensors"))
    assert max((ran[k].float() - obj[k].float()).abs().max().item() for k in obj
               if obj[k].is_floating_point() and "running_" not in k) < 1e-3  # ... but the object model's
    out, init, drift = run("layout_arch", "--set", "point_layout=adaptive", "--set", "attn_pairs=2")
    assert init is None and "differs from the shipped object's (attn_pairs)" in out  # named after the nearest
    out, init, drift = run("layout_ft", "--set", "point_layout=adaptive", "--init-from", "default")
    assert init == digest and drift < 1e-3  # named, it fine-tunes: no weight depends on the layout
    out, init, drift = run("points_ft", "--set", "num_points=150", "--init-from", "default")
    assert init == digest and drift < 1e-3  # nor on the number of scene points
    out, init, drift = run("points_auto", "--set", "num_points=150")  # auto picks a start by its layout, not its
    assert init == digest and drift < 1e-3 and "starting from the shipped default model" in out  # point count
    out, init, drift = run("temp", "--set", "temperature=0.05")  # no weight depends on the score's scale either
    assert init == digest and drift < 1e-3 and "starting from the shipped default model" in out
    assert json.loads((tmp_path / "temp" / "last.json").read_text())["model"]["temperature"] == 0.05
    # a head that only adds weights (the dustbin's score) starts from the shipped model with the head at its
    # initial value, and a model with the head fine-tunes a run without it (its head left out)
    out, init, drift = run("bin", "--set", "dustbin=true")
    assert init == digest and drift < 1e-3 and "starting from the shipped default model" in out
    binned = load_file(str(tmp_path / "bin" / "last.safetensors"))
    assert "coarse.bin_score" not in shipped and abs(binned["coarse.bin_score"].item() - 1.0) < 2e-3
    out, init, drift = run("unbin", "--init-from", str(tmp_path / "bin" / "last.safetensors"), "--set",
                           "dustbin=false")
    assert init == sha256_file(tmp_path / "bin" / "last.safetensors") and drift < 3e-3
    assert "coarse.bin_score" not in load_file(str(tmp_path / "unbin" / "last.safetensors"))
    (tmp_path / "imagenet.safetensors").write_bytes(b"")  # not read: the message comes before the model is built
    r = CliRunner().invoke(app, ["train", "--scenes", str(tiny_synth), "-o", str(tmp_path / "bb"), "--minutes", "0",
                                 "--backbone-weights", str(tmp_path / "imagenet.safetensors")])
    assert "random initialisation (--init-from auto): --backbone-weights given" in r.output
    r = CliRunner().invoke(app, ["train", "--scenes", str(tiny_synth), "-o", str(tmp_path / "none"), "--image-size",
                                 "160x120", "--minutes", "0.05", "--resume", "-q"])
    assert r.exit_code == 0, r.output  # recorded init_from None: not refused as "made with other settings"
    assert json.loads((tmp_path / "none" / "last.json").read_text())["train"]["config"]["init_from"] is None


def test_cli_trains_at_the_recipes_size_for_the_layout_and_a_resumed_run_keeps_its_own(tiny_synth, tmp_path):
    """With no --image-size the cpu recipe trains a room (the grid) at 256x192 and an object (the adaptive layout)
    at 320x240, says so, and the model records it (localize queries at it); --image-size overrides; a resumed run
    keeps what its folder recorded, the preset model's 320x240 in a folder made before the recipe had a size."""
    import json

    from typer.testing import CliRunner

    from gsvisloc_cli.app import app

    def train(name, *flags, minutes="0"):
        r = CliRunner().invoke(app, ["train", "--scenes", str(tiny_synth), "-o", str(tmp_path / name), "--minutes",
                                     minutes, *flags])
        assert r.exit_code == 0, r.output
        meta = json.loads((tmp_path / name / "last.json").read_text())
        return r.output, (meta["model"]["image_width"], meta["model"]["image_height"]), meta

    out, size, meta = train("room")
    assert size == (256, 192) and "training at 256x192, the cpu recipe's size for the grid layout" in out
    assert (meta["train"]["config"]["image_width"], meta["train"]["config"]["image_height"]) == (256, 192)
    out, size, _ = train("object", "--set", "point_layout=adaptive")
    assert size == (320, 240) and "for the adaptive layout" in out
    out, size, _ = train("told", "--image-size", "160x120")
    assert size == (160, 120) and "recipe's size" not in out
    out, size, _ = train("room", "--resume", minutes="0.05")
    assert size == (256, 192) and "recipe's size" not in out
    # a folder of the recipe before it had a size: its config recorded none and its model the preset's 320x240
    path = tmp_path / "told" / "last.json"
    meta = json.loads(path.read_text())
    meta["train"]["config"].update(image_width=None, image_height=None)
    meta["model"].update(image_width=320, image_height=240)
    path.write_text(json.dumps(meta))
    out, size, meta = train("told", "--resume", minutes="0.05")
    assert size == (320, 240) and meta["train"]["config"]["image_width"] is None


def test_several_scenes_every_view_once_per_epoch_in_one_scene_batches(tiny_synth, tmp_path):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        tr = Trainer(TrainConfig(mode="multi", epochs=1, batch_size=3), [tiny_synth, tiny_synth], tmp_path / "r",
                     model_config=TINY)
    n = len(tr.steps)
    assert n == 8  # 4 train views per scene
    for epoch in (0, 1):
        batches = tr._epoch_batches(epoch)
        flat = sorted(i for b in batches for i in b)
        assert flat == list(range(n))  # every view once
        assert all(len({tr.steps[i][0] for i in b}) == 1 for b in batches)  # one scene per step
        assert sorted(len(b) for b in batches) == [1, 1, 3, 3]
    assert tr._epoch_batches(0) != tr._epoch_batches(1)  # reshuffled per epoch
    assert tr.steps_per_epoch == 4
    tr.rank, tr.world = 1, 2  # a second rank's share: every other piece
    assert tr._epoch_batches(0) == tr._epoch_batches(0, this_rank=False)[1::2]


def test_cli_set_overrides_training_and_model_settings(tiny_synth, tmp_path):
    """`--set KEY=VALUE` reaches the training config and the model config (recorded in the checkpoint); an
    unknown key is bad input."""
    import json

    from typer.testing import CliRunner

    from gsvisloc_cli.app import app

    run = tmp_path / "run"
    r = CliRunner().invoke(app, ["train", "--scenes", str(tiny_synth), "-o", str(run), "--image-size", "160x120",
                                 "--minutes", "0", "--set", "coarse_target=exact", "--set", "dustbin=false",
                                 "--set", "num_points=150", "--set", "num_gaussians=2000", "-q"])
    assert r.exit_code == 0, r.output
    meta = json.loads((run / "last.json").read_text())
    assert meta["train"]["config"]["coarse_target"] == "exact" and meta["train"]["global_step"] == 1
    assert meta["model"]["dustbin"] is False and meta["model"]["num_points"] == 150
    r = CliRunner().invoke(app, ["train", "--scenes", str(tiny_synth), "-o", str(tmp_path / "b"), "--set", "nope=1"])
    assert r.exit_code == 2 and "not a training or model setting" in r.output


def test_bf16_autocast_step_matches_float32(tiny_synth, tmp_path):
    """amp=bf16 (GPU runs; autocast exists on CPU too) gives the float32 step's loss to bf16 precision, and the
    weights stay float32."""
    a = make_trainer(tiny_synth, tmp_path / "a", colour_jitter=0.0)
    b = make_trainer(tiny_synth, tmp_path / "b", colour_jitter=0.0, amp="bf16")
    la, lb = a.train_step(0, 0, update=False), b.train_step(0, 0, update=False)
    assert np.isfinite(lb["loss"]) and lb["num_gt"] == la["num_gt"]
    assert lb["loss"] == pytest.approx(la["loss"], rel=0.05)
    with b._autocast():
        assert (torch.ones(2, 2) @ torch.ones(2, 2)).dtype == torch.bfloat16  # the step did run under autocast
    with a._autocast():
        assert (torch.ones(2, 2) @ torch.ones(2, 2)).dtype == torch.float32
    b.train_step(0, 0)
    assert all(p.dtype == torch.float32 for p in b.model.parameters())
    with pytest.raises(Exception, match="amp"):
        TrainConfig(amp="fp8")


@pytest.mark.parametrize("init", ["demo_room", "none"])
def test_train_cross_gpu_script_first_steps_on_cpu(tmp_path, init):
    """scripts/train_cross_gpu.sh end to end at a tiny size on the CPU: it makes its scenes in parallel, takes one
    cross-mode bf16 step from the demo room's model (the shipped architecture), or with INIT=none from random
    weights with issue 14's settings in EXTRA, and leaves the weights under OUT in pieces that join back into a
    loadable model."""
    import json
    import os
    import subprocess

    from stages.nets.weights import load_model

    root = Path(__file__).resolve().parents[1]
    out = tmp_path / "out"
    env = dict(os.environ, WORK=str(tmp_path / "work"), ROOMS="2", OBJECTS="1", VIEWS="4", GAUSSIANS="3000",
               VAL_TRAIN="2", VAL_VIEWS="2", VAL_GAUSSIANS="3000", BATCH="2", DEVICE="cpu", INIT=init)
    if init == "none":
        env["EXTRA"] = "--set scene_features=invariant --set attn_backend=mixed --set colour_aug=1"
    r = subprocess.run(["bash", str(root / "scripts" / "train_cross_gpu.sh"), str(out), "0"], cwd=root, env=env,
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    assert len(list((tmp_path / "work" / "cross" / "train").iterdir())) == 3
    parts = sorted(out.glob("model.safetensors.part*"))
    assert parts and all(p.stat().st_size <= 15 * 2**20 for p in parts)  # each comes back from $OUT
    joined = tmp_path / "model.safetensors"
    joined.write_bytes(b"".join(p.read_bytes() for p in parts))
    assert len(parts) == -(-joined.stat().st_size // (15 * 2**20))  # as few pieces as the limit allows
    (tmp_path / "model.json").write_text((out / "model.json").read_text())
    model, _ = load_model(joined)
    meta = json.loads((out / "model.json").read_text())
    assert meta["train"]["global_step"] == 1 and meta["train"]["config"]["amp"] == "bf16"
    assert meta["train"]["config"]["mode"] == "cross" and meta["train"]["config"]["frame_aug"] == 1.0
    assert model.cfg.name == "cpu"
    settings = (model.cfg.scene_features, model.cfg.attn_backend, meta["train"]["config"]["colour_aug"])
    assert settings == (("invariant", "mixed", 1.0) if init == "none" else ("raw", "linear", 0.0))
    assert (meta["train"]["config"]["init_from"] is None) == (init == "none")
