"""The point layout a new cpu-recipe run takes by itself (stages/training/layout.py, cmd_train._auto_layout)."""
import json
from pathlib import Path

import numpy as np
import pytest

from stages.training.layout import ADAPTIVE_POINTS, CONCENTRATED, choose_layout, encoder_means, grid_concentration


def test_grid_concentration_tells_spread_points_from_crowded_ones():
    rng = np.random.default_rng(0)
    spread = rng.uniform(-4, 4, (20_000, 3))
    # even cells would hold half the points in half of them; the cube's boundary cells are partly empty
    assert 0.25 < grid_concentration(spread, 2048) <= 0.5
    shell = rng.normal(size=(2_000, 3))
    shell *= 5 / np.linalg.norm(shell, axis=1, keepdims=True)  # a backdrop dome around ...
    crowd = np.r_[rng.normal(scale=0.2, size=(18_000, 3)), shell]  # ... one small object
    assert grid_concentration(crowd, 2048) < CONCENTRATED
    assert grid_concentration(np.zeros((0, 3)), 2048) == 0.5  # nothing to place: the grid


def test_choose_layout_needs_every_scene_concentrated():
    assert choose_layout([0.004, 0.01]) == "adaptive"
    assert choose_layout([0.004, 0.28]) == "grid"  # a mixed set keeps the grid
    assert choose_layout([CONCENTRATED]) == "grid"
    assert choose_layout([]) == "grid"


def test_encoder_means_are_the_gaussians_the_encoder_gets():
    """The measured means are the rows prepare_scene encodes: the opacity filter, then its seeded subsample."""
    from stages import synth
    from stages.nets.config import preset
    from stages.nets.model import prepare_scene

    g = synth.build(synth.preset("tiny", kind="object", num_gaussians=6000))[0].gaussians
    cfg = preset("cpu").with_(num_gaussians=3000, num_points=300)
    keep = np.isfinite(g.means_N3).all(1) & (g.opacities_N >= cfg.min_opacity)
    assert keep.sum() > cfg.num_gaussians  # so the subsample is exercised
    m = encoder_means(g, cfg, seed=3)
    assert m.shape == (cfg.num_gaussians, 3)
    np.testing.assert_array_equal(m, prepare_scene(g.subset(keep), cfg, seed=3).pyramid.points[0])


@pytest.fixture(scope="module")
def tiny_object(tmp_path_factory):
    """An orbit object with enough Gaussians to crowd a 2,048-cell grid (the tiny preset's 4,000 do not)."""
    from stages import synth

    out = tmp_path_factory.mktemp("tiny_object")
    synth.run(synth.preset("tiny", kind="object", num_gaussians=20_000), out)
    return out


def test_cli_train_takes_the_adaptive_layout_on_an_object_and_the_grid_in_a_room(tiny_object, tiny_synth, tmp_path,
                                                                                  monkeypatch):
    """With no --set point_layout a new run measures its scenes and says so; the object gets the adaptive layout
    and the start of that layout (the shipped object model), the room the grid and the default model, a mixed set
    the grid; --set, or a start named by --init-from, decides without measuring; --resume keeps the folder's
    layout; the ablation switches are measured too."""
    from typer.testing import CliRunner

    from gsvisloc_cli.app import app
    from gsvisloc_cli.weights import shipped_model
    from stages.artifacts import sha256_file

    obj_start, room_start = sha256_file(shipped_model("object")), sha256_file(shipped_model("default"))

    def run(scenes, name, *flags, code=0):
        r = CliRunner().invoke(app, ["train", *[x for s in scenes for x in ("--scenes", str(s))], "-o",
                                     str(tmp_path / name), "--image-size", "160x120", "--minutes", "0", *flags])
        assert r.exit_code == code, r.output
        if code:
            return r.output, None, None
        meta = json.loads((tmp_path / name / "last.json").read_text())
        points[name] = meta["model"]["num_points"]
        return r.output, meta["model"].get("point_layout", "grid"), meta["train"]["config"]["init_from"]

    points = {}
    grid_points = json.loads(shipped_model("default").with_suffix(".json").read_text())["model"]["num_points"]
    obj_points = json.loads(shipped_model("object").with_suffix(".json").read_text())["model"]["num_points"]
    assert ADAPTIVE_POINTS == 1024 and obj_points == ADAPTIVE_POINTS  # the shipped start has the layout's count
    out, layout, init = run([tiny_object], "obj_1k")
    assert layout == "adaptive" and "point layout: adaptive, 1,024 scene points (half the Gaussians lie in" in out
    assert points["obj_1k"] == 1024 and init == obj_start
    adaptive = 640  # another count for the layout, so that the counts below say which came from where
    monkeypatch.setattr("stages.training.layout.ADAPTIVE_POINTS", adaptive)

    out, layout, init = run([tiny_object], "obj")
    assert init == obj_start and "starting from the shipped object model" in out  # its layout, another count
    assert points["obj"] == adaptive and f"point layout: adaptive, {adaptive:,} scene points" in out
    out, _, _ = run([tiny_object], "obj", code=2)  # a folder that holds a run is refused before any measuring
    assert "holds a run already" in out and "point layout" not in out
    out, layout, init = run([tiny_synth], "room")
    assert layout == "grid" and "point layout: grid" in out
    assert init == room_start and "starting from the shipped default model" in out
    out, layout, init = run([tiny_object, tiny_synth], "mixed", "--mode", "multi")
    assert layout == "grid" and init == room_start and " % of a uniform grid's cells" in out
    out, layout, init = run([tiny_object], "told", "--set", "point_layout=grid")
    assert layout == "grid" and "point layout" not in out and init == room_start
    out, layout, init = run([tiny_object], "named", "--init-from", "default")  # the start's own layout
    assert layout == "grid" and "point layout" not in out and init == room_start
    out, layout, init = run([tiny_synth], "named_obj", "--init-from", "object")
    assert layout == "adaptive" and "point layout" not in out and init == obj_start
    out, layout, init = run([tiny_object], "none", "--init-from", "none")
    assert layout == "adaptive" and init is None  # random weights, the measured layout still
    out, layout, init = run([tiny_object], "linear", "--scene-encoder", "linear")  # its points follow the layout
    assert layout == "adaptive" and init is None and "point layout: adaptive" in out
    out, layout, init = run([tiny_object], "counted", "--set", "num_points=500")  # a count given is kept
    assert layout == "adaptive" and points["counted"] == 500 and init == obj_start
    assert points["room"] == points["told"] == points["mixed"] == grid_points  # the grid keeps the preset's count
    assert points["named_obj"] == obj_points and points["none"] == adaptive
    out, layout, init = run([tiny_object], "obj", "--resume", "--minutes", "0.05")
    assert layout == "adaptive" and "point layout" not in out and init == obj_start
    assert points["obj"] == adaptive  # the folder's count
    out, layout, init = run([tiny_object], "told", "--resume", "--minutes", "0.05")  # not measured again (adaptive)
    assert layout == "grid" and "point layout" not in out and init == room_start


def test_init_from_a_shipped_name_is_not_hidden_by_a_folder_of_that_name(tmp_path, monkeypatch):
    from gsvisloc_cli.cmd_train import _init_path
    from gsvisloc_cli.weights import shipped_model

    monkeypatch.chdir(tmp_path)
    (tmp_path / "object").mkdir()
    assert _init_path("object") == shipped_model("object")
    ckpt = tmp_path / "object" / "model.safetensors"  # a folder that holds a model is that model
    ckpt.write_bytes(b"")
    assert _init_path("object") == Path("object")
