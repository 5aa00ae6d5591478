"""Integration tests of the distributed mode: a real router in this process, real processes via subprocess.

No mocked bus and no sleeps as synchronisation: the tests wait on liveliness tokens, messages and process
exits, always with timeouts, so a failure never hangs. Every test has a pytest-timeout as a last resort.
"""

from __future__ import annotations

import json
import signal
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest
from helpers import (
    FakeQuery,
    alive,
    check_results_contract,
    children,
    falconet,
    read_csv,
    run_falconet,
    stop,
    store_args,
    wait_tokens,
)

from launch.config import RunConfig
from launch.distributed import DistributedOptions, run_distributed
from launch.inprocess import run_inprocess
from launch.results import TRIAL_COLUMNS
from policy_store.client import RemoteField, RemoteFieldError, fetch_info, fetch_stats
from policy_store.field import CognitiveField
from policy_store.params import FieldParams
from wire import Control, Keys, Membership, Obs, payload_bytes
from world_server.domains import DOMAINS

pytestmark = pytest.mark.timeout(120)


# ---------------------------------------------------------------------------------------------- the store


@pytest.mark.integration
def test_remote_field_equals_a_local_field(router, procs):
    """Predictions through the store equal a local CognitiveField fed the same learns; errors are replies."""
    run = "rf"
    keys = Keys(run)
    params = FieldParams(rho=(0.2, 0.2, 0.9))
    store = procs.start("store", "policy_store", *store_args("a,b", params), run=run)
    s = router.session
    wait_tokens(s, [keys.alive_store])
    info = fetch_info(s, keys, "b")
    assert info.field == "shared" and FieldParams.from_dict(info.params) == params
    remote, local = RemoteField(s, keys, "a", 5), CognitiveField(18, 5, params)
    rng = np.random.default_rng(0)
    for _ in range(300):
        state = rng.random(18)
        assert np.array_equal(remote.predict(state), local.predict(state))
        action, q = int(rng.integers(5)), float(rng.random())
        remote.learn(state, action, q)
        local.learn(state, action, q)
    assert np.array_equal(remote.predict(np.full(18, 0.5)), local.predict(np.full(18, 0.5)))
    assert remote.n_nodes == local.n_nodes > 10 and remote.field_name == "shared"
    # b shares the field and defers its learns: each travels inside b's next predict, applied before it
    deferred = RemoteField(s, keys, "b", 5, defer_learns=True)
    for _ in range(100):
        state = rng.random(18)
        assert np.array_equal(deferred.predict(state), local.predict(state))
        action, q = int(rng.integers(5)), float(rng.random())
        deferred.learn(state, action, q)
        local.learn(state, action, q)
    assert deferred.piggybacked == 99 and deferred.learns == 100
    deferred.flush()  # the last one as a standalone learn
    assert fetch_stats(s, keys).fields == {"shared": local.n_nodes}
    assert np.array_equal(remote.predict(np.full(18, 0.25)), local.predict(np.full(18, 0.25)))
    with pytest.raises(
        RemoteFieldError, match="has state_dim 18 and n_actions 5; agent 'b' sent state_dim 18 and n_actions 4"
    ):
        RemoteField(s, keys, "b", 4).predict(np.zeros(18))
    with pytest.raises(RemoteFieldError, match="agent 'zz' is not in this store's policy mapping"):
        RemoteField(s, keys, "zz", 5).predict(np.zeros(18))
    with pytest.raises(RemoteFieldError, match=r"state values must lie in \[0, 1\]"):
        remote.predict(np.full(18, 2.0))
    # malformed payloads: a predict gets an error reply naming the problem, a learn is dropped and counted
    replies = list(s.get(keys.predict("a"), payload=b"\x93\x01\x02\x03", timeout=10))
    assert len(replies) == 1 and replies[0].err is not None
    assert b"foreign payload" in payload_bytes(replies[0].err.payload)
    assert fetch_stats(s, keys).invalid == 4  # the four refused predicts
    s.put(keys.learn("a"), b"not msgpack \xc1")
    assert fetch_stats(s, keys).invalid == 5  # the learn is dropped and counted (the stats get follows it)
    with pytest.raises(RemoteFieldError, match="no policy store answered"):  # nobody serves another run's keys
        RemoteField(s, Keys("rf-nobody"), "a", 5).predict(np.zeros(18))
    assert np.array_equal(remote.predict(np.full(18, 0.5)), local.predict(np.full(18, 0.5)))  # still serving
    store.send_signal(signal.SIGTERM)
    assert store.wait(20) == 0, store.log()


