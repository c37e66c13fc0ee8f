"""Interruption, resume, determinism and concurrent writers, with real processes on a tiny synth scene.

`localize --oracle-matches` runs prep-gs, matches made from the ground truth, pnp and GS-CPR refine (no
trained model needed; about 5 s for 40 queries here), so every batch stage and its checkpoints are exercised.
"""
import os
import signal
import subprocess
import sys
import time

import h5py
import pytest

from stages.artifacts import OutputLock, query_names

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def scene40(tmp_path_factory):
    """The tiny synth preset with 40 test views (160x120), made once for this module."""
    from stages import synth

    out = tmp_path_factory.mktemp("scene40")
    synth.run(synth.preset("tiny", num_test=40), out)
    return out


def _localize_args(scene, out):
    return [sys.executable, "-m", "gsvisloc_cli", "localize", "--scene", str(scene / "scene.ply"),
            "--queries", str(scene / "queries_with_intrinsics.txt"), "--images", str(scene / "images"),
            "--gt", str(scene / "gt_test.txt"), "--oracle-matches", "-o", str(out), "--refine-iterations", "2", "-q"]


def _run(args, timeout=300):
    return subprocess.run(args, capture_output=True, text=True, timeout=timeout)


@pytest.fixture(scope="module")
def reference(scene40, tmp_path_factory):
    """An unbroken run: its poses.txt is what every interrupted and resumed run must reproduce."""
    out = tmp_path_factory.mktemp("reference") / "out"
    r = _run(_localize_args(scene40, out))
    assert r.returncode == 0, r.stderr
    return out


def _count(path) -> int:
    """Queries in a (complete, atomically replaced) batch artifact; -1 while it does not exist."""
    try:
        with h5py.File(path, "r") as f:
            return len(query_names(f))
    except (OSError, KeyError):
        return -1


