"""`falconet figures`: the files it writes, and the claims judged by their bootstrap intervals on hand-made
summaries."""

from __future__ import annotations

import csv
import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from launch.cli import main
from launch.tools.figures import (
    CURVE_CSV_COLUMNS,
    EXPERIMENTS,
    FIGURES,
    check_claims,
    configs,
    markdown,
    merged,
    parse_overrides,
    preset_overrides,
    select,
)

SPREAD = np.array([-0.02, -0.01, 0.0, 0.01, 0.02])  # per-seed values spread +-2% around a run's mean


def _run(final: float, t80: float | None, total: float, largest: float | None = None) -> dict:
    """A summary.json of five seeds whose per-seed values spread by SPREAD around the given means; t80 None: no
    seed reaches 0.8; `largest`: the largest field, the other nodes in as few equal smaller fields as fit
    (without it one field holds every node)."""
    big = total if largest is None else largest
    others = int(np.ceil((total - big) / big))  # fields beside the largest, each of (total - big) / others
    return {
        "seeds": [0, 1, 2, 3, 4],
        "trials": 3000,
        "final_success_per_seed": [final * (1 + d) for d in SPREAD],
        "trials_to_80_per_seed": [None if t80 is None else t80 * (1 + d) for d in SPREAD],
        "field_nodes_final": [
            {"largest": big * (1 + d), **{f"f{i}": (total - big) * (1 + d) / others for i in range(others)}}
            for d in SPREAD
        ],
    }


PAPER_LIKE: dict[str, dict[str, Any]] = {
    "herding-nam": {"final": 0.9, "t80": 500, "total": 900},
    "herding-cat": {"final": 0.6, "t80": None, "total": 1500},
    "herding-joint": {"final": 0.1, "t80": None, "total": 5000},
    "traffic-shared": {"final": 0.95, "t80": 300, "total": 1000},
    "traffic-individual": {"final": 0.9, "t80": 600, "total": 1600, "largest": 420},
}


def _summaries(**changes: dict) -> dict[str, dict]:
    return {name: _run(**{**args, **changes.get(name.replace("-", "_"), {})}) for name, args in PAPER_LIKE.items()}


def test_claims_hold_on_paper_like_numbers() -> None:
    claims = check_claims(_summaries())
    assert len(claims) == 7
    assert all(c["holds"] for c in claims), [c for c in claims if not c["holds"]]
    for c in claims:
        for b in c["bounds"]:
            assert b["ci"][0] <= b["estimate"] <= b["ci"][1]


@pytest.mark.parametrize(
    "run, change, claim_index",
    [
        ("herding_nam", {"final": 0.79}, 0),
        ("herding_cat", {"final": 0.95}, 1),  # CAT above NAM
        ("herding_cat", {"final": 0.45}, 1),  # CAT does not learn
        ("herding_joint", {"final": 0.7}, 2),  # joint above CAT
        ("herding_joint", {"final": 0.0}, 2),  # joint learns nothing
        ("herding_cat", {"total": 800}, 3),  # CAT smaller than NAM
        ("traffic_shared", {"t80": 400}, 4),  # 400 / 600 = 0.67 > 0.6
        ("traffic_individual", {"total": 1200, "largest": 420}, 5),  # 1.2 x shared
        ("traffic_individual", {"total": 2000, "largest": 1000}, 6),  # 2.0 x shared, but one field as large
    ],
)
def test_each_claim_fails_when_its_numbers_do_not_hold(run, change, claim_index) -> None:
    holds = [c["holds"] for c in check_claims(_summaries(**{run: change}))]
    assert holds[claim_index] is False
    assert sum(h is False for h in holds) == 1


def _traffic(shared_t80: list[float | None], individual_t80: list[float | None]) -> dict[str, dict]:
    runs = {"traffic-shared": _run(0.9, 500, 1000), "traffic-individual": _run(0.9, 500, 1600, largest=420)}
    for name, t80 in (("traffic-shared", shared_t80), ("traffic-individual", individual_t80)):
        runs[name]["trials_to_80_per_seed"] = t80
    return runs


def test_a_claim_holds_only_when_its_whole_interval_does() -> None:
    """Two seed sets with the same kind of mean ratio: a tight one whose interval lies below 0.6, and a wide
    one whose estimate (0.575) is below 0.6 but whose interval straddles it."""
    tight = check_claims(_traffic([300, 310, 290, 305, 295], [800] * 5))[0]["bounds"][0]
    assert tight["holds"] is True and tight["ci"][1] < 0.6
    wide = check_claims(_traffic([300, 500, 350, 450, 700], [800] * 5))[0]["bounds"][0]
    assert wide["estimate"] == pytest.approx(460 / 800) and wide["estimate"] <= 0.6
    assert wide["ci"][0] < 0.6 < wide["ci"][1] and wide["holds"] is False
    assert wide["paper"] == 0.5 and wide["ci_contains_paper"] is True
    assert wide["straddles_bound"] and not tight["straddles_bound"]