def test_store_batches_predicts_between_learns(monkeypatch, tmp_path):
    """A batch is served in arrival order: predicts of a field between two of its learns share one
    predict_many pass, and each answer is what serving the requests one by one would give."""
    from policy_store import service
    from wire import Learn, PredictReply, PredictRequest

    keys = Keys("batch")
    store = service.PolicyStore(
        keys, {"a": "shared", "b": "shared", "c": "solo"}, FieldParams(), snapshot_dir=tmp_path / "snap"
    )
    reference = CognitiveField(3, 2, FieldParams())
    calls = []
    real, real_one = CognitiveField.predict_many, CognitiveField.predict
    monkeypatch.setattr(CognitiveField, "predict_many", lambda self, xs: calls.append(len(xs)) or real(self, xs))

    def predict_one(self, x):  # the store predicts a request alone with predict (reference: not counted)
        if self is not reference:
            calls.append(1)
        return real_one(self, x)

    monkeypatch.setattr(CognitiveField, "predict", predict_one)
    s1, s2 = np.array([1.0, 0.0, 0.5]), np.array([0.0, 1.0, 0.5])

    def predict(agent, state, n_actions=2):
        return (service._PREDICT, FakeQuery(keys.predict(agent), PredictRequest(state, n_actions).encode()))

    def learn(agent, state, action, q):
        return (service._LEARN, keys.learn(agent), Learn(state, 2, action, q).encode())

    batch = [
        predict("a", s1),
        predict("b", s2),
        predict("c", s1),
        learn("a", s1, 0, 0.9),
        predict("b", s1),
        predict("a", s1, n_actions=3),
        (service._STATS, FakeQuery(keys.stats, b"")),
    ]
    store.handle(batch)
    queries = [item[1] for item in batch if item[0] != service._LEARN]
    assert all(q.finalised and len(q.replies) == 1 for q in queries)
    answers = [PredictReply.decode(q.replies[0][1], "k") for q in queries[:4]]
    expected_before = [reference.predict(s1), reference.predict(s2)]
    assert np.array_equal(answers[0].q, expected_before[0]) and np.array_equal(answers[1].q, expected_before[1])
    assert np.array_equal(answers[2].q, reference.predict(s1)) and answers[2].field == "solo"
    reference.learn(s1, 0, 0.9)
    assert np.array_equal(answers[3].q, reference.predict(s1)) and answers[3].n_nodes == 1
    assert sorted(calls) == [1, 1, 2]  # a+b before the learn in one pass, c alone, b after the learn (predict)
    kind, payload = queries[4].replies[0]
    assert kind == "err" and b"has state_dim 3 and n_actions 2; agent 'a' sent state_dim 3 and n_actions 3" in payload
    assert queries[5].replies[0][0] == "ok" and store.node_counts() == {"shared": 1, "solo": 0}
    assert sorted(p.name for p in store.snapshot()) == ["shared.field", "solo.field"]
    assert store.snapshot() == []  # nothing changed since


