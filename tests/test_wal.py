"""Unit tests of the policy store's write-ahead log (policy_store.wal) and of the store's recovery from it.

Framing (round trip, torn tail at every cut, corrupt frames named by file and offset), and PolicyStore driven
through `handle` without Zenoh: a store dropped without closing (a crash) and started again on the same
directory has exactly the weights of a local CognitiveField fed the same learns, also when the crash falls
between any two steps of a snapshot.
"""

from __future__ import annotations

import logging

import msgpack
import numpy as np
import pytest
from helpers import FakeQuery

from policy_store import service, wal
from policy_store.field import CognitiveField
from policy_store.params import FieldParams
from wire import ErrorReply, Keys, Learn, PredictReply, PredictRequest

KEYS = Keys("wal")
PARAMS = FieldParams(rho=(0.6, 0.2, 0.5))
MAPPING = {"a": "fa", "b": "fb"}


class Driver:
    """Sends predicts (with the agent's deferred learns) and standalone learns to a store, and feeds the same
    learns, in the same order, to local reference fields."""

    def __init__(self, seed: int = 0) -> None:
        self.rng = np.random.default_rng(seed)
        self.local = {name: CognitiveField(6, 3, PARAMS) for name in MAPPING.values()}

    def learns(self, agent: str, n: int) -> list[Learn]:
        msgs = [Learn(self.rng.random(6), 3, int(self.rng.integers(3)), float(self.rng.random())) for _ in range(n)]
        for m in msgs:
            self.local[MAPPING[agent]].learn(m.state, m.action, m.q)
        return msgs

    def predict(self, agent: str, n_learns: int = 1) -> tuple:
        req = PredictRequest(self.rng.random(6), 3, self.learns(agent, n_learns))
        return service._PREDICT, FakeQuery(KEYS.predict(agent), req.encode())

    def put(self, agent: str) -> tuple:
        return service._LEARN, KEYS.learn(agent), self.learns(agent, 1)[0].encode()

    def check(self, store: service.PolicyStore) -> None:
        for name, local in self.local.items():
            field = store.fields.get(name)
            if local.n_nodes == 0 and field is None:
                continue
            assert field is not None and field.n_nodes == local.n_nodes, (name, store.node_counts())
            for mine, theirs in zip(field.templates(), local.templates()):
                assert np.array_equal(mine, theirs), name


def _store(directory, **kw) -> service.PolicyStore:
    return service.PolicyStore(KEYS, MAPPING, PARAMS, snapshot_dir=directory, snapshot_interval=1e9, **kw)


def _run(store: service.PolicyStore, driver: Driver, batches: int) -> None:
    """Batches of mixed requests for both agents; every predict gets an ok reply."""
    for i in range(batches):
        batch = [driver.predict("a", 1 + i % 3), driver.put("b"), driver.predict("b", 0), driver.put("a")]
        store.handle(batch)
        assert all(item[1].replies[0][0] == "ok" for item in batch if item[0] == service._PREDICT)


def _frames(path) -> list[tuple[int, bytes]]:
    frames, torn = wal.read_frames(path.read_bytes(), path, len(wal.MAGIC))
    assert torn is None
    return frames


# ---------------------------------------------------------------------------------------------- framing


def test_frames_round_trip_and_every_cut_of_the_last_one_is_a_torn_tail(tmp_path):
    payloads = [b"", b"x", bytes(range(256)) * 3]
    data = wal.MAGIC + b"".join(wal.frame(p) for p in payloads)
    frames, torn = wal.read_frames(data, "f", len(wal.MAGIC))
    assert [p for _, p in frames] == payloads and torn is None
    assert [off for off, _ in frames] == [8, 8 + 12, 8 + 12 + 13]
    last = frames[-1][0]
    for cut in range(last + 1, len(data)):  # every length the crash may have left of the last write
        frames, torn = wal.read_frames(data[:cut], "f", len(wal.MAGIC))
        assert [p for _, p in frames] == payloads[:2]
        assert torn.startswith(f"frame at byte offset {last} cut short")