def test_results_table_says_when_an_interval_straddles_the_bound() -> None:
    wide, failing = (_traffic([300, 500, 350, 450, 700], [800] * 5), _traffic([700, 710, 690, 705, 695], [800] * 5))
    report = {
        "trials": 3000,
        "seeds": [0, 1, 2, 3, 4],
        "mode": "inprocess",
        "wall_s": 1.0,
        "runs": {},
        "bootstrap": {"level": 0.95, "resamples": 10_000, "seed": 1},
    }
    rows = {
        name: [
            line
            for line in markdown({**report, "claims": check_claims(runs)}).splitlines()
            if "trials_to_80 shared" in line
        ][0]
        for name, runs in (("wide", wide), ("failing", failing))
    }
    assert "| no (the interval straddles the bound) |" in rows["wide"] and "0.57 [" in rows["wide"]
    assert "| no |" in rows["failing"] and "(paper 0.5: outside the interval)" in rows["failing"]
    assert "(seeds 0-4)" in markdown({**report, "claims": []})


def test_trials_to_80_never_reached_is_undecided() -> None:
    runs = _traffic([300, 310, 290, 305, 295], [800, 800, None, 800, 800])
    claim = check_claims(runs)[0]
    assert claim["holds"] is None
    assert claim["bounds"][0]["never_reached_80"] == {"traffic-individual": [2]}
    assert claim["bounds"][0]["means"]["traffic-individual"] == pytest.approx((4 * 800 + 3001) / 5)


def test_only_the_claims_of_the_runs_given_are_checked() -> None:
    traffic = check_claims({k: v for k, v in _summaries().items() if k.startswith("traffic")})
    assert [c["claim"].split(":")[0] for c in traffic] == ["traffic"] * 3
    assert [c["claim"] for c in check_claims({"herding-nam": _run(0.9, 500, 900)})] == [
        "herding: NAM final success >= 0.80"
    ]


def test_runs_on_different_seeds_are_refused() -> None:
    runs = _summaries()
    runs["traffic-shared"]["seeds"] = [5, 6, 7, 8, 9]
    with pytest.raises(ValueError, match="different seeds"):
        check_claims(runs)


@pytest.mark.slow
def test_figures_command_writes_pngs_csvs_table_and_runs(tmp_path, capsys) -> None:
    out = tmp_path / "fig"
    assert main(["figures", "--trials", "12", "--seeds", "2", "--workers", "1", "--out", str(out)]) == 0
    for stem, column, names in FIGURES:
        assert (out / f"{stem}.png").stat().st_size > 1000
        with open(out / f"{stem}.csv", newline="") as fh:
            rows = list(csv.reader(fh))
        labels = {e.name: e.label for e in EXPERIMENTS}
        assert rows[0] == ["trial"] + [f"{labels[n]} {k}" for n in names for k in CURVE_CSV_COLUMNS]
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
    assert main(["figures", "--only", "traffic", "--option", "sheep_model=encircle"]) == 2
    assert "no experiment run here has a world option 'sheep_model'" in capsys.readouterr().err


@pytest.mark.slow
def test_figures_reuse_copies_identical_runs_and_reruns_changed_ones(tmp_path, capsys) -> None:
    """--reuse: a run recorded with exactly this configuration is copied, one whose recorded configuration
    differs (here herding-nam's eta and herding-cat's world) is run again; the curves come out the same either
    way."""
    first, second = tmp_path / "first", tmp_path / "second"
    args = ["figures", "--trials", "12", "--seeds", "1", "--workers", "1"]
    assert main(args + ["--out", str(first)]) == 0
    changed = first / "runs" / "herding-nam" / "summary.json"
    summary = json.loads(changed.read_text())
    summary["params"]["eta"] = 0.99
    changed.write_text(json.dumps(summary))
    game = first / "runs" / "herding-cat" / "summary.json"  # an earlier run of another game is not reused
    summary = json.loads(game.read_text())
    summary["world_options"]["sheep_model"] = "flee"
    game.write_text(json.dumps(summary))
    assert main(args + ["--out", str(second), "--reuse", str(first)]) == 0
    report = json.loads((second / "figures.json").read_text())
    assert set(report["reused"]) == {e.name for e in EXPERIMENTS} - {"herding-nam", "herding-cat"}

    def trials(out, name, strip_wall):
        with open(out / "runs" / name / "trials.csv", newline="") as fh:
            return [row[:-1] if strip_wall else row for row in csv.reader(fh)]  # wall_s is the last column

    for e in EXPERIMENTS:  # copied byte for byte, or (deterministic) rerun to the same trials but wall time
        rerun = e.name in ("herding-nam", "herding-cat")
        assert trials(second, e.name, rerun) == trials(first, e.name, rerun)
    assert json.loads((second / "runs" / "herding-nam" / "summary.json").read_text())["params"]["eta"] != 0.99
    for stem, _column, _names in FIGURES:
        assert (second / f"{stem}.csv").read_text() == (first / f"{stem}.csv").read_text()
    assert "Reused from an identical earlier run" in (second / "results.md").read_text()