def test_store_applies_piggybacked_learns_before_the_predict():
    """A predict's learns are applied first, in order; predicts of the field that came before them do not see
    them (they are answered first, in one pass)."""
    from policy_store import service
    from wire import Learn, PredictReply, PredictRequest

    keys = Keys("piggy")
    store = service.PolicyStore(keys, {"a": "shared", "b": "shared"}, FieldParams())
    reference = CognitiveField(3, 2, FieldParams())
    s1, s2, s3 = np.array([1.0, 0.0, 0.5]), np.array([0.0, 1.0, 0.5]), np.array([0.5, 0.5, 0.5])
    learns = [Learn(s1, 2, 0, 0.9), Learn(s2, 2, 1, 0.2)]
    batch = [
        (service._PREDICT, FakeQuery(keys.predict("b"), PredictRequest(s3, 2).encode())),
        (service._PREDICT, FakeQuery(keys.predict("a"), PredictRequest(s3, 2, learns).encode())),
        (
            service._PREDICT,
            FakeQuery(keys.predict("a"), PredictRequest(s1, 2, [Learn(np.array([2.0, 0.0, 0.0]), 2, 0, 0.5)]).encode()),
        ),
    ]  # a bad learn state
    store.handle(batch)
    before = reference.predict(s3)
    for m in learns:
        reference.learn(m.state, m.action, m.q)
    (kind_b, b), (kind_a, a), (kind_bad, bad) = (q.replies[0] for _, q in batch)
    assert kind_b == kind_a == "ok" and kind_bad == "err"
    assert np.array_equal(PredictReply.decode(b, "k").q, before)
    assert np.array_equal(PredictReply.decode(a, "k").q, reference.predict(s3))
    assert PredictReply.decode(a, "k").n_nodes == reference.n_nodes == 2
    assert b"learns[0]: state values must lie in [0, 1]" in bad
    assert store.learns == store.piggybacked == 2 and store.node_counts() == {"shared": 2}  # nothing of the bad one


def test_store_callbacks_answer_inline_only_in_order():
    """A callback answers itself only while nothing is queued and the worker is idle; otherwise requests queue
    and the worker answers them in arrival order (then callbacks answer inline again)."""
    from policy_store import service
    from wire import PredictRequest

    keys = Keys("inline")
    store = service.PolicyStore(keys, {"a": "f"}, FieldParams())
    order: list[str] = []

    class Query(FakeQuery):
        def __exit__(self, *exc) -> None:
            order.append(self.name)
            super().__exit__(*exc)

    def query(name: str) -> Query:
        q = Query(keys.predict("a"), PredictRequest(np.full(3, 0.5), 2).encode())
        q.name = name
        return q

    store._arrive((service._PREDICT, query("inline1")))
    assert order == ["inline1"] and store.inline == 1
    with store._busy:  # the worker is busy (e.g. a snapshot): callbacks queue
        store._arrive((service._PREDICT, query("queued1")))
        store._arrive((service._PREDICT, query("queued2")))
        assert order == ["inline1"] and store._queued == 2
    store._arrive((service._PREDICT, query("queued3")))  # idle now, but the queue comes first
    assert order == ["inline1"] and store._queued == 3
    store._queue.put((service._STOP,))
    store._work()  # one drained batch, then the stop
    assert order == ["inline1", "queued1", "queued2", "queued3"] and store._queued == 0 and store.batches == 1
    store._arrive((service._PREDICT, query("inline2")))
    assert order[-1] == "inline2" and store.inline == 2
    big = service.PolicyStore(keys, {"a": "f"}, FieldParams(), inline_max_nodes=0)  # 0: always the worker
    big._arrive((service._PREDICT, query("worker")))
    assert big._queued == 1 and big.inline == 0


@pytest.mark.integration
@pytest.mark.parametrize("policy", ["central", "replica"])
def test_agent_exits_when_no_store_answers(router, procs, policy):
    """An agent whose predict finds no store (it was killed) exits 1 with the reason; with a replica, one whose
    store is gone for longer than --store-wait (0 here)."""
    run = f"nostore2-{policy}"
    keys = Keys(run)
    s = router.session
    store = procs.start("store", "policy_store", *store_args("vehicle"), run=run)
    agent = procs.start("agent", "agent_node", "--id", "vehicle", "--policy", policy, run=run)
    wait_tokens(s, [keys.alive_store, keys.alive_agent("vehicle")])
    members = Membership(s, keys.alive_store)
    store.kill()
    store.wait(10)
    assert not members.wait_gone([keys.alive_store], 10)
    members.close()
    s.put(keys.obs("vehicle"), Obs(1, 0, 0, 0, np.zeros(4), np.ones(3, bool)).encode())
    assert agent.wait(20) == 1, agent.log()
    assert "no policy store answered" in agent.log()


