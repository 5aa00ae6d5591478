"""Smoke tests of the engine benchmark (tiny budgets, no timing thresholds)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from launch.tools.bench_engine import N_ACTIONS, STATE_DIM, Nodes, _falcon_holding, bench_engine, format_engine_table


def test_bench_engine_rows_have_positive_rates() -> None:
    rows = bench_engine((10, 50), seconds=0.05, artlib=False)
    assert [r["nodes"] for r in rows] == [10, 50]
    for row in rows:
        assert {
            "nodes",
            "falconet_build_s",
            "falconet_predict_per_s",
            "falconet_predict_calls",
            "falconet_learn_per_s",
            "falconet_learn_calls",
            "falconet_nodes_after_learn",
            "artlib_predict_per_s",
            "artlib_learn_per_s",
            "predict_ratio",
            "learn_ratio",
            "artlib_skipped",
        } <= row.keys()
        for key in ("falconet_predict_per_s", "falconet_learn_per_s"):
            assert isinstance(row[key], float) and math.isfinite(row[key]) and row[key] > 0
        assert row["falconet_predict_calls"] >= 1 and row["falconet_learn_calls"] >= 1
        assert row["falconet_nodes_after_learn"] == row["nodes"]
        assert row["artlib_predict_per_s"] is None and row["predict_ratio"] is None
        assert row["artlib_skipped"]
    table = format_engine_table(rows)
    assert "falconet predict/s" in table and "machine:" in table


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
