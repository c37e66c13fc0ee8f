"""Shared fixtures. Real data lives in ../shared/data beside the checkout; tests that need it skip without it."""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
SHARED_DATA = Path(os.environ.get("GSVISLOC_SHARED_DATA", ROOT.parent / "shared" / "data"))
GUITAR = SHARED_DATA / "real-3dgs" / "guitar" / "guitar.ply"
SH3_FIXTURE = SHARED_DATA / "real-3dgs" / "sh3-fixture" / "point_cloud_iter7000.ply"


def need(path: Path) -> Path:
    if not path.exists():
        pytest.skip(f"real data not found: {path}")
    return path


@pytest.fixture(autouse=True)
def _private_hash_cache(tmp_path_factory, monkeypatch):
    """Every test gets its own sha256 cache, so that no test reads another's (or the user's) entries."""
    monkeypatch.setenv("GSVISLOC_CACHE_DIR", str(tmp_path_factory.mktemp("hashcache")))


@pytest.fixture(autouse=True)
def _fresh_match_cache():
    """No test takes another's encodings, alignments, matches, SIFT features or 3DGS from the in-process caches (a
    test may patch the network or OpenCV, or rewrite a file, between two calls with the same inputs)."""
    from stages import match
    from stages.gaussians import clear_shared
    from stages.matchers import sift

    match.ALIGNED.clear()
    sift.QUERY_FEATURES.clear()
    clear_shared()


@pytest.fixture
def rng():
    return np.random.default_rng(1234)


@pytest.fixture(scope="session")
def small_room(tmp_path_factory):
    """A synthetic room at 320x240 with 30K Gaussians, 2 train + 4 test views (made once per session)."""
    from stages import synth

    out = tmp_path_factory.mktemp("small_room")
    cfg = synth.preset("default", num_gaussians=30_000, num_train=2, num_test=4, width=320, height=240,
                       focal=262.5, max_track_points=500)
    synth.run(cfg, out)
    return out


def _tiny_model_config():
    from stages.nets.config import preset

    return preset("cpu").with_(num_gaussians=2000, num_points=200, kp_dims=(32, 64, 64), kp_groups=4, coarse_dim=64,
                               fine_dim=32, attn_pairs=1, image_width=160, image_height=120)


TINY = _tiny_model_config()  # a model small enough to train a few steps in a test


@pytest.fixture(scope="session")
def tiny_synth(tmp_path_factory):
    """`gsvisloc synth --tiny` (4 train + 2 test views at 160x120), made once per session; do not write into it."""
    from stages import synth

    out = tmp_path_factory.mktemp("tiny")
    synth.run(synth.preset("tiny"), out)
    return out