@pytest.mark.integration
def test_store_persists_and_reloads(router, procs, tmp_path):
    """Snapshots are written on shutdown (atomically) and loaded on the next start; --fresh ignores them."""
    run, snap = "persist", tmp_path / "snap"
    keys = Keys(run)
    args = store_args("a,b", None, "--sharing", "individual", "--snapshot-dir", str(snap))
    store = procs.start("store1", "policy_store", *args, run=run)
    s = router.session
    wait_tokens(s, [keys.alive_store])
    field = RemoteField(s, keys, "a", 3)
    rng = np.random.default_rng(1)
    for _ in range(50):
        field.learn(rng.random(4), int(rng.integers(3)), float(rng.random()))
    nodes = fetch_stats(s, keys).fields  # answered after the 50 learns, which came first on the same link
    assert nodes["a"] > 0 and nodes["b"] == 0
    store.send_signal(signal.SIGTERM)
    assert store.wait(20) == 0, store.log()
    assert sorted(p.name for p in snap.iterdir()) == ["a.field"]  # no temporary file left
    assert CognitiveField.from_bytes((snap / "a.field").read_bytes()).n_nodes == nodes["a"]
    members = Membership(s, keys.alive_store)
    assert not members.wait_gone([keys.alive_store], 10)
    store = procs.start("store2", "policy_store", *args, run=run)
    assert not members.wait_for([keys.alive_store], 30)
    assert fetch_stats(s, keys).fields == nodes
    store.send_signal(signal.SIGINT)
    assert store.wait(20) == 0, store.log()
    assert not members.wait_gone([keys.alive_store], 10)
    store = procs.start("store3", "policy_store", *args, "--fresh", run=run)
    assert not members.wait_for([keys.alive_store], 30)
    members.close()
    assert fetch_stats(s, keys).fields == {"a": 0, "b": 0}
    store.send_signal(signal.SIGTERM)
    assert store.wait(20) == 0


# ---------------------------------------------------------------------------------------------- whole runs


@pytest.mark.slow
@pytest.mark.integration
def test_cli_minefield_run_writes_the_contract(tmp_path):
    """`falconet run minefield` (distributed is the default) completes; every process exits 0."""
    out = tmp_path / "mf"
    proc = run_falconet(
        "run", "minefield", "--trials", "25", "--seeds", "2", "--out", str(out), "--run", "cli", timeout=110
    )
    assert proc.returncode == 0, proc.stderr
    assert "trial 25/25" in proc.stderr and "(distributed)" in proc.stderr
    summary = check_results_contract(out, 25, [0, 1], "distributed")
    assert summary["params"]["rho"] == [0.2, 0.2, 0.9] and summary["env_steps_per_s"] > 0
    worlds = json.loads((out / "distributed.json").read_text())["worlds"]
    assert [w["run"] for w in worlds] == ["cli-s0", "cli-s1"] and all(w["missing"] == 0 for w in worlds)
    for seed in (0, 1):  # each seed is its own run, with its own logs, rows and store snapshot
        logs = out / "logs" / f"cli-s{seed}"
        assert {"store.log", "world.log", "agent-vehicle.log", "rows.jsonl"} <= {p.name for p in logs.iterdir()}
        assert (out / "snapshots" / f"cli-s{seed}" / "shared.field").exists()


