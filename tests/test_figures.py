"""`falconet figures`: the files it writes, and the claim checks on hand-made summaries."""

from __future__ import annotations

import csv
import json

import pytest

from launch.cli import main
from launch.tools.figures import EXPERIMENTS, FIGURES, check_claims


def _summary(final: float, t80: float | None, total: float, largest: float) -> dict:
    return {"final_success": final, "trials_to_80": t80, "nodes_total_final": total, "nodes_max_field_final": largest}


def _paper_like() -> dict[str, dict]:
    return {
        "herding-nam": _summary(0.9, 500, 900, 900),
        "herding-cat": _summary(0.6, None, 1500, 1500),
        "herding-joint": _summary(0.1, None, 5000, 5000),
        "traffic-shared": _summary(0.95, 300, 1000, 1000),
        "traffic-individual": _summary(0.9, 600, 1600, 420),
    }


def test_claims_hold_on_paper_like_numbers() -> None:
    claims = check_claims(_paper_like())
    assert len(claims) == 7
    assert all(c["holds"] for c in claims), [c for c in claims if not c["holds"]]


@pytest.mark.parametrize(
    "run, change, claim_index",
    [
        ("herding-nam", {"final_success": 0.79}, 0),
        ("herding-cat", {"final_success": 0.95}, 1),  # CAT above NAM
        ("herding-cat", {"final_success": 0.45}, 1),  # CAT does not learn
        ("herding-joint", {"final_success": 0.7}, 2),  # joint above CAT
        ("herding-cat", {"nodes_total_final": 800}, 3),  # CAT smaller than NAM
        ("traffic-shared", {"trials_to_80": 400}, 4),  # 400 / 600 = 0.67 > 0.6
        ("traffic-individual", {"nodes_total_final": 1200}, 5),  # 1.2 x shared
        ("traffic-individual", {"nodes_max_field_final": 1000}, 6),
    ],
)
def test_each_claim_fails_when_its_numbers_do_not_hold(run, change, claim_index) -> None:
    summaries = _paper_like()
    summaries[run] = {**summaries[run], **change}
    holds = [c["holds"] for c in check_claims(summaries)]
    assert holds[claim_index] is False
    assert sum(h is False for h in holds) == 1


def test_trials_to_80_never_reached_is_not_applicable() -> None:
    summaries = _paper_like()
    summaries["traffic-individual"] = {**summaries["traffic-individual"], "trials_to_80": None}
    claim = check_claims(summaries)[4]
    assert claim["holds"] is None and "never" in claim["measured"]


@pytest.mark.slow
def test_figures_command_writes_pngs_csvs_table_and_runs(tmp_path, capsys) -> None:
    out = tmp_path / "fig"
    assert main(["figures", "--trials", "12", "--seeds", "2", "--workers", "1", "--out", str(out)]) == 0
    for stem, column, names in FIGURES:
        assert (out / f"{stem}.png").stat().st_size > 1000
        with open(out / f"{stem}.csv", newline="") as fh:
            rows = list(csv.reader(fh))
        labels = {e.name: e.label for e in EXPERIMENTS}
        assert rows[0] == ["trial"] + [f"{labels[n]} {k}" for n in names for k in ("mean", "min", "max")]
        expected_rows = 1 if column == "success" else 12  # 12 trials: one full moving-average window
        assert len(rows) - 1 == expected_rows
    report = json.loads((out / "figures.json").read_text())
    assert set(report["runs"]) == {e.name for e in EXPERIMENTS} and len(report["claims"]) == 7
    for e in EXPERIMENTS:
        summary = json.loads((out / "runs" / e.name / "summary.json").read_text())
        assert (summary["domain"], summary["sharing"]) == (e.domain, e.sharing)
        assert len(summary["seeds"]) == 2
    table = (out / "results.md").read_text()
    assert "| herding-joint |" in table and "| claim (the paper's) |" in table
    assert "claims hold" in capsys.readouterr().out


def test_figures_rejects_bad_counts(capsys) -> None:
    assert main(["figures", "--trials", "0"]) == 2
    assert "--trials must be a positive integer" in capsys.readouterr().err


@pytest.mark.slow
def test_figures_reuse_copies_identical_runs_and_reruns_changed_ones(tmp_path, capsys) -> None:
    """--reuse: a run recorded with exactly this configuration is copied, one whose recorded configuration
    differs (here herding-nam's eta) is run again; the curves come out the same either way."""
    first, second = tmp_path / "first", tmp_path / "second"
    args = ["figures", "--trials", "12", "--seeds", "1", "--workers", "1"]
    assert main(args + ["--out", str(first)]) == 0
    changed = first / "runs" / "herding-nam" / "summary.json"
    summary = json.loads(changed.read_text())
    summary["params"]["eta"] = 0.99
    changed.write_text(json.dumps(summary))
    assert main(args + ["--out", str(second), "--reuse", str(first)]) == 0
    report = json.loads((second / "figures.json").read_text())
    assert set(report["reused"]) == {e.name for e in EXPERIMENTS} - {"herding-nam"}

    def trials(out, name, strip_wall):
        with open(out / "runs" / name / "trials.csv", newline="") as fh:
            return [row[:-1] if strip_wall else row for row in csv.reader(fh)]  # wall_s is the last column

    for e in EXPERIMENTS:  # copied byte for byte, or (deterministic) rerun to the same trials but wall time
        rerun = e.name == "herding-nam"
        assert trials(second, e.name, rerun) == trials(first, e.name, rerun)
    assert json.loads((second / "runs" / "herding-nam" / "summary.json").read_text())["params"]["eta"] != 0.99
    for stem, _column, _names in FIGURES:
        assert (second / f"{stem}.csv").read_text() == (first / f"{stem}.csv").read_text()
    assert "Reused from an identical earlier run" in (second / "results.md").read_text()
