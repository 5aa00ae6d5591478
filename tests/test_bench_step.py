"""Smoke test of the step benchmark (a tiny budget, no timing thresholds)."""

from __future__ import annotations

import json
import math

import pytest

from launch.cli import main
from launch.tools.bench_step import CONFIGS, PARTS, bench_step, format_table


def test_bench_step_rows_split_every_configuration(tmp_path, capsys) -> None:
    out = tmp_path / "step.json"
    assert main(["bench", "step", "--trials", "1", "--json", str(out)]) == 0
    rows = json.loads(out.read_text())
    assert [r["config"] for r in rows] == list(CONFIGS)
    for row in rows:
        assert row["steps"] >= 1 and row["decisions"] >= row["steps"]
        assert math.isfinite(row["steps_per_s"]) and row["steps_per_s"] > 0
        for part in PARTS:
            assert math.isfinite(row[f"{part}_us"]) and row[f"{part}_us"] >= 0
        assert row["field_us"] > 0 and row["sensing_us"] > 0
        assert math.isfinite(row["first_trial_ms"]) and row["first_trial_ms"] > 0
    printed = capsys.readouterr().out
    assert "herding-joint" in printed and "learner/dec" in printed and "first ms" in printed


def test_bench_step_same_trials_in_both_passes() -> None:
    """The plain and the timed pass play the same seeded trials (bench_config checks the step counts)."""
    (row,) = bench_step(["herding-nam"], 2)
    assert row["trials"] == 2 and row["steps"] > 2
    assert "herding-nam" in format_table([row])


def test_bench_step_rejects_bad_input() -> None:
    with pytest.raises(ValueError, match="unknown configuration nope"):
        bench_step(["nope"], 1)
    with pytest.raises(ValueError, match="--trials"):
        bench_step(["minefield"], 0)
