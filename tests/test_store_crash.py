"""Integration: kill -9 of the policy store mid-run loses no acknowledged learn (policy_store.service,
Persistence; policy_store.wal).

A real router in this process and a real `python -m policy_store` with a snapshot directory and a short
snapshot interval. Two clients (RemoteField) predict and learn in their own threads: agent `a` sends its learns
inside its predicts, agent `b` puts them as standalone learns (acknowledged by its next predict's reply); each
records which learns were acknowledged. The store is frozen (SIGSTOP) until its log shows a snapshot was taken
during the run and learns were logged after it, then killed with SIGKILL while the clients' requests are in
flight; a new store on the same directory must hold exactly the weights of a local CognitiveField fed every
acknowledged learn (plus, at most, a prefix of the unacknowledged ones that had reached the log). No sleeps:
waits are on a condition, liveliness tokens and process exits, all bounded.
"""

from __future__ import annotations

import contextlib
import os
import re
import signal
import subprocess
import threading
import time

import numpy as np
import pytest
from helpers import store_args, wait_tokens

from policy_store import wal
from policy_store.client import RemoteField, RemoteFieldError, fetch_stats
from policy_store.field import CognitiveField
from policy_store.params import FieldParams
from wire import Keys, Membership

pytestmark = [pytest.mark.integration, pytest.mark.timeout(120)]

PARAMS = FieldParams(rho=(0.5, 0.2, 0.5))
STATE_DIM, N_ACTIONS = 6, 3


class Client(threading.Thread):
    """Predict, then learn on the state predicted, until the store stops answering (the predict that fails
    took the deferred learns with it, so none is left behind in the RemoteField)."""

    def __init__(self, session, keys: Keys, agent: str, defer: bool, seed: int, progress: threading.Condition):
        super().__init__(name=f"client-{agent}", daemon=True)
        self.agent, self.progress = agent, progress
        self.field = RemoteField(session, keys, agent, N_ACTIONS, timeout=5.0, defer_learns=defer)
        self.rng = np.random.default_rng(seed)
        self.acked: list[tuple[np.ndarray, int, float]] = []  # acknowledged learns, in order
        self.unacked: list[tuple[np.ndarray, int, float]] = []  # sent since the last acknowledgement
        self.error: RemoteFieldError | None = None

    def run(self) -> None:
        try:
            while True:
                state = self.rng.random(STATE_DIM)
                self.field.predict(state)  # its reply acknowledges every learn sent before it
                with self.progress:
                    self.acked += self.unacked
                    self.unacked = []
                    self.progress.notify_all()
                learn = (state, int(self.rng.integers(N_ACTIONS)), float(self.rng.random()))
                self.unacked.append(learn)
                self.field.learn(*learn)
        except RemoteFieldError as exc:
            self.error = exc
        finally:
            with self.progress:
                self.progress.notify_all()


def _newest_log_batches(snap) -> tuple[int, int]:
    """(generation, complete writes after its header) of the newest log file; the store is stopped."""
    files = wal.log_files(snap)
    if not files:
        return 0, 0
    gen, path = files[-1]
    frames, _torn = wal.read_frames(path.read_bytes(), path, len(wal.MAGIC))
    return gen, max(0, len(frames) - 1)


def _matching(acked: list, unacked: list, restored: CognitiveField) -> CognitiveField | None:
    """The local field fed `acked` plus the shortest prefix of `unacked` that equals `restored` (None: none)."""
    local = CognitiveField(STATE_DIM, N_ACTIONS, PARAMS)
    for learn in acked:
        local.learn(*learn)
    for k in range(len(unacked) + 1):
        if local.n_nodes == restored.n_nodes and all(
            np.array_equal(x, y) for x, y in zip(local.templates(), restored.templates())
        ):
            return local
        if k < len(unacked):
            local.learn(*unacked[k])
    return None