@pytest.mark.parametrize(
    "where, problem",
    [(0, "header checksum"), (5, "header checksum"), (12, "payload checksum"), (40, "payload checksum")],
)
def test_a_corrupt_frame_is_an_error_naming_file_and_offset(where, problem):
    data = bytearray(wal.MAGIC + wal.frame(b"a" * 50) + wal.frame(b"b" * 50) + wal.frame(b"c" * 50))
    second = 8 + 12 + 50
    data[second + where] ^= 0x10
    with pytest.raises(wal.WalError, match=f"write-ahead log some/file: byte offset {second}: frame {problem}"):
        wal.read_frames(bytes(data), "some/file", len(wal.MAGIC))


def test_read_log_checks_magic_header_and_entries(tmp_path):
    w = wal.WalWriter.start(tmp_path, 3, {"fa": "ab" * 32})
    w.create_field("fa", 2, 3, PARAMS.to_dict())
    w.learn("fa", np.array([0.25, 1.0]), 2, 0.5)
    assert w.pending and w.commit() > 0 and not w.pending and w.commit() == 0
    w.close()
    path = wal.log_path(tmp_path, 3)
    lf = wal.read_log(path, 3)
    assert lf.header and lf.base == {"fa": "ab" * 32} and lf.torn is None and lf.fields == {"fa"}
    ((off, entries),) = lf.batches
    assert entries == [
        (wal.CREATE, "fa", 2, 3, PARAMS.to_dict()),
        (wal.LEARN, "fa", 2, 0.5, np.array([0.25, 1.0]).tobytes()),
    ]
    assert wal.log_files(tmp_path) == [(3, path)]
    with pytest.raises(wal.WalError, match="generation 3 for a file of generation 4"):
        wal.read_log(path, 4)
    path.write_bytes(b"NOTAWAL!" + path.read_bytes()[8:])
    with pytest.raises(wal.WalError, match="byte offset 0: not a falconet write-ahead log"):
        wal.read_log(path, 3)
    header = wal.frame(msgpack.packb({"format": wal.FORMAT, "version": 1, "generation": 3, "base": {}}))
    for entry, problem in [
        ([0, "fa", -1, 0.5, b"\0" * 8], "action"),
        ([0, "fa", 1, 1.5, b"\0" * 8], "q must"),
        ([0, "fa", 1, 0.5, b"\0" * 7], "state must"),
        ([2, "fa", 1, 1, {}], "kind 0|1"),
        ([1, "fa", 0, 3, {}], "state_dim >= 1"),
    ]:
        path.write_bytes(wal.MAGIC + header + wal.frame(msgpack.packb([entry])))
        with pytest.raises(wal.WalError, match=f"byte offset {8 + len(header)}: malformed entry .*{problem}"):
            wal.read_log(path, 3)
    for cut in (4, 8, 8 + 11, 8 + len(header) - 1):  # cut inside the magic or the header frame: holds nothing
        path.write_bytes((wal.MAGIC + header)[:cut])
        lf = wal.read_log(path, 3)
        assert not lf.header and lf.batches == [] and lf.torn


# ---------------------------------------------------------------------------------------------- the store


def test_replay_after_a_crash_equals_the_learns_sent(tmp_path):
    """Learns inside predicts and standalone learns, across periodic snapshots, then a crash: the restarted
    store has the local fields' exact weights; a clean stop removes the logs."""
    driver = Driver()
    store = _store(tmp_path)
    _run(store, driver, 30)
    assert sorted(p.name for p in store.snapshot()) == ["fa.field", "fb.field"]
    _run(store, driver, 40)
    path = store._wal.path
    assert [p for _, p in wal.log_files(tmp_path)] == [path]  # the snapshot removed the older log
    # header + 2 writes per batch: a's predict is answered (1) before a's put after it is applied, b at the end (2)
    assert len(_frames(path)) == 1 + 2 * 40
    driver.check(store)
    del store  # crash: no close, no final snapshot
    again = _store(tmp_path)
    assert again.replayed == sum(1 + i % 3 for i in range(40)) + 2 * 40  # after the snapshot
    driver.check(again)
    _run(again, driver, 5)
    again.close()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["fa.field", "fb.field"]
    last = _store(tmp_path)
    assert last.replayed == 0
    driver.check(last)


