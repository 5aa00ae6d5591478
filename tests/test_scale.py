"""`falconet scale`: the files and columns it writes from tiny runs, the world rules, and the predictions judged
on hand-made rows."""

from __future__ import annotations

import csv
import json
from pathlib import Path
from typing import Any

import pytest

from launch.cli import main
from launch.tools.scale import (
    PLOTS,
    ROW_COLUMNS,
    herding_world,
    parse_sizes,
    predictions,
    traffic_world,
    world_options,
)
from world_server.domains import make


def test_scale_writes_rows_aggregates_and_figures(tmp_path: Path) -> None:
    out = tmp_path / "scale"
    trials = 10
    only = "herding-nam-shared,herding-cat-shared,traffic-individual"
    args = ["scale", "--sizes", "3,4", "--trials", str(trials), "--seeds", "2", "--only", only, "--workers", "1"]
    args += ["--out", str(out)]
    assert main(args) == 0
    with open(out / "scale.csv", newline="") as fh:
        reader = csv.DictReader(fh)
        assert tuple(reader.fieldnames or ()) == ROW_COLUMNS
        rows = list(reader)
    report = json.loads((out / "scale.json").read_text())
    expected = sum(len(teams) for teams in report["settings"].values()) * 2
    assert len(rows) == expected and expected > 0
    assert {r["team"] for r in rows} == {"3", "4"}
    assert {r["domain"] for r in rows} == {"herding", "traffic"}
    for r in rows:
        assert 0.0 <= float(r["final_success"]) <= 1.0
        for measure in ("trials_to_80", "trials_to_50"):
            assert r[measure] == "" or 100 <= float(r[measure]) <= trials
        assert float(r["nodes_total"]) > 0
        assert float(r["nodes_per_agent"]) * int(r["team"]) == pytest.approx(float(r["nodes_total"]))
        assert int(r["fields"]) == (1 if r["sharing"] == "shared" else int(r["team"]))
    for a in report["aggregates"]:
        for m in ("final_success", "nodes_total", "nodes_per_agent"):
            low, high = a[m]["ci"]
            assert low <= a[m]["mean"] <= high
    assert report["predictions"], "the predictions are judged whenever their runs are there"
    for stem, _, _ in PLOTS:
        assert (out / f"{stem}.png").stat().st_size > 1000
    assert (out / "scale.md").read_text().startswith("| team | setting |")
    assert (out / "runs" / "herding-nam-shared-n4" / "trials.csv").exists()
    # a second call reuses every run of the first
    assert main(args + ["--reuse", str(out)]) == 0
    assert len(json.loads((out / "scale.json").read_text())["reused"]) == expected // 2


def test_world_rules_keep_the_default_world_at_the_default_team() -> None:
    assert world_options("herding", 3) == {"sheep_model": "flee", "frame": "world", "team_weight": 1.0}  # PINNED
    assert herding_world(24) == {"shepherds": 24, "sheep": 4, "size": 45}
    for team, grid in ((3, "grid:2x2"), (6, "grid:3x2"), (12, "grid:4x4"), (24, "grid:7x7")):
        assert traffic_world(team) == {"vehicles": team, "map": grid}  # 2W + 2H - 4 cities: 4, 6, 12, 24
        for domain in ("herding", "traffic"):
            make(domain, **world_options(domain, team)).close()


def test_bad_sizes_are_refused() -> None:
    for text in ("", "3,x", "0,3", "3,3"):
        with pytest.raises(ValueError, match="--sizes"):
            parse_sizes(text)
    assert parse_sizes("12,3") == (3, 12)


def _rows(setting: str, team: int, nodes: float, t80: float | None) -> list[dict[str, Any]]:
    return [
        {
            "setting": setting,
            "team": team,
            "seed": seed,
            "nodes_per_agent": nodes * (1 + 0.01 * seed),
            "trials_to_80": None if t80 is None else t80 * (1 + 0.01 * seed),
            "trials_to_50": None if t80 is None else t80 / 2 * (1 + 0.01 * seed),
        }
        for seed in range(3)
    ]


def test_predictions_hold_and_fail_on_hand_made_rows() -> None:
    rows = (
        _rows("herding-nam-shared", 3, 100, None)
        + _rows("herding-nam-shared", 24, 120, None)
        + _rows("herding-cat-shared", 3, 1000, None)
        + _rows("herding-cat-shared", 24, 5000, None)
        + _rows("traffic-shared", 3, 50, 500)
        + _rows("traffic-individual", 3, 50, 600)
        + _rows("traffic-shared", 24, 50, 900)
        + _rows("traffic-individual", 24, 50, 800)
    )
    found = {p["statistic"]: p for p in predictions(rows, 1000)}
    assert found["herding: NAM / CAT growth of nodes per agent, 3 -> 24 shepherds (shared)"]["holds"] is True
    assert found["traffic: shared / individual trials_to_80 at 3"]["holds"] is True
    assert found["traffic: shared / individual trials_to_80 at 24"]["holds"] is False
    assert found["traffic: the shared / individual trials_to_80 ratio at 24 over that at 3"]["holds"] is False
    assert found["traffic: shared / individual trials_to_50 at 3"]["holds"] is True
    assert not any(name.startswith("herding: shared") for name in found)  # no individual herding rows