def test_kill_9_mid_run_keeps_every_acknowledged_learn(router, procs, tmp_path):
    run, snap = "crash", tmp_path / "snap"
    keys = Keys(run)
    s = router.session
    args = store_args(
        "a,b", PARAMS, "--sharing", "individual", "--snapshot-dir", str(snap), "--snapshot-interval", "0.3"
    )
    store = procs.start("store1", "policy_store", *args, "--inline-max-nodes", "0", run=run)  # all via the worker
    wait_tokens(s, [keys.alive_store])
    progress = threading.Condition()
    clients = [Client(s, keys, "a", True, 1, progress), Client(s, keys, "b", False, 2, progress)]
    for c in clients:
        c.start()
    deadline = time.monotonic() + 60
    target = 200
    while True:  # freeze the store when both clients have progressed; kill it once its log is as wanted
        with progress:
            assert progress.wait_for(
                lambda: all(len(c.acked) >= target for c in clients) or any(c.error for c in clients),
                deadline - time.monotonic(),
            ), "no progress"
        assert not any(c.error for c in clients), [c.error for c in clients]
        store.send_signal(signal.SIGSTOP)
        generation, batches = _newest_log_batches(snap)
        if generation >= 2 and batches >= 20:  # a snapshot was taken mid-run, and learns were logged after it
            break
        store.send_signal(signal.SIGCONT)
        target = max(len(c.acked) for c in clients) + 20
    store.send_signal(signal.SIGKILL)
    assert store.wait(10) == -signal.SIGKILL
    for c in clients:
        c.join(15)
        assert not c.is_alive() and c.error is not None
    members = Membership(s, keys.alive_store)
    assert not members.wait_gone([keys.alive_store], 10)
    assert (snap / "a.field").exists() and wal.log_files(snap)  # the crash left a snapshot and a log behind

    again = procs.start("store2", "policy_store", *args, run=run)
    assert not members.wait_for([keys.alive_store], 30), again.log()
    members.close()
    # The token can be seen before the log line is readable under load; the line is written before the
    # token is declared, so wait (bounded) for it, watching that the store stays up.
    deadline = time.monotonic() + 30
    while not (found := re.search(r"replayed (\d+) learn", again.log())) and time.monotonic() < deadline:
        with contextlib.suppress(subprocess.TimeoutExpired):
            again.wait(timeout=0.05)
            break  # it exited: the assertion below shows its log
    assert found, again.log() + "\n--- the killed store:\n" + store.log() + "\n" + str(sorted(os.listdir(snap)))
    replayed = int(found.group(1))
    assert replayed >= 20, again.log()  # the learns after the last snapshot came from the log
    locals_ = {}
    for c in clients:  # the restart's own snapshot holds the recovered field
        restored = CognitiveField.from_bytes((snap / f"{c.agent}.field").read_bytes())
        assert len(c.acked) >= 200 and restored.n_nodes > 20
        local = _matching(c.acked, c.unacked, restored)
        assert local is not None, (
            f"{c.agent}: the restarted store's field ({restored.n_nodes} nodes) is not "
            f"the {len(c.acked)} acknowledged learns plus a prefix of the "
            f"{len(c.unacked)} unacknowledged ones"
        )
        locals_[c.agent] = local
    assert fetch_stats(s, keys).fields == {name: f.n_nodes for name, f in locals_.items()}
    rng = np.random.default_rng(3)
    for agent, local in locals_.items():  # a new client, and the one from before the crash, are served again
        for field in (RemoteField(s, keys, agent, N_ACTIONS), next(c.field for c in clients if c.agent == agent)):
            state = rng.random(STATE_DIM)
            assert np.array_equal(field.predict(state), local.predict(state))
    again.send_signal(signal.SIGTERM)
    assert again.wait(20) == 0, again.log()
    assert sorted(p.name for p in snap.iterdir()) == ["a.field", "b.field"]  # clean stop: no log left
    for agent, local in locals_.items():
        final = CognitiveField.from_bytes((snap / f"{agent}.field").read_bytes())
        assert all(np.array_equal(x, y) for x, y in zip(final.templates(), local.templates()))
