"""The bootstrap over seeds behind the figures' claims and bands, the judging rule, the seed and --only flags of
`falconet figures`, and a tiny run on the traffic experiments alone."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest

from launch.cli import main
from launch.results import BOOTSTRAP_RESAMPLES, bootstrap_interval, bootstrap_mean_band
from launch.tools.figures import (
    CURVE_CSV_COLUMNS,
    DEFAULT_SEEDS,
    SEED_SETS,
    STATISTICS,
    judge,
    parse_seed_list,
    seed_range,
)

SAMPLE = [0.91, 0.84, 0.97, 0.78, 0.88, 0.93, 0.70, 0.95, 0.86, 0.89]  # ten seeds' final success, mean 0.871


def _mean(a: np.ndarray) -> np.ndarray:
    return a.mean(axis=1)


def test_interval_lies_around_the_mean_within_the_sample() -> None:
    low, high = bootstrap_interval([SAMPLE], _mean)
    assert min(SAMPLE) < low < np.mean(SAMPLE) < high < max(SAMPLE)
    # the standard error of the mean is ~0.025 here: a 95% interval spans about four of them
    assert 0.06 < high - low < 0.14


def test_interval_contains_or_excludes_the_claim() -> None:
    low, high = bootstrap_interval([SAMPLE], _mean)
    assert judge(low, high, ">=", 0.8)  # the whole interval is above 0.8
    assert not judge(low, high, ">=", 0.87)  # the mean is above 0.87 but the interval straddles it
    assert not judge(low, high, "<=", 0.87) and judge(low, high, "<=", 0.95)


def test_interval_is_deterministic_given_its_seed() -> None:
    first = bootstrap_interval([SAMPLE], _mean)
    assert bootstrap_interval([SAMPLE], _mean) == first
    assert bootstrap_interval([SAMPLE], _mean, seed=7) == bootstrap_interval([SAMPLE], _mean, seed=7)
    assert bootstrap_interval([SAMPLE], _mean, seed=7) != first
    assert bootstrap_interval([SAMPLE], _mean, resamples=500) != first


def test_constant_samples_give_a_point_and_paired_runs_resample_the_same_seeds() -> None:
    assert bootstrap_interval([[0.5] * 6], _mean) == (0.5, 0.5)
    # the same values in two runs: every resample takes the same seeds from both, so the ratio is exactly 1
    assert bootstrap_interval([SAMPLE, SAMPLE], STATISTICS["ratio"]) == pytest.approx((1.0, 1.0))
    assert bootstrap_interval([SAMPLE, SAMPLE], STATISTICS["difference"]) == pytest.approx((0.0, 0.0))


def test_bad_samples_are_refused() -> None:
    with pytest.raises(ValueError, match="equally long"):
        bootstrap_interval([[1.0, 2.0], [1.0]], STATISTICS["ratio"])
    with pytest.raises(ValueError, match="at least one sample"):
        bootstrap_interval([[]], _mean)


def test_band_is_the_interval_of_the_mean_at_every_point() -> None:
    rng = np.random.default_rng(3)
    data = rng.random((7, 600))  # 7 seeds, more points than one block of the band
    low, high = bootstrap_mean_band(data)
    for point in (0, 255, 256, 599):
        assert (low[point], high[point]) == pytest.approx(bootstrap_interval([data[:, point]], _mean))
    assert np.all(low <= data.mean(axis=0)) and np.all(data.mean(axis=0) <= high)
    assert BOOTSTRAP_RESAMPLES == 10_000


@pytest.mark.parametrize(
    "side, low, high, bound, holds",
    [
        (">=", 0.8, 0.9, 0.8, True),
        (">=", 0.79, 0.9, 0.8, False),
        (">", 0.0, 0.1, 0.0, False),
        (">", 0.01, 0.1, 0.0, True),
        ("<=", 0.4, 0.6, 0.6, True),
        ("<=", 0.4, 0.61, 0.6, False),
    ],
)
def test_judging_rule(side, low, high, bound, holds) -> None:
    assert judge(low, high, side, bound) is holds


def test_seed_options() -> None:
    assert parse_seed_list("5-14") == range(5, 15) == SEED_SETS["holdout"]
    assert parse_seed_list(" 7 ") == range(7, 8)
    assert seed_range() == DEFAULT_SEEDS == range(10)
    assert seed_range(count=3) == range(3)
    assert seed_range(seed_list="2-4") == range(2, 5)
    assert seed_range(holdout=True) == range(5, 15)
    assert set(SEED_SETS["tuning"]).isdisjoint(SEED_SETS["holdout"])


@pytest.mark.parametrize(
    "args, message",
    [
        (["--seed-list", "9-5"], "--seed-list: the last seed must not be below the first, got '9-5'"),
        (["--seed-list", "five"], "--seed-list: expected FIRST-LAST of seeds >= 0 (e.g. 5-14) or one seed"),
        (["--seed-list", "1-2-3"], "--seed-list: expected FIRST-LAST"),
        (["--seed-list=-3"], "--seed-list: expected FIRST-LAST"),
        (["--seed-list", "3,4"], "--seed-list: expected FIRST-LAST"),
        (["--seeds", "0"], "--seeds must be a positive integer, got 0"),
        (["--seeds", "3", "--holdout-seeds"], "--seeds and --holdout-seeds both name the seeds"),
        (["--seed-list", "1-3", "--holdout-seeds"], "--seed-list and --holdout-seeds both name the seeds"),
        (["--only", "traffic,cows"], "--only: unknown experiment 'cows'; choose from herding, herding-cat"),
    ],
)
def test_bad_figure_options_stop_before_any_run(args, message, capsys, tmp_path) -> None:
    assert main(["figures", "--trials", "5", "--out", str(tmp_path / "fig"), *args]) == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "fig").exists()


@pytest.mark.slow
def test_tiny_traffic_only_run_on_a_seed_list(tmp_path) -> None:
    out = tmp_path / "fig"
    args = ["figures", "--only", "traffic", "--trials", "12", "--seed-list", "3-5", "--workers", "1"]
    assert main(args + ["--out", str(out)]) == 0
    report = json.loads((out / "figures.json").read_text())
    assert report["seeds"] == [3, 4, 5] and set(report["runs"]) == {"traffic-shared", "traffic-individual"}
    assert [c["claim"].split(":")[0] for c in report["claims"]] == ["traffic"] * 3
    assert report["bootstrap"] == {"level": 0.95, "resamples": 10_000, "seed": report["bootstrap"]["seed"]}
    for claim in report["claims"]:
        for b in claim["bounds"]:
            assert b["ci"][0] <= b["estimate"] <= b["ci"][1]
    assert sorted(p.name for p in out.glob("fig[0-9]*")) == [
        "fig2_traffic_success.csv",
        "fig2_traffic_success.png",
        "fig3_traffic_nodes.csv",
        "fig3_traffic_nodes.png",
    ]
    with open(out / "fig3_traffic_nodes.csv", newline="") as fh:
        rows = list(csv.reader(fh))
    assert rows[0] == ["trial"] + [
        f"{label} {k}" for label in ("policy sharing", "no policy sharing") for k in CURVE_CSV_COLUMNS
    ]
    for row in rows[1:]:
        for mean, low, high in (map(float, row[1:4]), map(float, row[4:7])):
            assert low <= mean <= high
    for name in ("traffic-shared", "traffic-individual"):
        assert json.loads((out / "runs" / name / "summary.json").read_text())["seeds"] == [3, 4, 5]
    assert "(seeds 3-5)" in (out / "results.md").read_text()