@pytest.mark.slow
@pytest.mark.integration
@pytest.mark.skipif(not {"herding", "traffic"} & set(DOMAINS), reason="no 3-agent research domain yet")
def test_three_agent_domain_runs(router, tmp_path):
    domain = "herding" if "herding" in DOMAINS else "traffic"
    config = RunConfig(domain, trials=4, mode="distributed", out=str(tmp_path / domain))
    results, summaries = run_distributed(config, DistributedOptions(connect=[router.endpoint], run=f"{domain}3"))
    (result,) = results
    assert len(result.rows) == 4 and summaries[0]["missing"] == 0
    assert result.decisions >= 3 * result.rows[0].steps and result.env_steps == sum(r.steps for r in result.rows)


@pytest.mark.slow
@pytest.mark.integration
@pytest.mark.parametrize("sharing", ["shared", "individual"])
def test_policy_mapping_on_three_agents(router, tmp_path, sharing):
    """shared: every agent's learns land in one field; individual: one field per agent."""
    config = RunConfig(
        "echo",
        trials=15,
        mode="distributed",
        sharing=sharing,
        out=str(tmp_path / sharing),
        domain_options={"n_agents": 3},
    )
    (result,), (summary,) = run_distributed(config, DistributedOptions(connect=[router.endpoint], run=f"map-{sharing}"))
    if sharing == "shared":
        assert list(result.field_nodes) == ["shared"] and result.field_nodes["shared"] > 0
    else:
        assert sorted(result.field_nodes) == ["agent_0", "agent_1", "agent_2"]
        assert all(n > 0 for n in result.field_nodes.values())
    assert result.rows[-1].nodes == sum(result.field_nodes.values())
    assert summary["decisions"] == 3 * 10 * 15 and summary["missing"] == 0


@pytest.mark.slow
@pytest.mark.integration
@pytest.mark.parametrize("policy", ["central", "replica"])
def test_distributed_learns_like_inprocess(router, tmp_path, policy):
    """Same seed, same 300 minefield trials: same columns, and (with no missing action) the very same trials.

    The stated tolerance for comparable learning is |final success difference| <= 0.1; a distributed run
    without missing actions computes exactly what the in-process runner computes (same worlds, same learner
    RNG, the store applies each agent's messages in its order; a replica with --max-lag 0 predicts only once
    every learn of its agent is in it), so it is checked to be identical.
    """
    config = RunConfig("minefield", trials=300, mode="distributed", out=str(tmp_path / "d"))
    options = DistributedOptions(connect=[router.endpoint], run=f"cmp-{policy}", policy=policy, max_lag=0)
    (dist,), (summary,) = run_distributed(config, options)
    if policy == "replica":
        (figures,) = summary["replica"].values()
        assert figures["lag"]["max"] == 0 and figures["predicts"] == dist.decisions
    (local,) = run_inprocess(RunConfig("minefield", trials=300))
    final = [np.mean([r.success for r in res.rows[-30:]]) for res in (dist, local)]
    assert abs(final[0] - final[1]) <= 0.1, final
    if summary["missing"] == 0:
        strip = lambda res: [(r.trial, r.success, r.steps, r.nodes, round(r.epsilon, 12)) for r in res.rows]  # noqa
        assert strip(dist) == strip(local)
        assert dist.field_nodes == local.field_nodes and dist.decisions == local.decisions
    from launch.results import write_results

    write_results(tmp_path / "d", {**config.to_dict(), "params": config.params.to_dict()}, [dist], 1.0)
    assert list(read_csv(tmp_path / "d" / "trials.csv")[0]) == TRIAL_COLUMNS


# ---------------------------------------------------------------------------------------------- membership


@pytest.mark.integration
def test_world_waits_for_a_late_agent(router, procs, trial_rows):
    run = "late"
    keys = Keys(run)
    s = router.session
    rows = trial_rows(keys)
    params = RunConfig("minefield").params
    procs.start("store", "policy_store", *store_args("vehicle", params), run=run)
    world = procs.start(
        "world", "world_server", "--domain", "minefield", "--trials", "5", "--join-timeout", "60", run=run
    )
    wait_tokens(s, [keys.alive_store, keys.alive_world])
    # the world is up and the store too, but no agent: nothing is played
    assert world.poll() is None and rows.empty()
    agent = procs.start("agent", "agent_node", "--id", "vehicle", run=run)
    assert world.wait(60) == 0, world.log()
    assert agent.wait(20) == 0, agent.log()
    got = [rows.get(timeout=10) for _ in range(5)]
    assert [r.trial for r in got] == [1, 2, 3, 4, 5] and all(r.missing == 0 for r in got)