def test_figures_options_and_params_go_to_the_experiments_they_name() -> None:
    """--option KEY=VALUE goes to every experiment whose world has KEY, NAME:KEY=VALUE only to NAME's
    experiments (a domain or one experiment), --param KEY=VALUE to all; each lands in its RunConfig."""
    names = select([])
    options = parse_overrides(
        ["sheep_model=encircle", "herding:frame=ego", "herding-cat:team_weight=0.5"], "--option", names
    )
    params = parse_overrides(["discount=0.97", "herding-joint:eta=0.1"], "--param", names)
    runs = configs(10, range(2), "inprocess", Path("unused"), 1, names=names, options=options, params=params)
    assert runs["herding-cat"].domain_options == {"sheep_model": "encircle", "frame": "ego", "team_weight": 0.5}
    assert runs["herding-nam"].domain_options == {"sheep_model": "encircle", "frame": "ego"}
    assert runs["traffic-shared"].domain_options == {"vehicles": 4}
    assert runs["herding-joint"].param_overrides == {"discount": 0.97, "eta": 0.1}
    assert runs["traffic-shared"].param_overrides == {"discount": 0.97}
    report = {"trials": 10, "seeds": [0, 1], "mode": "inprocess", "wall_s": 1.0, "runs": {}, "claims": []}
    report |= {"bootstrap": {"level": 0.95, "resamples": 10, "seed": 1}}
    report["settings"] = {"herding-cat": {"options": options["herding-cat"], "params": {"rho": (0.8, 1.0, 1.0)}}}
    assert "herding-cat sheep_model=encircle, frame=ego, team_weight=0.5, rho=0.8,1.0,1.0" in markdown(report)


def test_figures_presets_go_to_the_experiments_of_their_domain() -> None:
    """--preset NAME sets its options and parameters on the experiments of its domain, under --option and
    --param; a preset of no experiment run, or an unknown one, is refused."""
    names = select([])
    preset_options, preset_params = preset_overrides(["flee", "exact-table"], names)
    options = merged(preset_options, parse_overrides(["herding-cat:team_weight=0.5"], "--option", names))
    runs = configs(10, range(2), "inprocess", Path("unused"), 1, names=names, options=options, params=preset_params)
    assert runs["herding-nam"].world_options == {
        "sheep_model": "flee",
        "frame": "world",
        "team_weight": 1.0,
        "team": "nam",
    }
    assert runs["herding-cat"].world_options["team_weight"] == 0.5
    assert runs["herding-nam"].params == runs["herding-joint"].params and runs["herding-nam"].params.rho[0] == 1.0
    assert runs["traffic-shared"].domain_options == {"vehicles": 4} and not runs["traffic-shared"].param_overrides
    with pytest.raises(ValueError, match="a preset of herding; no such run here"):
        preset_overrides(["flee"], select(["traffic"]))
    with pytest.raises(ValueError, match="unknown preset 'nope'"):
        preset_overrides(["nope"], names)


@pytest.mark.parametrize(
    "flag, text, message",
    [
        ("--option", "nope=1", "no experiment run here has a world option 'nope'"),
        ("--option", "herding:nope=1", "herding has no option 'nope'"),
        ("--option", "sheep:frame=ego", "unknown experiment 'sheep'"),
        ("--option", "herding:max_steps=x", "expected int"),
        ("--param", "herding-cat:eta", "takes KEY=VALUE"),
        ("--param", "nope=1", "unknown parameter 'nope'"),
    ],
)
def test_figures_refuses_bad_options_and_params(flag, text, message) -> None:
    with pytest.raises(ValueError, match=message):
        parse_overrides([text], flag, select([]))
