"""The in-process runner: minefield learns, runs are deterministic, and the results contract is written."""

import json

import numpy as np
import pytest
from helpers import check_results_contract, run_falconet

from launch.config import RunConfig, preset_settings
from launch.inprocess import run_inprocess
from launch.results import trials_to_threshold


@pytest.mark.slow
def test_minefield_learns():
    """Seed 0, 1,500 trials: success over the last 200 trials is far above the first 200."""
    (result,) = run_inprocess(RunConfig("minefield", trials=1500, seeds=1))
    success = np.array([r.success for r in result.rows])
    first, last = success[:200].mean(), success[-200:].mean()
    assert last >= 0.6, (first, last)
    assert last >= first + 0.4, (first, last)
    assert result.field_nodes["shared"] == result.rows[-1].nodes > 100


@pytest.mark.slow
def test_herding_nam_team_learns():
    """Herding, NAM, shared field, the herding defaults (the encircling sheep, the generalising field), seed 1,
    1,000 trials: the last 100 trials succeed far more often than the first 200 (measured 0.99 against 0.015;
    random shepherds never win), on a field of far fewer nodes than the (state, action) pairs it chose (152
    nodes measured)."""
    (result,) = run_inprocess(RunConfig("herding", trials=1000, seeds=1, first_seed=1))
    success = np.array([r.success for r in result.rows])
    first, last = success[:200].mean(), success[-100:].mean()
    assert last >= 0.6 and last >= first + 0.4, (first, last)
    assert result.pairs_visited is not None and 50 < result.field_nodes["shared"] < result.pairs_visited / 3


@pytest.mark.slow
def test_traffic_policy_sharing_speeds_learning():
    """Traffic, 4 vehicles, traffic defaults, seeds 0-1, 600 trials: over trials 301-600 the team on one shared
    field succeeds far more often than the team with a field per vehicle (measured 0.59 against 0.20), and
    each individual field is smaller than the shared one."""

    def run(sharing):
        results = run_inprocess(RunConfig("traffic", trials=600, seeds=2, sharing=sharing))
        return np.mean([[r.success for r in res.rows[300:]] for res in results]), results

    shared, shared_runs = run("shared")
    individual, individual_runs = run("individual")
    assert shared >= 0.4 and shared >= individual + 0.2, (shared, individual)
    for one, many in zip(shared_runs, individual_runs):
        assert set(many.field_nodes) == {"A", "B", "C", "D"} and set(one.field_nodes) == {"shared"}
        assert max(many.field_nodes.values()) < one.field_nodes["shared"]


def test_same_seed_same_run():
    """Two in-process runs with the same seed give the same trials (wall time aside)."""
    runs = [run_inprocess(RunConfig("minefield", trials=60, seeds=1, first_seed=4))[0] for _ in range(2)]
    strip = [[(r.trial, r.success, r.steps, r.nodes, r.epsilon) for r in run.rows] for run in runs]
    assert strip[0] == strip[1]
    other = run_inprocess(RunConfig("minefield", trials=60, seeds=1, first_seed=5))[0]
    assert [(r.steps, r.nodes) for r in other.rows] != [(r.steps, r.nodes) for r in runs[0].rows]


def test_pairs_visited_are_the_exact_tables_nodes():
    """A run counts the distinct (state, action) pairs its agents chose: on the exact table (one node per learnt
    pair) they are the field's nodes; the generalising herding default has fewer nodes."""
    exact_table = preset_settings(["exact-table"], "herding")[1]
    (exact,) = run_inprocess(RunConfig("herding", trials=25, seeds=1, param_overrides=exact_table))
    assert exact.pairs_visited == exact.field_nodes["shared"] > 0
    (general,) = run_inprocess(RunConfig("herding", trials=25, seeds=1))
    assert general.pairs_visited is not None and 0 < general.field_nodes["shared"] < general.pairs_visited


def test_trials_to_threshold_uses_full_windows():
    s = np.zeros(300)
    s[150:] = 1.0
    # the window ending at trial t covers trials t-99..t; 80 of them are successes first at t = 230
    assert trials_to_threshold(s) == 230
    assert trials_to_threshold(np.ones(50)) is None


@pytest.mark.integration
def test_cli_writes_the_results_contract(tmp_path):
    out = tmp_path / "mf"
    proc = run_falconet(
        "run", "minefield", "--trials", "40", "--seeds", "2", "--mode", "inprocess", "--out", str(out), timeout=120
    )
    assert proc.returncode == 0, proc.stderr
    assert "trial 40/40" in proc.stderr
    summary = check_results_contract(out, 40, [0, 1], "inprocess")
    assert summary["domain"] == "minefield" and summary["params"]["rho"] == [0.2, 0.2, 0.9]


@pytest.mark.parametrize(
    "args,message",
    [
        (["--trials", "0"], "--trials must be a positive integer"),
        (["--param", "rho=0.2,0.2,1.5"], "FieldParams.rho must be entries in"),
        (["--param", "nonsense=1"], "unknown parameter 'nonsense'"),
        (["--option", "n_mines=999"], "n_mines"),
    ],
)
@pytest.mark.integration
def test_cli_reports_bad_configuration(tmp_path, args, message):
    proc = run_falconet("run", "minefield", "--out", str(tmp_path), *args, timeout=60)
    assert proc.returncode == 2
    assert message in proc.stderr
    assert not (tmp_path / "trials.csv").exists()


@pytest.mark.slow
@pytest.mark.integration
def test_record_and_replay(tmp_path):
    """--record 5 saves trials 5, 10 and the last (12); `falconet replay` turns one into a GIF and a PNG strip."""
    out = tmp_path / "h"
    proc = run_falconet(
        "run", "herding", "--mode", "inprocess", "--trials", "12", "--record", "5", "--out", str(out), timeout=120
    )
    assert proc.returncode == 0, proc.stderr
    assert sorted(p.name for p in (out / "replays").iterdir()) == [
        "seed0_trial10.json",
        "seed0_trial12.json",
        "seed0_trial5.json",
    ]
    record = json.loads((out / "replays" / "seed0_trial5.json").read_text())
    assert record["domain"] == "herding" and record["trial"] == 5 and len(record["frames"]) >= 2
    for name in ("t5.gif", "t5.png"):
        proc = run_falconet(
            "replay", str(out / "replays" / "seed0_trial5.json"), "--out", str(tmp_path / name), timeout=60
        )
        assert proc.returncode == 0, proc.stderr
        assert (tmp_path / name).stat().st_size > 1000
    from PIL import Image

    with Image.open(tmp_path / "t5.gif") as gif:
        assert gif.n_frames == len(record["frames"])
    bad = tmp_path / "bad.json"
    bad.write_text("{}")
    proc = run_falconet("replay", str(bad), timeout=60)
    assert proc.returncode == 2 and "has no 'domain'" in proc.stderr


@pytest.mark.slow
def test_traffic_runs_differ_by_seed_only_through_the_agents():
    """The traffic world has no randomness, so the run seed acts through the agents' exploration: the same
    seed repeats a run exactly, another seed gives another run."""

    def run(seed):
        (res,) = run_inprocess(RunConfig("traffic", trials=30, seeds=1, first_seed=seed))
        return [(r.success, r.steps, r.nodes) for r in res.rows]

    assert run(3) == run(3)
    assert run(3) != run(4)