@pytest.mark.slow
@pytest.mark.integration
def test_world_stops_waiting_for_an_agent_that_is_gone(procs, trial_rows):
    """An agent killed mid-run: its liveliness token goes and the world stops waiting for it at once (not after
    the 30 s action timeout); the other agent plays on and the gone one's actions count as missing."""
    run = "gone"
    keys = Keys(run)
    rows = trial_rows(keys)
    procs.start("store", "policy_store", *store_args("agent_0,agent_1"), run=run)
    agents = [procs.start(f"agent{i}", "agent_node", "--id", f"agent_{i}", run=run) for i in range(2)]
    world = procs.start(
        "world",
        "world_server",
        "--domain",
        "echo",
        "--options",
        '{"n_agents": 2}',
        "--trials",
        "200",
        "--action-timeout",
        "30",
        run=run,
    )
    rows.get(timeout=60)  # under way
    agents[1].kill()
    start = time.monotonic()
    assert world.wait(60) == 0, world.log()
    assert time.monotonic() - start < 25, "the world waited for the gone agent"
    assert agents[0].wait(20) == 0, agents[0].log()
    assert "agent 'agent_1' is gone" in world.log()
    got = [rows.get(timeout=10) for _ in range(199)]
    assert got[-1].trial == 200 and got[-1].missing == 10  # agent_1's ten actions of the last trial


@pytest.mark.slow
@pytest.mark.integration
def test_agent_that_never_comes_is_a_clear_error(tmp_path):
    """The launcher's world waits --join-timeout for a remote agent that never joins, then everything stops."""
    out = tmp_path / "never"
    start = time.monotonic()
    proc = run_falconet(
        "run",
        "minefield",
        "--trials",
        "5",
        "--out",
        str(out),
        "--run",
        "never",
        "--remote-agents",
        "vehicle",
        "--join-timeout",
        "3",
        timeout=90,
    )
    assert proc.returncode == 1, proc.stderr
    assert "agent 'vehicle' never came (waited 3 s" in proc.stderr, proc.stderr
    assert time.monotonic() - start < 60
    assert not (out / "trials.csv").exists()


@pytest.mark.integration
@pytest.mark.slow
def test_world_aborts_when_the_store_never_comes(router, procs):
    run = "nostore"
    world = procs.start(
        "world", "world_server", "--domain", "echo", "--options", '{"n_agents": 2}', "--join-timeout", "2", run=run
    )
    assert world.wait(30) == 3
    text = world.log()
    assert "the policy store, agent 'agent_0', agent 'agent_1' never came (waited 2 s" in text, text