def test_one_write_per_batch_when_its_replies_go_out_together(tmp_path):
    driver = Driver(10)
    store = _store(tmp_path)
    store.handle(
        [driver.put("a"), driver.put("b"), driver.predict("a", 3), driver.predict("b", 2), driver.predict("a", 0)]
    )
    assert len(_frames(store._wal.path)) == 1 + 1
    driver.check(store)


def test_field_creation_is_logged_and_every_batch_ends_written(tmp_path):
    """The creation of a field by a predict without learns is logged (dimensions and params); standalone
    learns are written by the end of their batch, before any later reply (here stats)."""
    driver = Driver(1)
    store = _store(tmp_path)
    store.handle([driver.predict("b", 0)])
    stats = FakeQuery(KEYS.stats, b"")
    store.handle([driver.put("a"), driver.put("a")])
    assert store._wal.pending is False
    store.handle([(service._STATS, stats)])
    assert stats.replies[0][0] == "ok"
    entries = [e for lf in wal.list_logs(tmp_path) for _, batch in lf.batches for e in batch]
    assert [e[:2] for e in entries] == [(wal.CREATE, "fb"), (wal.CREATE, "fa"), (wal.LEARN, "fa"), (wal.LEARN, "fa")]
    del store
    again = _store(tmp_path)
    assert sorted(again.fields) == ["fa", "fb"] and again.fields["fb"].n_nodes == 0
    assert (again.fields["fb"].state_dim, again.fields["fb"].n_actions) == (6, 3)
    driver.check(again)


def test_a_torn_last_write_is_dropped_with_a_warning(tmp_path, caplog):
    driver = Driver(2)
    store = _store(tmp_path)
    _run(store, driver, 10)
    path = store._wal.path
    acknowledged = {name: f.templates() for name, f in store.fields.items()}
    store.handle([driver.predict("a", 3)])  # the write the crash interrupts
    del store
    data = path.read_bytes()
    path.write_bytes(data[:-7])
    with caplog.at_level(logging.WARNING, "falconet.store"):
        again = _store(tmp_path)
    assert f"write-ahead log {path}: frame at byte offset {_frames_offset(data)} cut short" in caplog.text
    assert "never acknowledged" in caplog.text
    for name, templates in acknowledged.items():
        assert all(np.array_equal(x, y) for x, y in zip(again.fields[name].templates(), templates))


def _frames_offset(data: bytes) -> int:
    frames, _ = wal.read_frames(data, "f", len(wal.MAGIC))
    return frames[-1][0]


def test_a_corrupt_log_or_snapshot_stops_the_start(tmp_path):
    driver = Driver(3)
    store = _store(tmp_path)
    _run(store, driver, 5)
    store.snapshot()
    _run(store, driver, 10)
    path = store._wal.path
    del store
    data = bytearray(path.read_bytes())
    third = _frames(path)[3][0]
    data[third + 20] ^= 0xFF
    path.write_bytes(bytes(data))
    with pytest.raises(ValueError, match=f"write-ahead log {path}: byte offset {third}: frame payload checksum"):
        _store(tmp_path)
    assert path.read_bytes() == bytes(data)  # nothing was changed or removed
    snap = tmp_path / "fa.field"
    snap.write_bytes(snap.read_bytes()[:-3])
    with pytest.raises(ValueError, match=f"cannot load snapshot {snap}: .*corrupt or truncated|not valid msgpack"):
        _store(tmp_path)


