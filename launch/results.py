"""The results contract of every run: trials.csv, summary.json, success.png, nodes.png; and progress lines.

trials.csv: one row per (seed, trial); `trial` counts from 1; `success` is the fraction of the team's agents
that succeeded (0 or 1 where the team wins or loses together); `nodes` is the total committed nodes over all
fields after the trial; `wall_s` is wall-clock seconds since that seed's first trial began. Also the
percentile bootstrap over seeds that `falconet figures` puts on its claims and curves (docs/results.md).
"""

from __future__ import annotations

import csv
import json
import operator
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any, TextIO

import numpy as np

WINDOW = 100  # trials in the moving average of trials_to_80 and of the success plot
CI_LEVEL = 0.95  # the confidence level of every bootstrap interval
BOOTSTRAP_RESAMPLES = 10_000  # resamples of the seeds per interval
BOOTSTRAP_SEED = 2008  # the resampling's random seed: the same samples give the same interval


@dataclass(frozen=True)
class TrialsCsvRow:
    """One row of trials.csv: one trial of one seed (the module docstring says what each column holds)."""

    seed: int
    trial: int
    success: float
    steps: int
    nodes: int
    epsilon: float
    wall_s: float


TRIAL_COLUMNS = [f.name for f in fields(TrialsCsvRow)]
trial_values = operator.attrgetter(*TRIAL_COLUMNS)
"""A TrialsCsvRow's values in TRIAL_COLUMNS order (dataclasses.astuple deep-copies: ~10 times slower)."""


@dataclass
class SeedResult:
    """Everything one seed's run produced."""

    seed: int
    rows: list[TrialsCsvRow]
    field_nodes: dict[str, int]
    env_steps: int
    decisions: int
    wall_s: float
    invalid_messages: dict[str, Any] | None = None  # distributed: invalid messages each process received
    faults: dict[str, Any] | None = None  # distributed: voided trials, restarts, missing actions
    pairs_visited: int | None = None  # in-process, not resumed: distinct (state, action) pairs chosen, over fields


class Progress:
    """Prints `label trial i/N | success(100) | nodes | eps | ETA` at most every `every_s` seconds."""

    def __init__(self, label: str, total: int, stream: TextIO, every_s: float = 2.0) -> None:
        self.label, self.total, self.stream, self.every_s = label, total, stream, every_s
        self.start = self.last = time.perf_counter()
        self.recent: list[float] = []

    def update(self, row: TrialsCsvRow) -> None:
        self.recent = (self.recent + [row.success])[-WINDOW:]
        now = time.perf_counter()
        if now - self.last >= self.every_s or row.trial == self.total:
            self.last = now
            eta = (now - self.start) / row.trial * (self.total - row.trial)
            print(
                f"[{self.label}] trial {row.trial}/{self.total} | success({len(self.recent)}) "
                f"{np.mean(self.recent):.3f} | nodes {row.nodes} | eps {row.epsilon:.3f} | "
                f"ETA {eta:5.0f}s",
                file=self.stream,
                flush=True,
            )

    def close(self) -> None:
        self.stream.flush()


def outcome_label(success: float) -> str:
    """A trial's outcome in words, from its success (the fraction of the team that succeeded)."""
    return {1.0: "success", 0.0: "failure"}.get(success, f"success {success:.2f}")


def moving_average(x: np.ndarray, window: int = WINDOW) -> np.ndarray:
    """Trailing mean over full windows: element i is mean(x[i-window+1 .. i]); length len(x)-window+1."""
    if len(x) < window:
        return np.empty(0)
    c = np.concatenate([[0.0], np.cumsum(x, dtype=float)])
    return (c[window:] - c[:-window]) / window


def trials_to_threshold(success: np.ndarray, threshold: float = 0.8, window: int = WINDOW) -> int | None:
    """First trial number (from 1) at which the trailing `window`-trial mean reaches `threshold`, or None."""
    ma = moving_average(success, window)
    hits = np.flatnonzero(ma >= threshold - 1e-12)
    return int(hits[0]) + window if hits.size else None


