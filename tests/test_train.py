"""Training: ground truth, losses, learning, resume."""
import warnings

import numpy as np
import pytest
import torch

from conftest import TINY
from stages.data.gt import gt_matches
from stages.nets.config import preset
from stages.nets.losses import coarse_loss, fine_loss
from stages.train import TrainConfig, Trainer



def test_gt_matches_hand_built_scene():
    K = np.array([[100.0, 0, 80], [0, 100, 60], [0, 0, 1]])
    pose = np.c_[np.eye(3), np.zeros(3)]
    depth = np.full((120, 160), 2.0, np.float32)  # a wall at z = 2
    pts = np.array([
        [0.0, 0.0, 2.0],     # on the wall: visible, projects to (80, 60)
        [0.0, 0.0, 4.0],     # behind the wall on the same ray: hidden
        [0.5, 0.2, 2.05],    # visible within 5 %
        [5.0, 0.0, 2.0],     # outside the image
        [0.0, 0.0, -2.0],    # behind the camera
    ])
    gt = gt_matches(pts, pose, K, (160, 120), (80, 60), depth)
    assert list(gt.j_ids) == [0, 2] and gt.num_in_view == 3
    # network image at half size: (80, 60) -> (40, 30), coarse cell (5, 3) of a 10-wide grid
    assert np.allclose(gt.xy[0], [40, 30]) and gt.i_ids[0] == 3 * 10 + 5
    u = (100 * 0.5 / 2.05 + 80) / 2
    v = (100 * 0.2 / 2.05 + 60) / 2
    assert np.allclose(gt.xy[1], [u, v], atol=1e-4) and gt.i_ids[1] == int(v // 8) * 10 + int(u // 8)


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


def make_trainer(scene, run_dir, **kw):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        cfg = TrainConfig(epochs=2, lr=1e-3, val_views=2, checkpoint_every=1000, **kw)
        return Trainer(cfg, [scene], run_dir, model_config=TINY)


def test_a_few_steps_lower_the_loss(tiny_synth, tmp_path):
    tr = make_trainer(tiny_synth, tmp_path / "run", colour_jitter=0.0)
    before = tr.train_step(0, 0, update=False)
    assert before["num_gt"] > 5 and np.isfinite(before["loss"])
    for _ in range(12):
        tr.train_step(0, 0)
    after = tr.train_step(0, 0, update=False)
    assert after["loss_c"] < 0.9 * before["loss_c"]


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


def test_fit_runs_an_epoch_with_validation_and_checkpoints(tiny_synth, tmp_path):
    import json

    tr = make_trainer(tiny_synth, tmp_path / "run", batch_size=2)
    tr.cfg.__class__  # frozen config; epochs=2
    res = tr.fit(max_minutes=None)
    assert res["stopped"] == "done" and tr.epoch == 2
    lines = [json.loads(x) for x in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    vals = [x for x in lines if "val" in x]
    assert len(vals) == 2 and "th0.2" in vals[0]["val"]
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
           "--image-size", "160x120", "--lr", "1e-3", "--json", "-q"]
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
                        "--epochs", "1", "--image-size", "160x120", "--snapshot-minutes", "0.0001", "-q"],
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
    assert all("pnp" in p for p in points)


def test_init_from_starts_at_the_checkpoints_weights(tiny_synth, tmp_path):
    from stages.artifacts import sha256_file
    from stages.errors import InputError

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
    with pytest.raises(InputError, match="another checkpoint"):  # the config must name this checkpoint
        Trainer(TrainConfig(epochs=1, init_from="0" * 64), [tiny_synth], tmp_path / "d", model_config=TINY,
                init_from=ckpt)
    with pytest.raises(InputError, match="differs"):  # another architecture
        Trainer(TrainConfig(epochs=1, init_from=digest), [tiny_synth], tmp_path / "e",
                model_config=TINY.with_(coarse_dim=TINY.coarse_dim * 2), init_from=ckpt)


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