def test_logs_that_do_not_continue_the_snapshot_or_the_mapping_stop_the_start(tmp_path):
    driver = Driver(4)
    store = _store(tmp_path)
    _run(store, driver, 5)
    store.snapshot()
    _run(store, driver, 5)
    del store
    with pytest.raises(
        ValueError,
        match=r"hold learns of field\(s\) fb, which this store's policy mapping does "
        r"not name \(fa\)",
    ):
        service.PolicyStore(KEYS, {"a": "fa"}, PARAMS, snapshot_dir=tmp_path)
    other = CognitiveField(6, 3, PARAMS)
    other.learn(np.full(6, 0.5), 0, 0.5)
    (tmp_path / "fa.field").write_bytes(other.to_bytes())  # a snapshot no log continues
    with pytest.raises(ValueError, match="hold learns of field 'fa' but none continues from its snapshot"):
        _store(tmp_path)
    (tmp_path / "fa.field").unlink()
    with pytest.raises(ValueError, match="hold learns of field 'fa' but none continues from no snapshot"):
        _store(tmp_path)


def test_fresh_deletes_the_snapshots_and_logs(tmp_path):
    driver = Driver(5)
    store = _store(tmp_path)
    _run(store, driver, 5)
    del store
    fresh = _store(tmp_path, fresh=True)
    assert fresh.fields == {} and [p.name for p in tmp_path.iterdir()] == [fresh._wal.path.name]
    del fresh
    assert _store(tmp_path).fields == {}


class Crash(BaseException):
    """The process dies here."""


@pytest.mark.parametrize("step", ["write_atomic", "remove_logs"])
def test_a_crash_between_the_steps_of_a_snapshot_loses_and_repeats_nothing(tmp_path, monkeypatch, step):
    """Crash after the new log's header (no snapshot replaced yet), or after the snapshots were replaced
    but before the older log was removed: the restart neither loses a learn nor applies one twice."""
    driver = Driver(6)
    store = _store(tmp_path)
    _run(store, driver, 8)
    store.snapshot()
    _run(store, driver, 8)

    def crash(*_args):
        raise Crash()

    monkeypatch.setattr(service, step, crash)
    with pytest.raises(Crash):
        store.snapshot()
    monkeypatch.undo()
    assert len(wal.log_files(tmp_path)) == 2
    del store
    again = _store(tmp_path)
    assert again.replayed == (0 if step == "remove_logs" else sum(1 + i % 3 for i in range(8)) + 16)
    driver.check(again)


def test_a_failed_snapshot_keeps_the_older_log_until_one_succeeds(tmp_path, monkeypatch):
    driver = Driver(7)
    store = _store(tmp_path)
    _run(store, driver, 6)

    def full(path, _blob):
        raise OSError(28, "No space left on device", str(path))

    monkeypatch.setattr(service, "write_atomic", full)
    assert store.snapshot() == [] and store._dirty == {"fa", "fb"}
    monkeypatch.undo()
    _run(store, driver, 6)  # logged to the new file, the older one is kept
    assert len(wal.log_files(tmp_path)) == 2
    del store
    again = _store(tmp_path)
    driver.check(again)
    assert len(wal.log_files(tmp_path)) == 1  # the start's snapshot succeeded


def test_a_log_that_cannot_be_written_makes_every_reply_an_error_and_stops_the_store(tmp_path):
    driver = Driver(8)
    store = _store(tmp_path)
    reasons = []
    store._on_fatal = reasons.append
    _run(store, driver, 2)
    store._wal.close()  # the next write fails (EBADF)
    item = driver.predict("a", 2)
    store.handle([item])
    kind, payload = item[1].replies[0]
    assert kind == "err" and "cannot write its write-ahead log" in ErrorReply.decode(payload, "k").message
    assert reasons == [store.wal_error] and store.wal_error
    later = driver.predict("b", 0)
    store.handle([later])
    assert later[1].replies[0][0] == "err"


def test_the_store_answers_what_a_local_field_answers_after_replay(tmp_path):
    driver = Driver(9)
    store = _store(tmp_path)
    _run(store, driver, 20)
    del store
    again = _store(tmp_path)
    state = np.full(6, 0.4)
    item = (service._PREDICT, FakeQuery(KEYS.predict("a"), PredictRequest(state, 3).encode()))
    again.handle([item])
    reply = PredictReply.decode(item[1].replies[0][1], "k")
    assert np.array_equal(reply.q, driver.local["fa"].predict(state)) and reply.n_nodes == driver.local["fa"].n_nodes