def summarize(config: dict[str, Any], results: list[SeedResult], wall_s: float) -> dict[str, Any]:
    """summary.json (docs/results.md). trials_to_80 is null unless every seed reaches 0.8 (per-seed values kept).
    Distributed runs add `invalid_messages` ({"world", "store", "launcher": n, "agents": {id: n}}, summed over
    seeds) and `invalid_messages_per_seed`, and `faults` ({"voided_trials", "store_restarts", "world_restarts",
    "missing_actions": n, "agent_restarts": {id: n}}, summed over seeds) and `faults_per_seed` (with each
    seed's void events, "voids": trial, attempt, step, agents; launch.distributed)."""
    tail = max(1, config["trials"] // 10)
    finals = [float(np.mean([r.success for r in res.rows[-tail:]])) for res in results]
    t80 = [trials_to_threshold(np.array([r.success for r in res.rows])) for res in results]
    steps = sum(r.env_steps for r in results)
    decisions = sum(r.decisions for r in results)
    busy = sum(r.wall_s for r in results)
    summary = {
        "domain": config["domain"],
        "sensing": config["sensing"],
        "sharing": config["sharing"],
        "mode": config["mode"],
        "trials": config["trials"],
        "seeds": [r.seed for r in results],
        "params": config["params"],
        "domain_options": config.get("domain_options", {}),
        "world_options": config.get("world_options", {}),
        "final_success": float(np.mean(finals)),
        "final_success_per_seed": finals,
        "trials_to_80": None if None in t80 else float(np.mean([t for t in t80 if t is not None])),
        "trials_to_80_per_seed": t80,
        "nodes_total_final": float(np.mean([sum(r.field_nodes.values()) for r in results])),
        "nodes_max_field_final": float(np.mean([max(r.field_nodes.values()) for r in results])),
        "field_nodes_final": [r.field_nodes for r in results],
        "wall_s": wall_s,
        "env_steps_per_s": steps / busy if busy > 0 else 0.0,
        "decisions_per_s": decisions / busy if busy > 0 else 0.0,
    }
    pairs = [r.pairs_visited for r in results if r.pairs_visited is not None]
    if len(pairs) == len(results):  # in-process runs of no resumed seed: what an exact table's nodes would be
        summary["pairs_visited_final"] = float(np.mean(pairs))
        summary["pairs_visited_per_seed"] = pairs
    counted = [r.invalid_messages for r in results if r.invalid_messages is not None]
    if counted:  # distributed runs: summed over seeds, and per seed
        summary["invalid_messages"] = _sum_counts(counted)
        summary["invalid_messages_per_seed"] = counted
    faults = [r.faults for r in results if r.faults is not None]
    if faults:
        summary["faults"] = _sum_counts([{k: v for k, v in f.items() if k != "voids"} for f in faults])
        summary["faults_per_seed"] = faults
    return summary


def _sum_counts(counts: list[dict[str, Any]]) -> dict[str, Any]:
    """Key-wise sum of count maps whose values are counts or maps of counts (e.g. {"agents": {id: n}})."""
    total: dict[str, Any] = {}
    for c in counts:
        for key, value in c.items():
            if isinstance(value, dict):
                total[key] = _sum_counts([total.get(key, {}), value])
            else:
                total[key] = total.get(key, 0) + value
    return total


def write_results(out: Path, config: dict[str, Any], results: list[SeedResult], wall_s: float) -> dict:
    """Write trials.csv, summary.json and the two plots into `out`; returns the summary."""
    out.mkdir(parents=True, exist_ok=True)
    with open(out / "trials.csv", "w", newline="") as fh:
        writer = csv.writer(fh)
        writer.writerow(TRIAL_COLUMNS)
        for res in results:
            writer.writerows(map(trial_values, res.rows))
    summary = summarize(config, results, wall_s)
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    label = f"{config['domain']} ({config['mode']}, {config['sharing']}"
    label += f", {config['sensing']})" if config["domain"] == "herding" else ")"
    plot_curves({label: results}, out / "success.png", out / "nodes.png")
    return summary


def read_trials(path: Path) -> dict[int, dict[str, np.ndarray]]:
    """trials.csv back as {seed: {column: array}}."""
    with open(path, newline="") as fh:
        rows = list(csv.DictReader(fh))
    by_seed: dict[int, dict[str, list[float]]] = {}
    for row in rows:
        cols = by_seed.setdefault(int(row["seed"]), {c: [] for c in TRIAL_COLUMNS})
        for c in TRIAL_COLUMNS:
            cols[c].append(float(row[c]))
    return {s: {c: np.array(v) for c, v in cols.items()} for s, cols in by_seed.items()}


def bootstrap_indices(n: int, resamples: int = BOOTSTRAP_RESAMPLES, seed: int = BOOTSTRAP_SEED) -> np.ndarray:
    """`resamples` x `n` seed indices drawn with replacement, the same for the same (n, resamples, seed)."""
    if n < 1 or resamples < 1:
        raise ValueError(f"a bootstrap needs at least one sample and one resample, got {n} and {resamples}")
    return np.random.default_rng(seed).integers(0, n, size=(resamples, n))


def _percentiles(values: np.ndarray, level: float) -> tuple[Any, Any]:
    """The two-sided `level` percentile interval along the first axis."""
    if not 0 < level < 1:
        raise ValueError(f"a confidence level lies strictly between 0 and 1, got {level}")
    lo, hi = np.percentile(values, [50 * (1 - level), 50 * (1 + level)], axis=0)
    return lo, hi


def bootstrap_interval(
    samples: Sequence[Sequence[float] | np.ndarray],
    statistic: Callable[..., np.ndarray],
    resamples: int = BOOTSTRAP_RESAMPLES,
    seed: int = BOOTSTRAP_SEED,
    level: float = CI_LEVEL,
) -> tuple[float, float]:
    """Percentile bootstrap interval of `statistic` over seeds. `samples` holds one value per seed for each run
    the statistic compares, in the same seed order; every resample draws seeds with replacement and takes the
    same seeds from every run (paired). `statistic` gets one (resamples x seeds) array per run and returns one
    value per resample, e.g. `lambda a, b: a.mean(1) / b.mean(1)` for a ratio of means."""
    arrays = [np.asarray(s, dtype=float) for s in samples]
    if not arrays or any(a.ndim != 1 or len(a) != len(arrays[0]) for a in arrays):
        raise ValueError(f"bootstrap samples must be equally long lists of per-seed values, got {samples!r}")
    idx = bootstrap_indices(len(arrays[0]), resamples, seed)
    lo, hi = _percentiles(statistic(*(a[idx] for a in arrays)), level)
    return float(lo), float(hi)


def bootstrap_mean_band(
    data: np.ndarray, resamples: int = BOOTSTRAP_RESAMPLES, seed: int = BOOTSTRAP_SEED, level: float = CI_LEVEL
) -> tuple[np.ndarray, np.ndarray]:
    """The bootstrap interval of the mean over seeds at every point of a curve: `data` is seeds x points, each
    resample the same seeds (bootstrap_indices) for every point; computed a block of points at a time."""
    n = data.shape[0]
    counts = np.zeros((resamples, n))
    np.add.at(counts, (np.arange(resamples)[:, None], bootstrap_indices(n, resamples, seed)), 1.0)
    weights = counts / n
    lo, hi = np.empty(data.shape[1]), np.empty(data.shape[1])
    for start in range(0, data.shape[1], 256):
        block = slice(start, start + 256)
        lo[block], hi[block] = _percentiles(weights @ data[:, block], level)
    return lo, hi


BANDS = ("minmax", "ci")  # a curve's band: min-max over seeds, or the bootstrap interval of the mean


def curve_stats(
    results: list[SeedResult], column: str, band: str = "minmax"
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(trial, mean, low, high) over seeds of one TrialsCsvRow column; success is the WINDOW-trial moving average
    (the first point is the trial where the first full window ends). The band (low, high) is the min and max
    over seeds, or with band="ci" the CI_LEVEL bootstrap interval of the mean (bootstrap_mean_band)."""
    if band not in BANDS:
        raise ValueError(f"band must be one of {', '.join(BANDS)}, got {band!r}")
    series = [np.array([getattr(r, column) for r in res.rows], float) for res in results]
    if column == "success":
        series = [moving_average(s, min(WINDOW, len(s))) for s in series]
    n = min(len(s) for s in series)
    data = np.stack([s[:n] for s in series])
    x = np.arange(1, n + 1) + (len(results[0].rows) - n)
    lo, hi = bootstrap_mean_band(data) if band == "ci" else (data.min(axis=0), data.max(axis=0))
    return x, data.mean(axis=0), lo, hi


def plot_curves(
    curves: dict[str, list[SeedResult]], success_png: Path, nodes_png: Path, title_prefix: str = ""
) -> None:
    """Success (100-trial moving average) and total nodes vs trial: mean over seeds, min-max band."""
    plot_curve(curves, "success", success_png, title_prefix)
    plot_curve(curves, "nodes", nodes_png, title_prefix)


def plot_curve(
    curves: dict[str, list[SeedResult]], column: str, path: Path, title_prefix: str = "", band: str = "minmax"
) -> None:
    """One figure of `column` ("success" or "nodes") vs trial, a line per label, mean over seeds, with the band of
    curve_stats (min-max over seeds, or with band="ci" the bootstrap interval of the mean)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ylabel = f"success rate ({WINDOW}-trial moving average)" if column == "success" else "cognitive nodes (total)"
    fig, ax = plt.subplots(figsize=(7, 4.2), dpi=110)
    for label, results in curves.items():
        x, mean, lo, hi = curve_stats(results, column, band)
        ax.plot(x, mean, label=label)
        if len(results) > 1:
            ax.fill_between(x, lo, hi, alpha=0.2)
    ax.set_xlabel("trial")
    ax.set_ylabel(ylabel)
    if column == "success":
        ax.set_ylim(0, 1.02)
    seeds = len(next(iter(curves.values())))
    band_text = "min-max" if band == "minmax" else f"{CI_LEVEL:.0%} bootstrap CI of the mean"
    ax.set_title(f"{title_prefix}{ylabel.split(' (')[0]}, mean of {seeds} seed(s), band = {band_text}", fontsize=9)
    ax.grid(alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