@pytest.mark.integration
def test_sigterm_to_the_launcher_leaves_no_process(router, tmp_path, trial_rows):
    run = "term"
    keys = Keys(f"{run}-s0")
    rows = trial_rows(keys)
    launcher = subprocess.Popen(
        falconet(
            "run",
            "echo",
            "--trials",
            "100000",
            "--option",
            "n_agents=3",
            "--out",
            str(tmp_path / "t"),
            "--run",
            run,
            "--connect",
            router.endpoint,
        ),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        rows.get(timeout=60)  # the run is under way: store, world and 3 agents are up
        pids = children(launcher.pid)
        assert len(pids) == 5, pids
        launcher.send_signal(signal.SIGTERM)
        _, err = launcher.communicate(timeout=60)
        assert launcher.returncode == 130, err
        assert "interrupted" in err
        assert [pid for pid in pids if alive(pid)] == []
        members = Membership(router.session, keys.alive_all)
        assert members.alive() == set()
        members.close()
    finally:
        stop(launcher)


@pytest.mark.integration
def test_control_done_ends_an_agent(router, procs):
    """An agent exits 0 on the control 'done' message (and logs bad payloads without dying)."""
    run = "ctl"
    keys = Keys(run)
    s = router.session
    procs.start("store", "policy_store", *store_args("vehicle"), run=run)
    agent = procs.start("agent", "agent_node", "--id", "vehicle", run=run)
    wait_tokens(s, [keys.alive_store, keys.alive_agent("vehicle")])
    s.put(keys.obs("vehicle"), b"garbage")
    s.put(keys.control, Control("done").encode())
    assert agent.wait(20) == 0, agent.log()
    assert "observation dropped: bad payload on falconet/ctl/obs/vehicle: not valid msgpack" in agent.log()


@pytest.mark.slow
@pytest.mark.integration
def test_bench_bus_smoke():
    """`falconet bench bus` in miniature: raw latencies, the floor and one system run over clients and over
    peers, positive and formatted; with --budget, the patterns whose agents spend the work they were given."""
    from launch.tools.bench_bus import BUDGET_AGENTS, BUDGET_PATTERNS, SYSTEM_MODES, bench_bus, format_bus

    work_us = 300.0
    result = bench_bus((1,), seconds=0.2, trials=3, budget=(work_us,))
    raw = result["raw"]
    for name in (
        "pubsub_one_way",
        "pubsub_round_trip",
        "router_get_round_trip",
        "get_round_trip",
        "peer_get_round_trip",
    ):
        assert raw[name]["n"] > 10 and 0 < raw[name]["p50_ms"] <= raw[name]["p99_ms"]
    rows = [(f["transport"], f["pattern"]) for f in result["floor"]]
    assert rows == [
        ("client", "bare"),
        ("peer", "bare"),
        ("peer", "replica"),
        ("peer", "relay"),
        ("peer", "relay-work"),
        ("peer", "relay-binary"),
    ]
    for floor in result["floor"]:
        assert floor["agents"] == 1 and floor["n"] > 10 and 0 < floor["p50_ms"] <= floor["p99_ms"]
    assert [s["options"] for s in result["system"]] == [options for _, options in SYSTEM_MODES]
    for system in result["system"]:
        assert system["agents"] == 1 and system["env_steps"] == 30 and system["env_steps_per_s"] > 0
        assert system["missing"] == 0
    assert result["targets"] == {}  # no 3-agent row
    text = format_bus(result)
    assert "client -> router -> client (R)" in text and "floor step: world -> N agents" in text
    assert "peers, relay pattern" in text and "peers, relay-binary pattern" in text
    if Path("/proc/self/task").exists():  # Linux: every process's context switches per env step
        assert all(s["switches_per_step"]["world"] > 0 for s in result["system"])
        assert "context switches per env step" in text
    for system in result["system"]:  # every process timed its callbacks (CALLBACK_CPU_ENV) and wrote them
        assert {"world_ms", "store_ms", "agents_ms"} <= system["callback_cpu_per_step"].keys()
        assert all(v > 0 for v in system["callback_cpu_per_step"].values())
    assert "CPU per env step in falconet's callbacks" in text
    budget = result["budget"]
    assert [(r["pattern"], r["work_us"]) for r in budget] == [("bare", 0.0)] + [(p, work_us) for p in BUDGET_PATTERNS]
    for row in budget[1:]:
        assert row["agents"] == BUDGET_AGENTS and row["step_ratio"] > 0 and row["rate_ratio"] > 0
        if "cpu_per_step" in row:  # Linux: every agent spent the work on every observation (/proc counts in ticks)
            assert row["cpu_per_step"]["agents_ms"] >= 0.5 * BUDGET_AGENTS * work_us / 1e3
    assert f"budget ({BUDGET_AGENTS} agents, peers)" in text and "relay          300" in text
