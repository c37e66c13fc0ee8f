"""Ablations (paper Table 5) as model-config and train switches, and scripts/ablation.py end to end."""
import json
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from conftest import TINY
from stages.errors import InputError
from stages.gaussians import load_gaussians
from stages.nets.config import PRESETS, ModelConfig, preset
from stages.nets.kpconv import KPConv
from stages.nets.matching import dual_softmax
from stages.nets.model import GSVisLoc, prepare_scene
from stages.nets.weights import load_model, save_model
from stages.train import TrainConfig, Trainer, _trajectory

ROOT = Path(__file__).resolve().parents[1]


def make(cfg: ModelConfig) -> GSVisLoc:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.manual_seed(0)
        return GSVisLoc(cfg).eval()


# constant learning rate, no warm-up: learning is visible within a few steps
def make_trainer(scene, run_dir, mcfg=TINY, **kw):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        cfg = TrainConfig(epochs=2, lr=1e-3, val_views=2, checkpoint_every=1000,
                          schedule="constant", warmup_steps=0, colour_jitter=0.0, **kw)
        return Trainer(cfg, [scene], run_dir, model_config=mcfg)


def snapshot(module: torch.nn.Module) -> dict:
    return {k: v.detach().clone() for k, v in module.state_dict().items()}


# ---------------------------------------------------------------- config

def test_full_model_json_is_unchanged_and_old_json_loads_as_the_preset():
    for name, cfg in PRESETS.items():
        d = cfg.to_json()
        assert not {"scene_encoder", "align", "fine_level"} & set(d), name  # artifacts' recorded configs stay the same
        assert ModelConfig.from_json(json.loads(json.dumps(d))) == cfg
    abl = preset("cpu").with_(scene_encoder="linear", align=False, fine_level=False)
    d = abl.to_json()
    assert d["scene_encoder"] == "linear" and d["align"] is False and d["fine_level"] is False
    back = ModelConfig.from_json(json.loads(json.dumps(d)))
    assert back == abl and back != preset("cpu")
    with pytest.raises(ValueError, match="scene_encoder"):
        preset("cpu").with_(scene_encoder="pointnet")
    with pytest.raises(InputError, match="scene-encoder"):
        TrainConfig(scene_encoder="pointnet")


def test_old_train_config_json_resolves_to_the_defaults_and_the_same_trajectory():
    d = TrainConfig().to_json()
    for k in ("freeze_image_encoder", "scene_encoder", "align", "fine_level"):
        d.pop(k)  # a checkpoint written before the switches existed
    old = TrainConfig.from_json(d)
    assert old == TrainConfig()
    assert _trajectory(old) == _trajectory(TrainConfig())
    assert _trajectory(TrainConfig(scene_encoder="kpconv")) == _trajectory(TrainConfig())  # same model
    assert _trajectory(TrainConfig(freeze_image_encoder=True)) != _trajectory(TrainConfig())


# ---------------------------------------------------------------- model

def test_linear_scene_encoder_has_no_kpconv_weights_and_encodes_sampled_gaussians(tiny_synth):
    cfg = TINY.with_(scene_encoder="linear")
    net = make(cfg)
    keys = set(net.state_dict())
    assert {"scene_encoder.weight", "scene_encoder.bias"} <= keys
    assert not any(k.startswith(("scene_encoder.s", "scene_proj.")) for k in keys)
    assert not any(isinstance(m, KPConv) for m in net.modules())
    assert tuple(net.scene_encoder.weight.shape) == (cfg.coarse_dim, 57)
    full = make(TINY)
    assert any(isinstance(m, KPConv) for m in full.modules())

    g = load_gaussians(tiny_synth / "scene.ply")
    sc = prepare_scene(g, cfg)
    ids = sc.sample_ids
    n_last = len(sc.pyramid.points[-1])
    assert ids is not None and len(np.unique(ids)) == len(ids) and 0.8 * n_last <= len(ids) <= n_last
    # every sample is the Gaussian nearest to some last-stage point (brute force)
    d = np.linalg.norm(sc.pyramid.points[-1][:, None] - sc.pyramid.points[0][None], axis=-1)
    assert set(ids.tolist()) == set(np.argmin(d, 1).tolist())
    with torch.no_grad():
        Q, Fs, A = net.encode_scene(sc)
        assert A is None  # no anchor features without the KPConv encoder
        want = net.scene_encoder(torch.as_tensor(sc.features_NF[ids]))
    np.testing.assert_array_equal(Q.numpy(), sc.pyramid.points[0][ids])  # the Gaussians' own means
    torch.testing.assert_close(Fs, want)
    assert prepare_scene(g, TINY).sample_ids is None  # the full model's input is as before
    with pytest.raises(ValueError, match="sampled Gaussians"):
        net.encode_scene(prepare_scene(g, TINY))


