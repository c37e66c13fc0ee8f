import json
import os

import h5py
import numpy as np
import pytest

from stages.artifacts import (ArtifactError, atomic_path, is_up_to_date, open_h5, query_group, query_names,
                              read_meta, sha256_file, write_h5)
from stages.artifacts import hashcache


def _write(path, fmt="matches", scene_id="abc", fill=None, **kw):
    return write_h5(path, fmt, config={"a": 1}, inputs={"x": {"path": "/p", "sha256": "s"}}, scene_id=scene_id,
                    fill=fill or (lambda f: None), **kw)


def test_root_attributes(tmp_path):
    p = _write(tmp_path / "m.h5", model_id="m1")
    with open_h5(p, "matches") as f:
        meta = read_meta(f)
    assert meta["format"] == "matches" and meta["schema_version"] == 1 and meta["scene_id"] == "abc"
    assert meta["config"] == {"a": 1} and meta["inputs"]["x"]["sha256"] == "s" and meta["model_id"] == "m1"
    assert meta["gsvisloc_version"]


def test_atomic_write_leaves_nothing_on_failure(tmp_path):
    def boom(f):
        f.create_dataset("x", data=np.zeros(3))
        raise RuntimeError("killed")

    with pytest.raises(RuntimeError):
        _write(tmp_path / "m.h5", fill=boom)
    assert list(tmp_path.iterdir()) == []
    # an existing file survives a failed rewrite untouched
    _write(tmp_path / "m.h5", scene_id="old")
    with pytest.raises(RuntimeError):
        _write(tmp_path / "m.h5", scene_id="new", fill=boom)
    assert h5py.File(tmp_path / "m.h5").attrs["scene_id"] == "old"
    assert [p.name for p in tmp_path.iterdir()] == ["m.h5"]


def test_stale_temp_of_dead_writer_removed(tmp_path):
    stale = tmp_path / ".out.txt.tmp-999999999-abcd"  # pid that cannot exist
    stale.write_text("half")
    live = tmp_path / f".out.txt.tmp-{os.getppid()}-abcd"  # a live process's file is left alone
    live.write_text("busy")
    with atomic_path(tmp_path / "out.txt") as tmp:
        tmp.write_text("done")
    assert not stale.exists() and live.exists() and (tmp_path / "out.txt").read_text() == "done"


def test_validation_one_line_errors(tmp_path):
    (tmp_path / "junk.h5").write_text("junk")
    with pytest.raises(ArtifactError, match="not an HDF5 file"):
        open_h5(tmp_path / "junk.h5", "matches")
    with pytest.raises(ArtifactError, match="no such matches file"):
        open_h5(tmp_path / "none.h5", "matches")
    p = _write(tmp_path / "m.h5")
    with pytest.raises(ArtifactError, match="is a matches file, expected format 'poses'"):
        open_h5(p, "poses")
    with pytest.raises(ArtifactError, match="scene_id .* does not match"):
        open_h5(p, "matches", scene_id="zzz")
    s = _write(tmp_path / "s.h5", fmt="scene", fill=lambda f: f.create_dataset("gaussians/means", data=np.zeros((1, 3))))
    with pytest.raises(ArtifactError, match="missing datasets gaussians/quats_wxyz"):
        open_h5(s, "scene")
    with h5py.File(tmp_path / "v.h5", "w") as f:
        f.attrs.update(format="matches", schema_version=99, config="{}", inputs="{}", scene_id="a")
    with pytest.raises(ArtifactError, match="schema_version 99 is not supported") as e:
        open_h5(tmp_path / "v.h5", "matches")
    assert "\n" not in str(e.value) and str(tmp_path / "v.h5") in str(e.value)


def test_query_groups_nested(tmp_path):
    def fill(f):
        for name in ["seq-01/frame-000001.color.png", "seq-01/frame-000000.color.png", "b.jpg"]:
            g = query_group(f, name)
            g.create_dataset("keypoints", data=np.zeros((2, 2), np.float32))

    p = _write(tmp_path / "m.h5", fill=fill)
    with open_h5(p, "matches") as f:
        assert query_names(f) == ["b.jpg", "seq-01/frame-000000.color.png", "seq-01/frame-000001.color.png"]
        assert isinstance(f["seq-01"], h5py.Group) and "keypoints" in f["seq-01/frame-000000.color.png"]
    with pytest.raises(Exception, match="without whitespace"):
        _write(tmp_path / "n.h5", fill=lambda f: query_group(f, "a b.png"))


def test_up_to_date_ignores_paths_not_hashes(tmp_path):
    p = _write(tmp_path / "m.h5")
    assert is_up_to_date(p, "matches", {"a": 1}, {"x": {"path": "/elsewhere", "sha256": "s"}})
    with pytest.raises(Exception, match="--overwrite"):
        is_up_to_date(p, "matches", {"a": 1}, {"x": {"path": "/p", "sha256": "t"}})
    assert not is_up_to_date(tmp_path / "none.h5", "matches", {}, {})


def test_hash_cache_reused_and_invalidated(tmp_path, monkeypatch):
    import hashlib

    monkeypatch.setattr(hashcache, "MIN_BYTES", 0)
    f = tmp_path / "big.bin"
    f.write_bytes(b"a" * 1000)
    assert sha256_file(f) == hashlib.sha256(b"a" * 1000).hexdigest()
    entries = json.loads(hashcache.cache_file().read_text())
    assert list(entries.values()) == [hashlib.sha256(b"a" * 1000).hexdigest()]
    # a cached entry is used while the file is unchanged ...
    key = next(iter(entries))
    hashcache.cache_file().write_text(json.dumps({key: "cached"}))
    assert sha256_file(f) == "cached"
    # ... and not once it has been written (same size, even with the old mtime put back)
    st = f.stat()
    f.write_bytes(b"b" * 1000)
    os.utime(f, ns=(st.st_atime_ns, st.st_mtime_ns))
    assert sha256_file(f) == hashlib.sha256(b"b" * 1000).hexdigest()
    monkeypatch.setenv("GSVISLOC_CACHE_DIR", "off")
    assert hashcache.cache_file() is None and sha256_file(f) == hashlib.sha256(b"b" * 1000).hexdigest()


def test_blake3_scene_digest_known_vector_and_cache_per_algorithm(tmp_path, monkeypatch):
    # BLAKE3's published digest of the empty input
    empty = tmp_path / "empty.ply"
    empty.write_bytes(b"")
    assert hashcache.scene_digest(empty) == "blake3:af1349b9f5f9a1a6a0404dea36dcc9499bcb25c9adc112b7cc9a93cae41f3262"
    assert hashcache.id_algorithm("blake3:00") == "blake3" and hashcache.id_algorithm("ab" * 32) == "sha256"
    monkeypatch.setattr(hashcache, "MIN_BYTES", 0)
    f = tmp_path / "big.bin"
    f.write_bytes(bytes(range(256)) * 4000)
    b3, sha = hashcache.scene_digest(f), hashcache.scene_digest(f, "sha256")
    # each algorithm has its own cache file: a sha256 entry is never returned as a BLAKE3 id
    assert json.loads(hashcache.cache_file("blake3").read_text()) != json.loads(hashcache.cache_file("sha256").read_text())
    assert b3 == "blake3:" + json.loads(hashcache.cache_file("blake3").read_text()).popitem()[1]
    assert sha == json.loads(hashcache.cache_file("sha256").read_text()).popitem()[1] != b3[7:]
