"""Smoke tests of the engine benchmark (tiny budgets, no timing thresholds)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from launch.tools.bench_engine import (
    CONFIGS,
    N_ACTIONS,
    STATE_DIM,
    Nodes,
    _falcon_holding,
    _random_nodes,
    bench_engine,
    field_holding,
    format_engine_table,
)
from policy_store.field import CognitiveField


def test_bench_engine_rows_have_positive_times() -> None:
    rows = bench_engine((10, 50), seconds=0.05, artlib=False, reference=True)
    assert [(r["config"], r["nodes"]) for r in rows] == [(c, n) for c in CONFIGS for n in (10, 50)]
    for row in rows:
        assert {
            "config",
            "nodes",
            "build_s",
            "predict_us",
            "learn_us",
            "limit_us",
            "predict_limit",
            "learn_limit",
            "nodes_after_learn",
            "reference_predict_us",
            "reference_learn_us",
            "predict_speedup",
            "learn_speedup",
            "artlib_predict_us",
            "artlib_learn_us",
            "predict_ratio",
            "learn_ratio",
            "artlib_skipped",
        } <= row.keys()
        for key in ("predict_us", "learn_us", "limit_us", "reference_predict_us", "reference_learn_us"):
            assert isinstance(row[key], float) and math.isfinite(row[key]) and row[key] > 0
        assert row["predict_limit"] == row["predict_us"] / row["limit_us"]
        assert row["nodes_after_learn"] == row["nodes"]
        assert row["artlib_predict_us"] is None and row["predict_ratio"] is None
        assert row["artlib_skipped"]
    table = format_engine_table(rows)
    assert "predict us" in table and "herding" in table and "machine:" in table


@pytest.mark.parametrize("config", list(CONFIGS))
def test_bench_field_holds_the_nodes_it_was_given(config: str) -> None:
    """field_holding loads exactly the random nodes (herding: distinct (state, action) pairs), and every state
    lies in [0, 1] with the configuration's dimension."""
    nodes = _random_nodes(config, 300, np.random.default_rng(1))
    field = field_holding(CognitiveField, CONFIGS[config].params, nodes)
    ws, wa, wr = field.templates()
    assert np.array_equal(ws, nodes.states) and np.array_equal(wa.argmax(axis=1), nodes.actions)
    assert np.array_equal(wr[:, 0], nodes.values) and ws.shape[1] == CONFIGS[config].state_dim
    assert np.all((ws >= 0) & (ws <= 1))
    if config == "herding":
        assert len({(s.tobytes(), a) for s, a in zip(nodes.states, nodes.actions)}) == 300


def test_artlib_shortcut_build_equals_fitting_one_by_one() -> None:
    """The benchmark commits artlib nodes without their (failing) search; the model must equal a real fit."""
    art = pytest.importorskip("artlib")
    rng = np.random.default_rng(3)
    nodes = Nodes(rng.random((40, STATE_DIM)), rng.integers(N_ACTIONS, size=40), rng.random(40))
    fast = _falcon_holding(art, nodes)
    slow = _falcon_holding(art, Nodes(nodes.states[:1], nodes.actions[:1], nodes.values[:1]))
    s, a, r = slow.prepare_data(nodes.states, np.eye(N_ACTIONS)[nodes.actions], nodes.values[:, None])
    for i in range(1, len(s)):
        slow.partial_fit(s[i : i + 1], a[i : i + 1], r[i : i + 1])
    for k in range(3):
        assert np.array_equal(np.array(fast.fusion_art.modules[k].W), np.array(slow.fusion_art.modules[k].W))
    assert np.array_equal(fast.fusion_art.labels_, slow.fusion_art.labels_)
    query = slow.fusion_art.modules[0].prepare_data(rng.random((1, STATE_DIM)))[0]
    assert np.array_equal(
        fast.get_actions_and_rewards(query, np.eye(N_ACTIONS))[1],
        slow.get_actions_and_rewards(query, np.eye(N_ACTIONS))[1],
    )