def test_no_align_has_no_aligner_and_matches_by_dual_softmax_of_the_encoder_outputs(tiny_synth):
    net = make(TINY.with_(align=False, dustbin=False))
    keys = set(net.state_dict())
    assert not any(k.startswith(("aligner.", "point_pe.")) for k in keys)
    assert any(k.startswith("coarse.proj_img") for k in keys) and any(k.startswith("scene_encoder.") for k in keys)
    sc = prepare_scene(load_gaussians(tiny_synth / "scene.ply"), net.cfg)
    img = torch.rand(2, 3, 120, 160, generator=torch.Generator().manual_seed(3))
    with torch.no_grad():
        Q, Fs, A = net.encode_scene(sc)
        out = net(img, Q, Fs, torch.as_tensor(sc.centre_3), sc.extent, threshold=0.0, anchor_SA=A)
        coarse, _ = net.image_encoder(img)
        a = F.normalize(net.coarse.proj_img(coarse.flatten(2).transpose(1, 2)), dim=-1)  # (B, L, C)
        b = F.normalize(net.coarse.proj_pts(Fs), dim=-1)  # (S, C)
        want = dual_softmax(torch.einsum("blc,sc->bls", a, b) / TINY.temperature)
        # no positional encoding: the scene frame does not enter
        moved = net(img, Q, Fs, torch.as_tensor(sc.centre_3) + 5.0, 3 * sc.extent, threshold=0.0, anchor_SA=A)
    assert out["conf"].shape == (2, 15 * 20, len(Q))
    torch.testing.assert_close(out["conf"], want, rtol=1e-5, atol=1e-7)
    torch.testing.assert_close(moved["conf"], out["conf"])
    # the full model does use the frame (so the check above can fail)
    fnet = make(TINY)
    fsc = prepare_scene(load_gaussians(tiny_synth / "scene.ply"), TINY)
    with torch.no_grad():
        Q, Fs, A = fnet.encode_scene(fsc)
        c1 = fnet(img, Q, Fs, torch.as_tensor(fsc.centre_3), fsc.extent, threshold=0.0, anchor_SA=A)["conf"]
        c2 = fnet(img, Q, Fs, torch.as_tensor(fsc.centre_3) + 5.0, 3 * fsc.extent, threshold=0.0, anchor_SA=A)["conf"]
    assert not torch.allclose(c1, c2)