def _default_sigint():
    """A child started from a shell's background job inherits SIGINT ignored, and Python then installs no
    KeyboardInterrupt handler: restore the default so that the child behaves as under a terminal."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def _run_until(args, artifact, at_least: int, sig: int, timeout: float = 120.0) -> tuple[subprocess.Popen, int, str]:
    """Start ``args``; once ``artifact`` holds ``at_least`` queries (the run is in the middle of that stage),
    send ``sig``. Returns the finished process, the count seen when the signal was sent, and its stderr."""
    proc = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            preexec_fn=_default_sigint)
    end = time.monotonic() + timeout
    try:
        while time.monotonic() < end:
            n = _count(artifact)
            if n >= at_least:
                break
            assert proc.poll() is None, f"finished before the signal: {proc.communicate()[1]}"
            time.sleep(0.02)
        assert proc.poll() is None, "finished before the signal: make the run longer"
        proc.send_signal(sig)
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    return proc, n, err


def _lines_by_name(poses_txt):
    """hloc lines (and '# name: reason' comments of failures) keyed by query name."""
    out = {}
    for line in poses_txt.read_text().splitlines():
        name = line[2:].split(":")[0] if line.startswith("# ") else line.split()[0]
        assert name not in out, f"{name} written twice"
        out[name] = line
    return out


def _no_temp_files(folder):
    return [p.name for p in folder.iterdir() if ".tmp-" in p.name]


def test_sigkill_twice_then_resume_equals_unbroken_run(scene40, reference, tmp_path):
    out = tmp_path / "out"
    args = _localize_args(scene40, out)
    # killed in the middle of the oracle matches (first checkpoint written), then in the middle of refine
    p1, seen1, _ = _run_until(args, out / "matches.h5", 16, signal.SIGKILL)
    assert p1.returncode == -signal.SIGKILL and 16 <= seen1 < 40
    assert 16 <= _count(out / "matches.h5") < 40 and not (out / "poses.h5").exists()
    p2, _, _ = _run_until(args, out / "refined.h5", 4, signal.SIGKILL)
    assert p2.returncode == -signal.SIGKILL and _count(out / "matches.h5") == 40
    assert 4 <= _count(out / "refined.h5") < 40
    r = _run(args)
    assert r.returncode == 0, r.stderr
    with h5py.File(out / "refined.h5") as f:
        names = query_names(f)
    assert names == sorted(set(names)) and len(names) == 40  # every query, once
    assert set(_lines_by_name(out / "poses.txt")) == set(names)
    # byte-identical to the unbroken run, for the PnP poses and the refined ones
    assert (out / "poses_pnp.txt").read_bytes() == (reference / "poses_pnp.txt").read_bytes()
    assert (out / "poses.txt").read_bytes() == (reference / "poses.txt").read_bytes()
    assert not _no_temp_files(out)  # the killed writers' temporary files were cleaned up
    assert not list(out.glob(".*.lock"))  # and their stale locks taken over and released


@pytest.mark.parametrize("sig,code,word", [(signal.SIGINT, 130, "interrupted"),
                                           (signal.SIGTERM, 143, "terminated")])
def test_sigint_sigterm_stop_cleanly_and_keep_finished(scene40, reference, tmp_path, sig, code, word):
    out = tmp_path / "out"
    args = _localize_args(scene40, out)
    proc, seen, stderr = _run_until(args, out / "refined.h5", 4, sig)
    err = stderr.strip().splitlines()
    assert proc.returncode == code, stderr
    assert len(err) == 1 and err[0].startswith(f"gsvisloc localize: error: {word}") and "rerun" in err[0]
    kept = _count(out / "refined.h5")
    assert seen <= kept < 40  # what finished is kept (the pending queries are written on the way out)
    assert not _no_temp_files(out) and not list(out.glob(".*.lock"))
    r = _run(args)
    assert r.returncode == 0, r.stderr
    assert (out / "poses.txt").read_bytes() == (reference / "poses.txt").read_bytes()


def test_two_runs_byte_identical(scene40, reference, tmp_path):
    """Same inputs, seed and device: byte-identical poses.txt (and the same localized count)."""
    r = _run(_localize_args(scene40, tmp_path / "again"))
    assert r.returncode == 0, r.stderr
    text = (tmp_path / "again" / "poses.txt").read_bytes()
    assert text == (reference / "poses.txt").read_bytes()
    assert text.count(b"\n") == 40 and sum(1 for ln in text.splitlines() if not ln.startswith(b"#")) >= 20


def test_two_processes_different_outputs_do_not_interfere(scene40, reference, tmp_path):
    procs = [subprocess.Popen(_localize_args(scene40, tmp_path / f"out{i}"), stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True) for i in range(2)]
    for p in procs:
        _, err = p.communicate(timeout=300)
        assert p.returncode == 0, err
    for i in range(2):
        assert (tmp_path / f"out{i}" / "poses.txt").read_bytes() == (reference / "poses.txt").read_bytes()


HOLD_LOCK = """
import sys, time
from stages.artifacts import OutputLock
OutputLock(sys.argv[1]).acquire()
print("locked", flush=True)
time.sleep(120)
"""


def test_second_writer_refused_and_stale_lock_taken_over(reference, tmp_path):
    out = tmp_path / "poses.h5"
    pnp = [sys.executable, "-m", "gsvisloc_cli", "pnp", str(reference / "matches.h5"), "-o", str(out)]
    holder = subprocess.Popen([sys.executable, "-c", HOLD_LOCK, str(out)], stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "locked"
        r = _run(pnp)
        assert r.returncode == 2, r.stderr
        line, = r.stderr.strip().splitlines()
        assert str(out) in line and f"is being written by process {holder.pid}" in line and ".poses.h5.lock" in line
        assert not out.exists()
    finally:
        holder.kill()  # SIGKILL: the lock file stays behind, with the dead holder's record
        holder.wait()
    assert (tmp_path / ".poses.h5.lock").exists()
    r = _run(pnp)
    assert r.returncode == 0, r.stderr
    assert f"warning: {out}: took over the stale lock of process {holder.pid}" in r.stderr
    assert not (tmp_path / ".poses.h5.lock").exists() and _count(out) == 40


def test_lock_in_process(tmp_path):
    """The lock itself: exclusive, released on exit, a dead holder's record is reported as stale."""
    from stages.errors import InputError

    target = tmp_path / "m.h5"
    with OutputLock(target) as held:
        assert held.held and str(os.getpid()) in (tmp_path / ".m.h5.lock").read_text()
        with pytest.raises(InputError, match=f"is being written by process {os.getpid()}"):
            OutputLock(target).acquire()  # a second open file description: refused, also in one process
    assert not (tmp_path / ".m.h5.lock").exists()
    (tmp_path / ".m.h5.lock").write_text('{"pid": 999999999, "host": "h", "since": "then", "command": "x"}')
    with pytest.warns(UserWarning, match="stale lock of process 999999999"):
        lock = OutputLock(target).acquire()
    assert lock.stale_owner["pid"] == 999999999
    lock.release()
