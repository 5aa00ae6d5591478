"""Replica mode (policy_store.replica, the store's deltas and snapshots; docs/distributed.md, "Replicas").

The store is driven through PolicyStore.handle (no Zenoh) to check that its deltas rebuild its field bit for bit,
that a resent learn is skipped (also after a restart from its write-ahead log) and what a snapshot holds; then a
real router, a real store process and Replica objects in this process check learning through the store, a gap
that makes a replica fetch a snapshot, and a replica that bootstraps from snapshot and deltas. Waits are on a
condition the replica's callbacks notify, always bounded.
"""

from __future__ import annotations

import re
import threading

import numpy as np
import pytest
from helpers import FakeQuery, store_args, wait_tokens

from launch.config import DOMAIN_PARAMS
from policy_store import service
from policy_store.field import CognitiveField
from policy_store.params import FieldParams
from policy_store.replica import Replica, replica_figures
from wire import Delta, Keys, LearnBatch, Learned, Membership, Snapshot, WireError
from wire.invalid import InvalidMessages

PARAMS = FieldParams(rho=(0.5, 0.2, 0.5))
STATE_DIM, N_ACTIONS = 6, 3


def _states(rng: np.random.Generator, n: int) -> list[np.ndarray]:
    return [np.concatenate([x, 1 - x]) for x in rng.random((n, STATE_DIM // 2))]


def _learns(rng: np.random.Generator, n: int) -> list[Learned]:
    return [Learned(s, int(rng.integers(N_ACTIONS)), float(rng.random())) for s in _states(rng, n)]


def _batch(keys: Keys, agent: str, source: str, first: int, learns: list[Learned], urgent: bool = False) -> tuple:
    payload = LearnBatch(source, first, STATE_DIM, N_ACTIONS, learns, urgent=urgent).encode()
    return (service._LEARNS, keys.learns(agent), payload)


class Follower:
    """Applies a store's delta payloads in order to a field of its own, as a replica does."""

    def __init__(self, params: FieldParams = PARAMS) -> None:
        self.field = CognitiveField(STATE_DIM, N_ACTIONS, params)
        self.seq = 0
        self.applied: dict[str, int] = {}
        self.last: dict[str, int] = {}  # the applied map of the latest delta

    def __call__(self, name: str, payload: bytes) -> None:
        delta = Delta.decode(payload, f"delta/{name}")
        assert delta.seq == self.seq + 1, "deltas of a field come in sequence"
        self.field.set_nodes(delta.nodes, delta.weights)  # as a replica
        assert self.field.n_nodes == delta.n_nodes
        self.seq = delta.seq
        self.applied.update(delta.applied)
        self.last = delta.applied


def test_deltas_rebuild_the_store_field_and_a_resend_is_skipped():
    keys = Keys("deltas")
    store = service.PolicyStore(keys, {"a": "shared", "b": "shared"}, PARAMS)
    follower = Follower()
    store._publish = follower
    rng = np.random.default_rng(1)
    reference = CognitiveField(STATE_DIM, N_ACTIONS, PARAMS)
    first = {"a.1": 1, "b.1": 1}
    for _ in range(40):
        items = []
        for agent, source in (("a", "a.1"), ("b", "b.1")):
            learns = _learns(rng, int(rng.integers(1, 4)))
            items.append(_batch(keys, agent, source, first[source], learns))
            for m in learns:
                reference.learn(m.state, m.action, m.q)
            first[source] += len(learns)
        store.handle(items)
    field = store.fields["shared"]
    assert field.n_nodes > 20 and field.to_bytes() == reference.to_bytes()
    assert follower.field.to_bytes() == field.to_bytes()  # bit for bit, cached rows included (predicts equal)
    for s in _states(rng, 50):
        assert np.array_equal(follower.field.predict(s), field.predict(s))
    assert follower.applied == {source: n - 1 for source, n in first.items()}
    # a resend (urgent: its replica waits for it) of learns already applied changes nothing, yet its delta says
    # they are in
    seq, before = follower.seq, field.to_bytes()
    store.handle([_batch(keys, "a", "a.1", 1, _learns(rng, 3), urgent=True)])
    assert field.to_bytes() == before and store.skipped == 3 and follower.seq == seq + 1
    # the snapshot: the field after every delta published, with that delta's number
    query = FakeQuery(keys.snapshot("b"), b"")
    store.handle([(service._SNAPSHOT, query)])
    ((kind, payload),) = query.replies
    snap = Snapshot.decode(payload, "k")
    assert kind == "ok" and query.finalised
    assert (snap.field, snap.seq, snap.incarnation) == ("shared", follower.seq, store.incarnation)
    assert snap.blob == field.to_bytes() and snap.applied == {"b.1": store.applied["b.1"]}


def test_a_step_of_a_team_is_one_delta():
    """The store coalesces a field's learns of one step into one delta: it publishes once every source of the
    team has sent learns of the step or a later one (or its trial's last learns), earlier only for an urgent
    batch or a source's second batch since the last delta (here at once: urgent_max is 0 outside serve), so
    each replica applies O(1) deltas a step whatever the team size; every learn is acknowledged."""
    keys = Keys("coalesce")
    team = [f"agent_{i}" for i in range(8)]
    store = service.PolicyStore(keys, dict.fromkeys(team, "shared"), PARAMS)
    follower = Follower()
    store._publish = follower
    rng = np.random.default_rng(6)
    reference = CognitiveField(STATE_DIM, N_ACTIONS, PARAMS)
    first = dict.fromkeys(team, 1)

    def send(agent: str, step: int, trial: int = 1, urgent: bool = False, last: bool = False) -> None:
        learned = _learns(rng, 1)
        reference.learn(learned[0].state, learned[0].action, learned[0].q)
        batch = LearnBatch(f"{agent}.1", first[agent], STATE_DIM, N_ACTIONS, learned, trial, step, urgent, last)
        store.handle([(service._LEARNS, keys.learns(agent), batch.encode())])  # one arrival each, as inline
        first[agent] += 1

    def acked(agents: list[str]) -> dict[str, int]:
        return {f"{a}.1": first[a] - 1 for a in agents}

    for agent in team:  # the first step: the store learns the team when the next step's learns come
        send(agent, 1)
    assert follower.seq == 0
    for step in range(2, 7):
        for agent in reversed(team) if step % 2 else team:
            send(agent, step)
        assert follower.seq == step and follower.last == acked(team)
    for agent in team[:6] + team[7:]:  # agent_6 has no learns of step 7: its step-8 learns close the step
        send(agent, 7)
    assert follower.seq == 6
    send("agent_6", 8)
    assert follower.seq == 7 and follower.last == acked(team)
    for agent in team[:6] + team[7:]:
        send(agent, 8)
    assert follower.seq == 8 and follower.last == acked(team[:6] + team[7:])
    for agent in team:  # agent_7's trial ends: the trial's later steps do not wait for it
        send(agent, 9, last=agent == "agent_7")
    assert follower.seq == 9
    stayed = team[:-1]
    for agent in stayed:
        send(agent, 10)
    assert follower.seq == 10 and follower.last == acked(stayed)
    for agent in stayed:  # agent_7 has gone: trial 2 waits for it ...
        send(agent, 1, trial=2)
    assert follower.seq == 10
    send("agent_0", 2, trial=2)  # ... until a source's second batch (its replica may wait for the first)
    assert follower.seq == 11 and follower.last == {**acked(stayed[1:]), "agent_0.1": first["agent_0"] - 1}
    for agent in stayed[1:]:  # two deltas without agent_7's learns: the team is the seven
        send(agent, 2, trial=2)
    assert follower.seq == 12 and follower.last == acked(stayed[1:])
    for agent in stayed:
        send(agent, 3, trial=2)
    assert follower.seq == 13 and follower.last == acked(stayed)
    send("agent_7", 10)  # a late batch of a closed step joins the next step's delta
    assert follower.seq == 13
    for agent in stayed:
        send(agent, 4, trial=2)
    assert follower.seq == 14 and follower.last == acked(team)
    send("agent_1", 5, trial=2, urgent=True)  # its sender waits for it: published at once
    assert follower.seq == 15 and follower.last == acked(["agent_1"])
    assert store.published_by == {"first step": 1, "complete": 12, "urgent": 2}
    assert follower.field.to_bytes() == store.fields["shared"].to_bytes() == reference.to_bytes()
    # serving, an urgent delta whose step is not complete waits the field's step period: 10 ms to 100 ms
    store.urgent_max = service.URGENT_MAX
    send("agent_2", 6, trial=2, urgent=True)
    since, deadline = store._urgent["shared"]
    assert follower.seq == 15 and service.URGENT_MAX - 1e-9 <= deadline - since <= service.URGENT_CAP + 1e-9  # float


def test_deltas_keep_an_exact_field_and_its_state_index_in_step():
    """Herding's exact table (state vigilance 1) searches known states through its state index: a replica
    restored from a snapshot, then writing nodes from deltas, must answer those states as the store's field."""
    params = FieldParams(rho=(1.0, 1.0, 1.0), rho_predict=(1.0, 1.0, 0.0), overwrite="state_action")
    keys = Keys("exact")
    store = service.PolicyStore(keys, {"a": "shared"}, params)
    follower = Follower(params)
    store._publish = follower
    rng = np.random.default_rng(2)
    states = _states(rng, 12)  # few distinct states, each visited many times
    first = 1
    for i in range(200):
        if i == 40:  # the replica bootstraps from a snapshot, which indexes the states it holds
            follower.field = CognitiveField.from_bytes(store.fields["shared"].to_bytes())
        state, action = states[rng.integers(len(states))], int(rng.integers(N_ACTIONS))
        learns = [Learned(state, action, float(rng.random())) for _ in range(1 + int(rng.integers(3)))]
        store.handle([_batch(keys, "a", "a.1", first, learns)])
        first += len(learns)
    field = store.fields["shared"]
    assert follower.field.to_bytes() == field.to_bytes()
    for s in states:
        assert np.array_equal(follower.field.predict(s), field.predict(s))
        assert follower.field.direct_access(s) == field.direct_access(s)


def test_snapshot_of_a_field_not_created_and_bad_requests():
    keys = Keys("snap")
    store = service.PolicyStore(keys, {"a": "f"}, PARAMS)
    query, ghost, loaded = (
        FakeQuery(keys.snapshot("a"), b""),
        FakeQuery(keys.snapshot("ghost"), b""),
        FakeQuery(keys.snapshot("a"), b"x"),
    )
    store.handle([(service._SNAPSHOT, q) for q in (query, ghost, loaded)])
    snap = Snapshot.decode(query.replies[0][1], "k")
    assert snap.blob == b"" and snap.seq == 0 and snap.field == "f"
    assert ghost.replies[0][0] == "err" and b"not in this store's policy mapping" in ghost.replies[0][1]
    assert loaded.replies[0][0] == "err" and b"snapshot request carries no payload" in loaded.replies[0][1]
    # the first batch creates the field with its dims; one of other dims, or not a message, is dropped and counted
    wide = LearnBatch("a.1", 1, STATE_DIM, N_ACTIONS + 1, [Learned(np.zeros(STATE_DIM), 0, 0.5)]).encode()
    other = _batch(keys, "a", "a.1", 2, [Learned(np.zeros(STATE_DIM), 0, 0.5)])
    store.handle([(service._LEARNS, keys.learns("a"), wide), other, (service._LEARNS, keys.learns("a"), b"\x01")])
    assert store.invalid.count == 4 and store.fields["f"].n_actions == N_ACTIONS + 1 and store.applied == {"a.1": 1}


def test_numbered_learns_survive_a_restart_and_are_not_applied_twice(tmp_path):
    """A restarted store knows from its write-ahead log (and the log headers after a snapshot) which learns of
    each source it has, so the learns a replica sends again after the restart are skipped."""
    keys = Keys("restart")
    snap_dir = tmp_path / "snap"
    store = service.PolicyStore(keys, {"a": "f"}, PARAMS, snapshot_dir=snap_dir, fresh=True)
    rng = np.random.default_rng(2)
    learns = _learns(rng, 30)
    store.handle([_batch(keys, "a", "a.1", 1, learns[:10])])
    store.snapshot()  # the next log's header carries a.1: 10
    store.handle([_batch(keys, "a", "a.1", 11, learns[10:20])])
    crashed = store.fields["f"].to_bytes()  # no close(): as after kill -9
    again = service.PolicyStore(keys, {"a": "f"}, PARAMS, snapshot_dir=snap_dir)
    assert again.applied == {"a.1": 20} and again.fields["f"].to_bytes() == crashed
    again.handle([_batch(keys, "a", "a.1", 5, learns[4:30])])  # the replica's unacknowledged ones, again
    reference = CognitiveField(STATE_DIM, N_ACTIONS, PARAMS)
    for m in learns:
        reference.learn(m.state, m.action, m.q)
    assert again.skipped == 16 and again.applied == {"a.1": 30}
    assert again.fields["f"].to_bytes() == reference.to_bytes()


def test_replica_figures_merge_the_processes():
    reports = [
        {"max_lag": 1, "lag": {"0": 90, "1": 9}, "waits": {"100": 3}, "wait_unit_s": 1e-5, "decisions": 99},
        {"max_lag": 1, "lag": {"0": 1, "2": 1}, "waits": {"300": 1}, "wait_unit_s": 1e-5, "outage_decisions": 1},
    ]
    fig = replica_figures(reports)
    assert fig["processes"] == 2 and fig["predicts"] == 101 and fig["lag"] == {"p50": 0.0, "p99": 1.0, "max": 2.0}
    assert fig["waits"] == 4 and fig["wait_ms"]["max"] == 3.0 and fig["wait_ms"]["total"] == 6.0
    assert fig["decisions"] == 99 and fig["outage_decisions"] == 1


def test_delta_problems_are_named():
    good = Delta("f", 1, 1, 2, 1, 1, [0], np.ones((1, 5)))
    assert Delta.decode(good.encode(), "k").weights.tolist() == [[1.0] * 5]
    with pytest.raises(ValueError, match="node 2 beyond the 1 committed nodes"):
        Delta("f", 1, 1, 2, 1, 1, [2], np.ones((1, 5)))
    with pytest.raises(ValueError, match="field 'weights' must be 1 nodes x 5 float64 values \\(40 bytes\\), got 32"):
        Delta("f", 1, 1, 2, 1, 1, [0], np.ones(4))
    import msgpack

    # the nodes' indices are one uint32 field and their weights one float64 field, checked in one pass; a bad
    # value is named by its node and its place in the node's row
    rows = np.random.default_rng(7).random((4, 5))
    many = msgpack.unpackb(Delta("f", 1, 1, 2, 1, 4, np.arange(4), rows).encode())
    assert len(many["nodes"]) == 16 and len(many["weights"]) == 4 * 5 * 8
    decoded = Delta.decode(msgpack.packb(many), "k")
    assert decoded.nodes.tolist() == [0, 1, 2, 3] and np.array_equal(decoded.weights, rows)
    assert decoded.weights.flags.writeable
    for bad in (np.nan, 1.5, -0.5):
        changed = rows.copy()
        changed[1, 3] = bad
        with pytest.raises(WireError, match=f"nodes\\[1\\]: weight 3 is {bad}, not in \\[0, 1\\]"):
            Delta.decode(msgpack.packb({**many, "weights": changed.tobytes()}), "k")
    zero = rows.copy()
    zero[2, 0] = -0.0  # in [0, 1] as the fields compare
    assert Delta.decode(msgpack.packb({**many, "weights": zero.tobytes()}), "k").weights[2, 0] == 0.0
    for field, value, match in (
        ("weights", rows[:3].tobytes(), "field 'weights' must be 4 nodes x 5 float64 values \\(160 bytes\\), got 120"),
        ("weights", rows.tobytes()[:-3], "field 'weights' must be 4 nodes x 5 float64 values \\(160 bytes\\), got 157"),
        ("nodes", b"\x00" * 15, "field 'nodes' must be uint32 values \\(4 bytes each\\), got 15 bytes"),
        ("nodes", np.array([0, 1, 9, 3], "<u4").tobytes(), "nodes\\[2\\]: node 9 beyond the 4 committed nodes"),
        ("nodes", b"\x00" * 4 * 1025, "Expected `bytes` of length <= 4096 - at `\\$.nodes`"),
        ("nodes", [[0, rows[0].tobytes()]], "Expected `bytes`, got `array` - at `\\$.nodes`"),
    ):
        with pytest.raises(WireError, match=match):
            Delta.decode(msgpack.packb({**many, field: value}), "k")
    with pytest.raises(WireError, match="Expected `int` >= 1 - at `\\$.first`"):
        LearnBatch.decode(msgpack.packb({**msgpack.unpackb(_batch(Keys("r"), "a", "s", 1, [])[2]), "first": 0}), "k")


# ---------------------------------------------------------------------------------------------- over Zenoh


class Watched:
    """A Replica in this process whose every delta or snapshot notifies a condition."""

    def __init__(self, session, keys: Keys, agent: str, field: str) -> None:
        self.cond = threading.Condition(threading.RLock())
        self.replica = Replica(
            session, keys, agent, field, PARAMS, self.cond, self.cond.notify_all, InvalidMessages(_log())
        )

    def wait(self, predicate, what: str, timeout: float = 20.0) -> None:
        with self.cond:
            assert self.cond.wait_for(predicate, timeout), f"{what} within {timeout} s"


def _log():
    import logging

    return logging.getLogger("test_replica")


@pytest.mark.integration
@pytest.mark.timeout(120)
def test_replicas_follow_the_store_through_a_gap_and_bootstrap(router, procs):
    keys = Keys("replicas")
    procs.start("store", "policy_store", *store_args("a,b", PARAMS), run=keys.run)
    session = router.session
    wait_tokens(session, [keys.alive_store])
    a = Watched(session, keys, "a", "shared")
    a.replica.resync()
    a.wait(lambda: a.replica.synced, "the first snapshot")
    rng = np.random.default_rng(3)
    with a.cond:
        a.replica.ensure(STATE_DIM, N_ACTIONS)
    reference = CognitiveField(STATE_DIM, N_ACTIONS, PARAMS)
    for _ in range(30):
        with a.cond:
            for m in _learns(rng, 2):
                a.replica.learn(m.state, m.action, m.q)
                reference.learn(m.state, m.action, m.q)
            a.replica.flush(urgent=True)
        a.wait(lambda: a.replica.lag == 0, "every learn reflected")
    with a.cond:
        field = a.replica.field
        assert field is not None and field.to_bytes() == reference.to_bytes() and a.replica.gaps == 0
        seq = a.replica.seq
    # a delta that skips numbers (as after a lost one): the replica fetches a snapshot and goes on from it
    fake = Delta("shared", a.replica.incarnation or 0, seq + 5, STATE_DIM, N_ACTIONS, reference.n_nodes, [])
    session.put(keys.delta("shared"), fake.encode())
    a.wait(lambda: a.replica.snapshots == 2, "a snapshot after the gap")
    with a.cond:
        assert a.replica.gaps == 1 and a.replica.seq == seq
        assert a.replica.field is not None and a.replica.field.to_bytes() == reference.to_bytes()
    # a second agent bootstraps from the snapshot, then both follow the other's learns
    b = Watched(session, keys, "b", "shared")
    b.replica.resync()
    b.wait(lambda: b.replica.synced, "b's snapshot")
    with b.cond:
        b.replica.ensure(STATE_DIM, N_ACTIONS)
        for m in _learns(rng, 5):
            b.replica.learn(m.state, m.action, m.q)
            reference.learn(m.state, m.action, m.q)
        b.replica.flush(urgent=True)
    b.wait(lambda: b.replica.lag == 0, "b's learns reflected")
    a.wait(lambda: a.replica.field is not None and a.replica.field.n_nodes == reference.n_nodes, "a sees b's")
    for w in (a, b):
        with w.cond:
            assert w.replica.field is not None and w.replica.field.to_bytes() == reference.to_bytes()
        w.replica.close()


def test_a_batch_that_skips_learns_waits_for_them():
    keys = Keys("order")
    store = service.PolicyStore(keys, {"a": "f"}, PARAMS)
    learns = _learns(np.random.default_rng(4), 6)
    store.handle([_batch(keys, "a", "a.1", 3, learns[2:4])])  # a source not seen before starts where it starts
    store.handle([_batch(keys, "a", "a.1", 6, learns[5:])])  # 5 is missing: dropped until it comes again
    assert store.applied == {"a.1": 4} and store.out_of_order == 1 and store.learns == 2
    store.handle([_batch(keys, "a", "a.1", 1, learns)])
    assert store.applied == {"a.1": 6} and store.learns == 4 and store.skipped == 4


@pytest.mark.integration
@pytest.mark.timeout(180)
def test_kill_9_of_the_store_loses_no_learn_and_applies_none_twice(router, procs, tmp_path):
    """A replica streams learns while the store is killed with SIGKILL and started again on its directory: the
    replica resynchronises, sends what the store lacks, and the store ends with exactly the field of every learn
    applied once, in order."""
    keys = Keys("replica-crash")
    session = router.session
    args = (*store_args("a", PARAMS), "--snapshot-dir", str(tmp_path / "snap"), "--snapshot-interval", "0.2")
    members = Membership(session, keys.alive_store)
    store = procs.start("store1", "policy_store", *args, "--fresh", run=keys.run)
    assert members.wait_for([keys.alive_store], 30) == set()
    a = Watched(session, keys, "a", "shared")
    seen = members.appearances(keys.alive_store)

    def back(_key: str, alive: bool) -> None:
        if alive:
            with a.cond:
                a.replica.resync()

    watcher = Membership(session, keys.alive_store, back)
    a.replica.resync()
    a.wait(lambda: a.replica.synced, "the first snapshot")
    rng = np.random.default_rng(5)
    reference = CognitiveField(STATE_DIM, N_ACTIONS, PARAMS)
    with a.cond:
        a.replica.ensure(STATE_DIM, N_ACTIONS)
    killed = False
    for step in range(200):
        with a.cond:
            for m in _learns(rng, 2):
                a.replica.learn(m.state, m.action, m.q)
                reference.learn(m.state, m.action, m.q)
            a.replica.flush()
        if step == 80 and not killed:
            store.kill()
            store.wait(10)
            assert not members.wait_gone([keys.alive_store], 10)
            killed = True
            procs.start("store2", "policy_store", *args, run=keys.run)
            assert members.wait_reappeared(keys.alive_store, seen, 30)
        a.wait(lambda: a.replica.lag <= 10, "the replica within 10 learns of its own")
    a.wait(lambda: a.replica.lag == 0, "every learn reflected")
    with a.cond:
        assert a.replica.field is not None and a.replica.field.to_bytes() == reference.to_bytes()
        assert a.replica.snapshots >= 2
    # a new replica's snapshot is the store's own field: every learn once, in order
    b = Watched(session, keys, "a", "shared")
    b.replica.resync()
    b.wait(lambda: b.replica.synced, "a second replica's snapshot")
    with b.cond:
        assert b.replica.field is not None and b.replica.field.to_bytes() == reference.to_bytes()
    for w in (a, b):
        w.replica.close()
    watcher.close()
    members.close()
    log = (tmp_path / "store2.log").read_text()
    assert "replayed" in log


@pytest.mark.parametrize(
    "changes,problem",
    [
        ({"policy": "peer"}, "--policy must be one of replica, central, got 'peer'"),
        ({"max_lag": -1}, "--max-lag must be an integer >= 0, got -1"),
        ({"max_lag": 1.5}, "--max-lag must be an integer >= 0, got 1.5"),
    ],
)
def test_bad_policy_options_are_named(changes, problem):
    from launch.distributed import DistributedOptions

    with pytest.raises(ValueError, match=re.escape(problem)):
        DistributedOptions(**changes)


def test_cli_refuses_a_bad_max_lag(tmp_path):
    from helpers import run_falconet

    done = run_falconet(
        "run", "minefield", "--trials", "2", "--out", str(tmp_path / "o"), "--max-lag", "-2", timeout=60
    )
    assert done.returncode == 2 and "--max-lag must be an integer >= 0, got -2" in done.stderr


def test_set_nodes_writes_all_or_nothing():
    """A replica writes a delta's nodes with one CognitiveField.set_nodes call: the same field as set_node one
    by one, and a bad node or weight leaves the field as it was."""
    rng = np.random.default_rng(8)
    source = CognitiveField(STATE_DIM, N_ACTIONS, PARAMS)
    for m in _learns(rng, 40):
        source.learn(m.state, m.action, m.q)
    nodes = list(range(source.n_nodes))
    weights = [source.node_weights(j) for j in nodes]
    one_by_one, at_once = CognitiveField(STATE_DIM, N_ACTIONS, PARAMS), CognitiveField(STATE_DIM, N_ACTIONS, PARAMS)
    for j, w in zip(nodes, weights):
        one_by_one.set_node(j, w)
    at_once.set_nodes(nodes, weights)
    assert at_once.to_bytes() == one_by_one.to_bytes() == source.to_bytes()
    before = at_once.to_bytes()
    with pytest.raises(ValueError, match="out of range"):
        at_once.set_nodes([0, at_once.n_nodes + 1], weights[:2])
    with pytest.raises(ValueError, match="values in \\[0, 1\\]"):
        at_once.set_nodes([0, 1], [weights[0], np.full_like(weights[1], np.nan)])
    assert at_once.to_bytes() == before


def test_set_nodes_keeps_the_exact_index_of_a_follower():
    """With state vigilance 1 (herding's params: the exact-state index), a follower that applies each learn's
    changed node as a delta predicts and learns exactly as the field it follows: the index's commits, moved
    templates and unchanged rewrites (several nodes per call, a node twice) match the learns' own."""
    params = FieldParams().replace(**DOMAIN_PARAMS["herding"])
    rng = np.random.default_rng(3)
    states = rng.choice(np.linspace(0.0, 1.0, 3), size=(30, STATE_DIM))
    source, follower = CognitiveField(STATE_DIM, N_ACTIONS, params), CognitiveField(STATE_DIM, N_ACTIONS, params)
    for _ in range(60):
        changed = [source.learn(states[rng.integers(30)], int(rng.integers(N_ACTIONS)), rng.random()) for _ in range(4)]
        changed.append(changed[0])
        follower.set_nodes(changed, [source.node_weights(j) for j in changed])
    assert follower.to_bytes() == source.to_bytes()
    assert np.array_equal(follower.predict_many(states), source.predict_many(states))
    assert [follower.learn(x, 1, 0.5) for x in states] == [source.learn(x, 1, 0.5) for x in states]