def test_coarse_only_has_no_fine_weights_and_matches_at_cell_centres(tiny_synth):
    net = make(TINY.with_(fine_level=False))
    keys = set(net.state_dict())
    assert not any(k.startswith(("fine.", "image_encoder.stem2", "image_encoder.lat", "image_encoder.smooth"))
                   for k in keys)
    assert "image_encoder.coarse.weight" in keys and any(k.startswith("aligner.") for k in keys)
    sc = prepare_scene(load_gaussians(tiny_synth / "scene.ply"), net.cfg)
    with torch.no_grad():
        Q, Fs, A = net.encode_scene(sc)
        assert A is None  # coarse only: no fine query, no anchor features
        out = net(torch.rand(1, 3, 120, 160), Q, Fs, torch.as_tensor(sc.centre_3), sc.extent, threshold=0.0)
    i = out["i"]
    assert len(i) > 0
    want = torch.stack([i % 20 * 8 + 4, i // 20 * 8 + 4], -1).float()  # 20 coarse cells across 160 px
    torch.testing.assert_close(out["xy"], want)
    torch.testing.assert_close(out["var"], torch.full((len(i), 2), 64 / 12))  # uniform in the cell, per axis
    full = make(TINY)
    assert any(k.startswith("fine.") for k in full.state_dict())


@pytest.mark.parametrize("changes", [dict(scene_encoder="linear"), dict(align=False), dict(fine_level=False),
                                     dict(scene_encoder="linear", align=False, fine_level=False)])
def test_ablated_checkpoints_round_trip_and_are_checked_against_their_config(tmp_path, changes):
    cfg = TINY.with_(**changes)
    net = make(cfg)
    path = save_model(net, tmp_path / "m.safetensors")
    back, _ = load_model(path)
    assert back.cfg == cfg
    for (k, v), w in zip(net.state_dict().items(), back.state_dict().values()):
        assert torch.equal(v, w), k
    meta = json.loads(path.with_suffix(".json").read_text())
    for k in changes:
        meta["model"].pop(k)  # the JSON now claims the full model: the weights do not fit it
    path.with_suffix(".json").write_text(json.dumps(meta))
    with pytest.raises(InputError, match="do not fit"):
        load_model(path)


# ---------------------------------------------------------------- training

@pytest.mark.parametrize("variant", ["linear", "no_align", "frozen", "coarse_only"])
def test_ablated_training_steps_lower_the_loss(tiny_synth, tmp_path, variant):
    kw = {"linear": dict(scene_encoder="linear"), "no_align": dict(align=False),
          "frozen": dict(freeze_image_encoder=True), "coarse_only": dict(fine_level=False)}[variant]
    tr = make_trainer(tiny_synth, tmp_path / "run", **kw)
    before = tr.train_step(0, 0, update=False)
    assert before["num_gt"] > 5 and np.isfinite(before["loss"])
    tr.train_step(0, 0)
    for name, p in tr.model.named_parameters():
        if p.requires_grad:  # every weight the variant has is used, and learns
            assert p.grad is not None and torch.isfinite(p.grad).all() and p.grad.abs().sum() > 0, name
        else:
            assert variant == "frozen" and name.startswith("image_encoder.backbone.") and p.grad is None, name
    for _ in range(11):
        tr.train_step(0, 0)
    after = tr.train_step(0, 0, update=False)
    assert np.isfinite(after["loss"]) and after["loss_c"] < 0.9 * before["loss_c"]
    if variant == "coarse_only":
        assert before["loss_f"] == 0 and after["loss_f"] == 0
    else:
        assert before["loss_f"] > 0


def test_frozen_backbone_does_not_move_while_the_heads_train(tiny_synth, tmp_path):
    tr = make_trainer(tiny_synth, tmp_path / "run", freeze_image_encoder=True)
    enc = tr.model.image_encoder
    backbone_ids = {id(p) for p in enc.backbone.parameters()}
    in_opt = {id(p) for g in tr.opt.param_groups for p in g["params"]}
    assert backbone_ids and not backbone_ids & in_opt
    assert in_opt == {id(p) for p in tr.model.parameters()} - backbone_ids
    bb0, heads0, rest0 = snapshot(enc.backbone), snapshot(enc), snapshot(tr.model.scene_encoder)
    for k in range(3):
        tr.train_step(0, k % tr.steps_per_epoch)
        assert not enc.backbone.training and enc.coarse.training and tr.model.training
    for k, v in enc.backbone.state_dict().items():  # parameters and buffers
        assert torch.equal(v, bb0[k]), k
    moved = [k for k, v in enc.state_dict().items() if not k.startswith("backbone.") and not torch.equal(v, heads0[k])]
    assert any(k.startswith("coarse.") for k in moved) and any(k.startswith("smooth2.") for k in moved)
    assert any(not torch.equal(v, rest0[k]) for k, v in tr.model.scene_encoder.state_dict().items())
    # the unfrozen run does move the backbone (so the check above can fail)
    tr2 = make_trainer(tiny_synth, tmp_path / "run2")
    b0 = snapshot(tr2.model.image_encoder.backbone)
    tr2.train_step(0, 0)
    assert any(not torch.equal(v, b0[k]) for k, v in tr2.model.image_encoder.backbone.state_dict().items())


def test_frozen_run_resumes_into_the_same_next_step(tiny_synth, tmp_path):
    a = make_trainer(tiny_synth, tmp_path / "a", freeze_image_encoder=True, scene_encoder="linear")
    for k in range(2):
        a.train_step(0, k)
        a.step_in_epoch, a.global_step = k + 1, k + 1
    a.save()
    next_a = a.train_step(0, 2)
    b = make_trainer(tiny_synth, tmp_path / "a", freeze_image_encoder=True, scene_encoder="linear")
    assert b.resume() and b.global_step == 2
    next_b = b.train_step(0, 2)
    assert next_b["loss"] == pytest.approx(next_a["loss"], rel=1e-5)
    for (k, va), vb in zip(a.model.state_dict().items(), b.model.state_dict().values()):
        torch.testing.assert_close(va, vb, rtol=1e-4, atol=1e-6, msg=k)
    for flags in (dict(), dict(freeze_image_encoder=True), dict(scene_encoder="linear")):
        with pytest.raises(InputError, match="other training settings"):
            make_trainer(tiny_synth, tmp_path / "a", **flags).resume()


def test_checkpoint_written_before_the_switches_resumes(tiny_synth, tmp_path):
    a = make_trainer(tiny_synth, tmp_path / "a")
    a.train_step(0, 0)
    a.step_in_epoch, a.global_step = 1, 1
    a.save()
    meta_path = tmp_path / "a" / "last.json"
    meta = json.loads(meta_path.read_text())
    assert "scene_encoder" not in meta["model"] and "align" not in meta["model"]
    for k in ("freeze_image_encoder", "scene_encoder", "align", "fine_level"):
        del meta["train"]["config"][k]
    meta_path.write_text(json.dumps(meta))
    next_a = a.train_step(0, 1)
    b = make_trainer(tiny_synth, tmp_path / "a")
    assert b.resume() and b.global_step == 1
    assert b.train_step(0, 1)["loss"] == pytest.approx(next_a["loss"], rel=1e-5)
    with pytest.raises(InputError, match="other training settings"):
        make_trainer(tiny_synth, tmp_path / "a", align=False).resume()


def test_cli_rejects_an_unknown_scene_encoder(tiny_synth, tmp_path):
    from typer.testing import CliRunner

    from gsvisloc_cli.app import app

    r = CliRunner().invoke(app, ["train", "--scenes", str(tiny_synth), "-o", str(tmp_path / "r"),
                                 "--scene-encoder", "pointnet"])
    assert r.exit_code == 2 and "kpconv or linear" in r.output


# ---------------------------------------------------------------- scripts/ablation.py

def run_script(*args, timeout=600):
    return subprocess.run([sys.executable, str(ROOT / "scripts" / "ablation.py"), *map(str, args)],
                          capture_output=True, text=True, timeout=timeout)


def test_ablation_script_dry_run_lists_every_variant(tiny_synth, tmp_path):
    r = run_script("--scenes", tiny_synth, "-o", tmp_path / "abl", "--epochs", 3, "--seed", 5, "--dry-run")
    assert r.returncode == 0, r.stderr
    trains = [ln for ln in r.stdout.splitlines() if " train " in ln]
    assert len(trains) == 5
    flags = {"full": [], "no_3d_encoder": ["--scene-encoder linear"], "frozen_2d_encoder": ["--freeze-image-encoder"],
             "no_alignment": ["--no-align"], "coarse_only": ["--coarse-only"]}
    for variant, extra in flags.items():
        line = next(ln for ln in trains if f"{tmp_path / 'abl' / variant}" in ln)
        assert "--epochs 3" in line and "--seed 5" in line and all(x in line for x in extra), line
        others = {x for v in flags.values() for x in v} - set(extra)
        assert not any(x in line for x in others), line
    assert not (tmp_path / "abl" / "full").exists()


def test_ablation_table_pools_views_and_marks_failed_medians():
    import importlib.util

    spec = importlib.util.spec_from_file_location("ablation_script", ROOT / "scripts" / "ablation.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    inf = float("inf")
    a = {"num_queries": 3, "num_localized": 3, "median_t_cm": 2.0, "median_r_deg": 1.0,
         "per_query": {"x": {"t_cm": 1.0, "r_deg": 0.5}, "y": {"t_cm": 2.0, "r_deg": 1.0}, "z": {"t_cm": 9.0, "r_deg": 2.0}}}
    b = {"num_queries": 2, "num_localized": 1, "median_t_cm": inf, "median_r_deg": inf,
         "per_query": {"u": {"t_cm": 3.0, "r_deg": 6.0}, "v": {"t_cm": inf, "r_deg": inf}}}
    m = mod.summarise({"A": a, "B": b})
    assert m["num_queries"] == 5 and m["num_localized"] == 4
    assert m["median_t_cm"] == 3.0 and m["median_r_deg"] == 2.0  # pooled: t 1 2 3 9 inf, r 0.5 1 2 6 inf
    assert m["recall_5cm_5deg"] == pytest.approx(2 / 5)  # x, y (u is within 5 cm but not 5 deg)
    assert m["avg_median_t_cm"] == inf
    rows = [{"variant": "full", "scenes": {"A": a, "B": b}, "all": m},
            {"variant": "no_3d_encoder", "scenes": {"A": b}, "all": None}]
    md = mod.markdown(rows, ["A", "B"], "scenes").splitlines()
    assert md[0].startswith("| variant | A | B |")
    assert md[2] == "| full | 2.00/1.00 | - | - | 3.00/2.00 | 40.0% | 4/5 |"
    assert md[3] == "| no 3D encoder | - | ? | ? | ? | ? | ? |"  # B not localized yet: unknown, not failed
    assert json.loads(json.dumps(mod.json_safe(m)))["avg_median_t_cm"] == "inf"


@pytest.mark.slow
def test_ablation_script_end_to_end_and_resumable(tiny_synth, tmp_path):
    """One variant through train, localize and evaluate (the five variants' commands: the dry-run test)."""
    out = tmp_path / "abl"
    args = ["--scenes", tiny_synth, "-o", out, "--variants", "no_alignment", "--epochs", 1,
            "--minutes", 0.0001, "--image-size", "160x120", "--json"]
    r = run_script(*args)
    assert r.returncode == 0, r.stderr[-3000:]
    res = json.loads(r.stdout[r.stdout.index("{"):])
    scene = tiny_synth.name
    assert [row["variant"] for row in res["rows"]] == ["no_alignment"]
    row = res["rows"][0]
    assert row["status"] == "trained" and row["scenes"][scene]["num_queries"] == 2
    m = row["all"]
    assert 0.0 <= m["recall_5cm_5deg"] <= 1.0 and m["num_queries"] == 2
    run_dir = out / "no_alignment" / scene
    assert (run_dir / "last.safetensors").is_file() and "gsvisloc_cli train" in (run_dir / "train.log").read_text()
    for name in ("poses.h5", "metrics_pnp.json", "localize.log", "model_id.txt"):
        assert (run_dir / "localize" / scene / name).is_file(), name
    assert json.loads((out / "ablation.json").read_text())["rows"] == res["rows"]
    md = (out / "ablation.md").read_text()
    assert "| no 3D-2D alignment |" in md and f"| {scene} |" in md
    loaded, _ = load_model(run_dir / "last.safetensors")
    assert loaded.cfg.align is False and loaded.aligner is None
    # a rerun trains and localizes nothing again
    steps = (run_dir / "metrics.jsonl").read_text().count('"loss"')
    assert steps >= 1
    r2 = run_script(*args)
    assert r2.returncode == 0, r2.stderr[-3000:]
    res2 = json.loads(r2.stdout[r2.stdout.index("{"):])
    assert res2["rows"][0]["status"] == "finished before" and "$ " not in r2.stderr
    assert (run_dir / "metrics.jsonl").read_text().count('"loss"') == steps
    assert res2["rows"][0]["all"] == row["all"]
