"""Portrait captures (issue 48, point 6): the recipe's training size follows the training views' orientation, the
model records it, and match / localize query the model at it."""
import json

import h5py
import pytest
from typer.testing import CliRunner

from gsvisloc_cli.app import app

runner = CliRunner()


@pytest.fixture(scope="module")
def portrait_synth(tmp_path_factory):
    """The tiny synth scene turned portrait: 4 train + 2 test views at 120x160 (f = 131.25)."""
    from stages import synth

    out = tmp_path_factory.mktemp("portrait")
    synth.run(synth.preset("tiny", width=120, height=160), out)
    return out


def test_the_recipes_size_is_transposed_for_portrait_views_only(portrait_synth, tiny_synth):
    from gsvisloc_cli.cmd_train import _recipe_size
    from stages.data.scenes import view_orientations
    from stages.training.config import portrait_majority, recipe_image_size

    assert view_orientations([portrait_synth]) == (4, 0) and view_orientations([tiny_synth]) == (0, 4)
    assert recipe_image_size("cpu", "grid", portrait=True) == (192, 256)
    assert recipe_image_size("cpu", "adaptive", portrait=True) == (240, 320)
    assert recipe_image_size("paper", "grid", portrait=True) is None  # the model preset's (480x480)
    # mixed orientations: the majority's; a tie (or square views only) keeps the landscape size
    assert portrait_majority(3, 1) and not portrait_majority(1, 3) and not portrait_majority(2, 2)
    assert not portrait_majority(0, 0)

    w, h, line = _recipe_size("cpu", None, {}, None, (None, None), [portrait_synth])
    assert (w, h) == (192, 256) and "turned portrait: 4 of 4 training views are portrait" in line
    w, h, line = _recipe_size("cpu", None, {}, None, (None, None), [tiny_synth])
    assert (w, h) == (256, 192) and "portrait" not in line
    w, h, line = _recipe_size("cpu", None, {}, None, (None, None), [tiny_synth, portrait_synth])  # a tie
    assert (w, h) == (256, 192) and "landscape: 4 of 8 training views are portrait" in line
    assert _recipe_size("cpu", None, {}, None, (None, None), [portrait_synth, portrait_synth, tiny_synth])[:2] == \
        (192, 256)
    # told a size, or resumed: the orientation does not enter
    assert _recipe_size("cpu", None, {}, None, (160, 120), [portrait_synth]) is None
    assert _recipe_size("cpu", None, {}, {"image_width": 256, "image_height": 192}, (None, None),
                        [portrait_synth])[:2] == (256, 192)


def test_a_portrait_capture_trains_portrait_and_matches_at_the_models_size(portrait_synth, tmp_path):
    run = tmp_path / "run"
    r = runner.invoke(app, ["train", "--scenes", str(portrait_synth), "-o", str(run), "--minutes", "0",
                            "--init-from", "none", "--set", "num_points=150", "--set", "num_gaussians=2000"])
    assert r.exit_code == 0, r.output
    assert "training at 192x256" in r.output
    meta = json.loads((run / "last.json").read_text())
    assert (meta["model"]["image_width"], meta["model"]["image_height"]) == (192, 256)
    query = ["match", "--scene", str(portrait_synth / "scene.ply"), "--query",
             str(portrait_synth / "images" / "test" / "000.png"), "--camera", "PINHOLE 120 160 131.25 131.25 60 80",
             "-m", str(run / "last.safetensors"), "--threshold", "0", "--scene-samples", "1", "-q"]
    for size, flags in (((192, 256), []), ((256, 192), ["--image-size", "256x192"])):  # the model's, then landscape
        out = tmp_path / f"m{size[0]}.h5"
        r = runner.invoke(app, [*query, "-o", str(out), *flags])
        assert r.exit_code == 0, r.output
        with h5py.File(out) as f:
            cfg = json.loads(f.attrs["config"])
            assert (cfg["image_width"] or cfg["model"]["image_width"],
                    cfg["image_height"] or cfg["model"]["image_height"]) == size
            kp = f["000.png"]["keypoints"][()]
        assert len(kp) > 0
        assert (kp >= 0).all() and (kp[:, 0] <= 120).all() and (kp[:, 1] <= 160).all()