def test_bench_scale_reports_cost_per_agent_and_the_acceptance_lines(tmp_path) -> None:
    """Two tiny distributed echo runs (real processes over a real router): every figure is there and the
    acceptance compares the larger team with the smaller."""
    import json

    from launch.tools.bench_scale import CPU_RATIO_LIMIT, RSS_LIMIT_MB, scale_main

    out = tmp_path / "scale.json"
    assert scale_main(["--agents", "1", "2", "--domains", "echo", "--trials", "40", "--json", str(out)]) == 0
    result = json.loads(out.read_text())
    assert result["placement"] == "every process on this host"
    assert [r["agents"] for r in result["runs"]] == [1, 2]
    for r in result["runs"]:
        assert r["missing"] == 0 and r["decisions_per_s"] > 0
        assert r["memory_mb"]["agents"]["processes"] == r["agents"]
        assert 0 < r["memory_mb"]["agents"]["uss_max"] <= r["memory_mb"]["agents"]["rss_max"]
        assert {"world", "store"} <= r["memory_mb"].keys()
        assert r["replica_lag"]["max"] is not None and r["replica_lag"]["max"] >= 0
    checks = {a["check"]: a for a in result["acceptance"]}
    assert checks["agent RSS (MB), largest process"]["limit"] == RSS_LIMIT_MB
    if result["runs"][0]["cpu_per_decision"]:  # the runs outlasted a sample of /proc
        ratio = checks["CPU per decision, 2 / 1 agents"]
        assert ratio["limit"] == CPU_RATIO_LIMIT and ratio["value"] > 0


@pytest.mark.parametrize("pattern", ["relay-work", "relay-binary"])
def test_relay_work_codecs_carry_a_step_and_a_delta_rebuilds_the_store_field(pattern: str) -> None:
    """Both codecs of the relay-work patterns round-trip an observation, an action and a learn batch, and the
    store's deltas, written into a replica, give it the store's field bit for bit."""
    from launch.tools.relay_work import CODECS, Learns, StepAct, StepObs, pack, unpack
    from policy_store.params import FieldParams

    codec = CODECS[pattern]
    assert unpack(pack(b"ab", b"", b"c")) == [b"ab", b"", b"c"]
    obs = StepObs(3, 4, 1.0, False, 0.0, np.array([0.0, 1.0, 0.0]), np.array([1, 1, 0], np.int8))
    back = codec.read_obs(codec.obs(obs, 0))
    assert (back.trial, back.step, back.reward, back.done) == (3, 4, 1.0, False)
    assert np.array_equal(back.state, obs.state) and np.array_equal(back.mask, obs.mask)
    assert codec.read_act(codec.act(obs, StepAct(2, 0.25))) == StepAct(2, 0.25)
    rng = np.random.default_rng(0)
    store, replica = CognitiveField(3, 3, FieldParams()), CognitiveField(3, 3, FieldParams())
    for seq in range(1, 21):
        learns = [(np.eye(3)[rng.integers(3)], int(rng.integers(3)), float(rng.random())) for _ in range(3)]
        batch = codec.read_learns(codec.learns(Learns(1, 3 * seq - 2, 3, 3, learns)))
        assert (batch.source, batch.first, len(batch.learns)) == (1, 3 * seq - 2, 3)
        changed = {store.learn(s, a, q): None for s, a, q in batch.learns}
        replica.set_nodes(*codec.read_delta(codec.delta(seq, store, list(changed), {1: 3 * seq})))
    assert replica.n_nodes == store.n_nodes
    assert all(np.array_equal(replica.node_weights(j), store.node_weights(j)) for j in range(store.n_nodes))


def test_bench_bus_refuses_a_work_budget_it_cannot_run() -> None:
    from launch.tools.bench_bus import bench_floor, bus_main

    with pytest.raises(ValueError, match="--budget values must lie in"):
        bus_main(["--budget", "0"])
    with pytest.raises(ValueError, match="work_us must lie in"):
        bench_floor(None, "tcp/127.0.0.1:1", 3, 1.0, "peer", "relay-work", work_us=10.0)  # type: ignore[arg-type]
