"""A full disk under the store's snapshot/WAL directory (docs/failures.md, "Faults"): a small tmpfs is filled up.
The store refuses to acknowledge what it cannot log, names the path and the free space, leaves no torn log
record or temporary snapshot behind, and a store started on the directory once space is back holds exactly
the acknowledged learns; a whole run fails with that message and `--resume` completes it. Needs root to mount
the tmpfs (skipped, with the reason, otherwise)."""

from __future__ import annotations

import csv
import errno
import os
import subprocess
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from helpers import falconet
from test_replica import N_ACTIONS, PARAMS, Follower, _batch, _learns
from test_two_hosts import REPO

from policy_store import service
from policy_store.field import CognitiveField
from policy_store.wal import log_files, read_log, write_atomic
from wire import Keys

SIZE = "256k"
RUN_ROOM = 32 * 1024  # bytes the whole-run test leaves free on the tmpfs


def _mount_tmpfs(directory: Path) -> None:
    """A SIZE tmpfs on `directory`; skips where it cannot be mounted."""
    if os.geteuid() != 0:
        pytest.skip("mounting a tmpfs to fill up needs root")
    directory.mkdir(parents=True, exist_ok=True)
    r = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", f"size={SIZE}", "tmpfs", str(directory)], capture_output=True, text=True
    )
    if r.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs: {r.stderr.strip()}")


@pytest.fixture
def small_disk(tmp_path: Path) -> Iterator[Path]:
    """A directory on a tmpfs of SIZE, unmounted afterwards."""
    disk = tmp_path / "disk"
    _mount_tmpfs(disk)
    try:
        yield disk
    finally:
        subprocess.run(["umount", "-l", str(disk)], capture_output=True)


def fill(directory: Path, leave: int = 0) -> Path:
    """A file that takes every free byte of `directory`'s file system but about `leave` bytes; returns it."""
    filler = directory / "filler"
    with open(filler, "wb", buffering=0) as fh:
        if leave:
            st = os.statvfs(directory)
            fh.write(b"\0" * max(0, st.f_bavail * st.f_frsize - leave))
            return filler
        for size in (65536, 4096, 512, 64, 1):
            try:
                while True:
                    fh.write(b"\0" * size)
            except OSError as exc:
                assert exc.errno == errno.ENOSPC, exc
    return filler


def _no_torn_or_temporary_file(directory: Path) -> None:
    assert not [p.name for p in directory.iterdir() if p.name.endswith(".tmp")]
    for generation, path in log_files(directory):
        assert read_log(path, generation).torn is None, path


def test_a_full_disk_refuses_what_it_cannot_log_and_keeps_every_acknowledged_learn(small_disk):
    keys = Keys("diskfull")
    snapshots = small_disk / "snapshots"
    old = small_disk / "kept.field"  # a file that a snapshot replaces once the disk is full
    old.write_bytes(b"x")
    store = service.PolicyStore(keys, {"a": "shared"}, PARAMS, snapshots, snapshot_interval=3600, fresh=True)
    follower = Follower()  # the deltas are the acknowledgements
    store._publish = follower
    rng = np.random.default_rng(3)
    learns = _learns(rng, 4000)
    filler, sent = None, 0
    while not store.wal_error:
        assert sent < len(learns), "the disk never filled up"
        store.handle([_batch(keys, "a", "a.1", sent + 1, learns[sent : sent + 4])])
        sent += 4
        if filler is None and sent >= 40:
            filler = fill(small_disk)
    assert filler is not None
    acknowledged = follower.applied["a.1"]
    assert 40 <= acknowledged < sent  # the batch that could not be logged published no delta
    wal = store._wal
    assert wal is not None
    assert str(wal.path) in store.wal_error and "No space left on device" in store.wal_error
    assert f"free of 256.0 KiB on the file system of {snapshots}" in store.wal_error, store.wal_error
    store.close()  # its final snapshot cannot be written either: logged, nothing half written is left
    _no_torn_or_temporary_file(snapshots)
    # a snapshot that cannot be written leaves the old file whole and names the path and the free space
    with pytest.raises(OSError, match=r"No space left on device; .* free of 256\.0 KiB.*kept\.field"):
        write_atomic(old, b"y" * 300_000)
    assert old.read_bytes() == b"x"
    _no_torn_or_temporary_file(small_disk)
    # space back: a store started on the directory has exactly the acknowledged learns
    filler.unlink()
    again = service.PolicyStore(keys, {"a": "shared"}, PARAMS, snapshots)
    reference = CognitiveField(2 * 3, N_ACTIONS, PARAMS)
    for m in learns[:acknowledged]:
        reference.learn(m.state, m.action, m.q)
    assert again.applied == {"a.1": acknowledged}
    assert again.fields["shared"].to_bytes() == reference.to_bytes()
    again.close()


@pytest.mark.integration
@pytest.mark.slow
@pytest.mark.timeout(180)
def test_a_run_whose_store_disk_fills_up_fails_clearly_and_resumes_once_space_is_back(tmp_path):
    out = tmp_path / "out"
    _mount_tmpfs(out / "snapshots")
    try:
        command = ("run", "echo", "--option", "n_agents=2", "--trials", "60", "--run", "disk")
        # room for the first trials' log records (a few KiB each) but not for the run's 1,200 learns
        filler = fill(out / "snapshots", leave=RUN_ROOM)
        launcher = subprocess.run(
            falconet(*command, "--out", str(out)),
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
            text=True,
            timeout=120,
            cwd=REPO,
        )
        err = launcher.stderr
        assert launcher.returncode == 1, err
        snapshots = out / "snapshots" / "disk-s0"
        assert "store" in err and "No space left on device" in err, err
        assert f"on the file system of {snapshots}" in err, err
        _no_torn_or_temporary_file(snapshots)
        rows = (out / "logs" / "disk-s0" / "rows.jsonl").read_text().splitlines()
        assert 1 <= len(rows) < 60
        filler.unlink()  # space is back
        resumed = subprocess.run(
            falconet(*command, "--resume", str(out)), capture_output=True, text=True, timeout=120, cwd=REPO
        )
        assert resumed.returncode == 0, resumed.stderr
        with open(out / "trials.csv", newline="") as fh:
            assert [int(r["trial"]) for r in csv.DictReader(fh)] == list(range(1, 61))
        assert "replayed" in (out / "logs" / "disk-s0" / "store.log").read_text()
    finally:
        subprocess.run(["umount", "-l", str(out / "snapshots")], capture_output=True)
