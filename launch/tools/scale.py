"""`falconet scale`: herding (NAM vs CAT, shared vs individual fields) and traffic (shared vs individual) at
growing team sizes, in process, with the world grown with the team (WORLD_RULES); writes scale.csv, scale.json
and the scale_*.png figures, each value with its 95% bootstrap interval over seeds (docs/results.md, "Scaling
the team").
"""

from __future__ import annotations

import csv
import inspect
import itertools
import json
import math
import sys
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from multiprocessing import get_context
from pathlib import Path
from typing import Any

import numpy as np

from launch.config import RunConfig, preset_settings
from launch.inprocess import _ignore_sigint, run_seed
from launch.results import (
    BOOTSTRAP_RESAMPLES,
    BOOTSTRAP_SEED,
    CI_LEVEL,
    SeedResult,
    bootstrap_interval,
    read_trials,
    trials_to_threshold,
    write_results,
)
from launch.tools.figures import _copy_run, _reusable, judge, per_seed

DEFAULT_SIZES = (3, 6, 12, 24)
DEFAULT_SEEDS = 3
DEFAULT_TRIALS = 3000


@dataclass(frozen=True)
class Setting:
    """One line of the scale figures: a domain, its sensing (herding) and how agents map onto fields."""

    name: str
    label: str
    domain: str
    sharing: str
    sensing: str = "nam"
    max_team: int | None = None  # the largest team size it runs at (None: every size)

    def runs_at(self, team: int) -> bool:
        return self.max_team is None or team <= self.max_team


CAT_MAX_TEAM = 6
"""CAT runs up to 6 shepherds: its field holds a node per visited (exact team-centre state, action) and grows with
the field and the team (after 100 trials about 16,000 nodes at 6 shepherds, 51,000 at 12 and 167,000 at 24),
and its decisions slow down as it grows, so that CAT at 12 and 24 shepherds costs more than the budget of this
command (docs/results.md, "Scaling the team")."""

SETTINGS = (
    Setting("herding-nam-shared", "herding NAM, shared", "herding", "shared", "nam"),
    Setting("herding-nam-individual", "herding NAM, individual", "herding", "individual", "nam"),
    Setting("herding-cat-shared", "herding CAT, shared", "herding", "shared", "cat", CAT_MAX_TEAM),
    Setting("traffic-shared", "traffic, shared", "traffic", "shared"),
    Setting("traffic-individual", "traffic, individual", "traffic", "individual"),
)

HERDING_CELLS_PER_SHEPHERD = 16 * 16 / 3  # the default field: 16 x 16 cells for 3 shepherds
HERDING_SHEPHERDS_PER_SHEEP = 6


def herding_world(team: int) -> dict[str, Any]:
    """The herding world of a team of `team` shepherds: the default's cells per shepherd (a 16 x 16 field for 3)
    and one sheep per HERDING_SHEPHERDS_PER_SHEEP shepherds (at least one), so that the density of shepherds
    and the work per shepherd stay those of the default world."""
    side = round(math.sqrt(HERDING_CELLS_PER_SHEPHERD * team))
    return {"shepherds": team, "sheep": max(1, team // HERDING_SHEPHERDS_PER_SHEEP), "size": side}


def traffic_world(team: int) -> dict[str, Any]:
    """The traffic world of `team` vehicles: a generated grid map (`map=grid:WxH`, W x H junctions, a city off
    each of its 2W + 2H - 4 border junctions) with as many cities as vehicles (at least 4, rounded up to even),
    as square as it goes, so that the cities per vehicle stay the same as the team grows."""
    cities = max(4, team + team % 2)
    junctions = cities // 2 + 2  # W + H
    width = math.ceil(junctions / 2)
    return {"vehicles": team, "map": f"grid:{width}x{junctions - width}"}


WORLD_RULES: dict[str, Callable[[int], dict[str, Any]]] = {"herding": herding_world, "traffic": traffic_world}
PINNED: dict[str, tuple[str, ...]] = {"herding": ("flee", "exact-table")}
"""Per domain, the PRESETS this command and `falconet bench scale` run under: the game and field they were
measured on (herding: the fleeing sheep in world frames on the exact table, not the herding defaults;
docs/results.md, "Scaling the team")."""


def pinned_params(domain: str) -> dict[str, Any]:
    """The FieldParams values of `domain`'s PINNED presets."""
    return preset_settings(PINNED.get(domain, ()), domain)[1]


def world_options(domain: str, team: int) -> dict[str, Any]:
    """The domain options of `domain` for a team of `team` agents: those of its PINNED presets, then the
    WORLD_RULES' without those equal to the world's defaults (a run at the default team size is the very run
    `falconet run DOMAIN` with the PINNED presets makes)."""
    from world_server.domains import DOMAINS

    defaults = {
        name: p.default
        for name, p in inspect.signature(vars(DOMAINS[domain])["__init__"]).parameters.items()
        if p.default is not inspect.Parameter.empty
    }
    grown = {k: v for k, v in WORLD_RULES[domain](team).items() if k not in defaults or defaults[k] != v}
    return {**preset_settings(PINNED.get(domain, ()), domain)[0], **grown}


def parse_sizes(text: str) -> tuple[int, ...]:
    """`--sizes`: comma-separated team sizes >= 1, e.g. 3,6,12,24."""
    try:
        sizes = tuple(int(part) for part in text.split(",") if part.strip())
    except ValueError:
        raise ValueError(f"--sizes: expected comma-separated team sizes such as 3,6,12,24, got {text!r}") from None
    if not sizes or any(s < 1 for s in sizes) or len(set(sizes)) != len(sizes):
        raise ValueError(f"--sizes: expected distinct team sizes >= 1, got {text!r}")
    return tuple(sorted(sizes))


def select_settings(only: Sequence[str]) -> tuple[Setting, ...]:
    """The settings `--only` names (a domain names all of its settings); every setting without."""
    if not only:
        return SETTINGS
    known = {s.name for s in SETTINGS} | {s.domain for s in SETTINGS}
    unknown = [name for name in only if name not in known]
    if unknown:
        raise ValueError(f"--only: unknown setting {unknown[0]!r}; choose from {', '.join(sorted(known))}")
    return tuple(s for s in SETTINGS if s.name in only or s.domain in only)


def run_config(setting: Setting, team: int, trials: int, seeds: int, out: Path, workers: int) -> RunConfig:
    """The in-process run of one setting at one team size (its results contract under OUT/runs/NAME-nTEAM)."""
    return RunConfig(
        domain=setting.domain,
        trials=trials,
        seeds=seeds,
        mode="inprocess",
        sharing=setting.sharing,
        sensing=setting.sensing,
        workers=workers,
        out=str(out / "runs" / f"{setting.name}-n{team}"),
        domain_options=world_options(setting.domain, team),
        param_overrides=pinned_params(setting.domain),
    )


ROW_COLUMNS = (
    "team",
    "setting",
    "domain",
    "sensing",
    "sharing",
    "seed",
    "final_success",
    "trials_to_80",
    "trials_to_50",
    "nodes_total",
    "nodes_per_agent",
    "fields",
)
TRIAL_MEASURES = {"trials_to_80": 0.8, "trials_to_50": 0.5}
"""The first trial at which the 100-trial moving success reaches the threshold; None: it never does. Trials to
50% tells the teams apart where the budget is too short for 80%."""
MEASURES = ("final_success", *TRIAL_MEASURES, "nodes_total", "nodes_per_agent")


def seed_rows(
    setting: Setting, team: int, summary: dict[str, Any], success: dict[int, np.ndarray]
) -> list[dict[str, Any]]:
    """One row per seed of a run: final success, trials to 80% and to 50% (None: never; from `success`, each
    seed's per-trial success), total nodes, nodes per agent."""
    finals, totals = (per_seed(summary, m) for m in ("final_success", "nodes_total"))
    return [
        {
            "team": team,
            "setting": setting.name,
            "domain": setting.domain,
            "sensing": setting.sensing if setting.domain == "herding" else "",
            "sharing": setting.sharing,
            "seed": seed,
            "final_success": final,
            **{m: trials_to_threshold(success[seed], threshold) for m, threshold in TRIAL_MEASURES.items()},
            "nodes_total": total,
            "nodes_per_agent": (total or 0.0) / team,
            "fields": len(fields),
        }
        for seed, final, total, fields in zip(summary["seeds"], finals, totals, summary["field_nodes_final"])
    ]


def _samples(rows: list[dict[str, Any]], measure: str, trials: int) -> np.ndarray:
    """Per-seed values of a measure; a seed that never reached a trial measure's threshold counts at trials + 1."""
    return np.array([trials + 1 if r[measure] is None else r[measure] for r in rows], float)


def aggregate(rows: list[dict[str, Any]], trials: int) -> list[dict[str, Any]]:
    """Per (team, setting): each measure's mean over seeds and its bootstrap interval of the mean; for the trial
    measures also the seeds that never reached the threshold (counted at trials + 1)."""
    groups: dict[tuple[int, str], list[dict[str, Any]]] = {}
    for r in rows:
        groups.setdefault((r["team"], r["setting"]), []).append(r)
    out = []
    for (team, setting), group in sorted(groups.items()):
        entry: dict[str, Any] = {"team": team, "setting": setting, "seeds": [r["seed"] for r in group]}
        for m in MEASURES:
            values = _samples(group, m, trials)
            low, high = bootstrap_interval([values], lambda a: a.mean(axis=1))
            entry[m] = {"mean": float(values.mean()), "ci": [low, high]}
        for m in TRIAL_MEASURES:
            entry[m]["never"] = [r["seed"] for r in group if r[m] is None]
        out.append(entry)
    return out


def _by(rows: list[dict[str, Any]], setting: str, team: int) -> list[dict[str, Any]]:
    return sorted((r for r in rows if r["setting"] == setting and r["team"] == team), key=lambda r: r["seed"])


def _statistic(
    text: str,
    rows: list[dict[str, Any]],
    runs: list[tuple[str, int]],
    measure: str,
    fn: Callable[..., np.ndarray],
    side: str,
    bound: float,
    trials: int,
) -> dict[str, Any] | None:
    """A statistic of per-seed measures of several (setting, team) runs with its bootstrap interval over seeds
    (the same resampled seeds for every run) and whether the interval lies wholly on `side` of `bound`; None
    when a run is missing or the runs have different seeds."""
    groups = [_by(rows, s, t) for s, t in runs]
    seeds = [[r["seed"] for r in g] for g in groups]
    if not groups[0] or any(s != seeds[0] for s in seeds):
        return None
    samples = [_samples(g, measure, trials) for g in groups]
    estimate = float(fn(*(a[None, :] for a in samples))[0])
    low, high = bootstrap_interval(samples, fn)
    never = measure in TRIAL_MEASURES and any(r[measure] is None for g in groups for r in g)
    return {
        "statistic": text,
        "runs": [f"{s}-n{t}" for s, t in runs],
        "estimate": estimate,
        "ci": [low, high],
        "side": side,
        "bound": bound,
        "holds": None if never else judge(low, high, side, bound),
    }


def _ratio(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return a.mean(axis=1) / b.mean(axis=1)


def _growth_ratio(a0: np.ndarray, a1: np.ndarray, b0: np.ndarray, b1: np.ndarray) -> np.ndarray:
    return (a1.mean(axis=1) / a0.mean(axis=1)) / (b1.mean(axis=1) / b0.mean(axis=1))


def _teams(rows: list[dict[str, Any]], *settings: str) -> list[int]:
    """The team sizes at which every one of `settings` ran."""
    present = [{r["team"] for r in rows if r["setting"] == s} for s in settings]
    return sorted(set.intersection(*present))


def predictions(rows: list[dict[str, Any]], trials: int) -> list[dict[str, Any]]:
    """The paper's argument as bounds on statistics over seeds: NAM's nodes per agent grow by a smaller factor
    than CAT's from the smallest to the largest team both ran at (shared fields); shared fields reach 0.8 (and
    0.5) in fewer trials than individual ones at each size, and by a larger margin at the largest team than at
    the smallest."""
    found: list[dict[str, Any] | None] = []
    teams = _teams(rows, "herding-nam-shared", "herding-cat-shared")
    if len(teams) >= 2:
        small, large = teams[0], teams[-1]
        found.append(
            _statistic(
                f"herding: NAM / CAT growth of nodes per agent, {small} -> {large} shepherds (shared)",
                rows,
                [("herding-nam-shared", small), ("herding-nam-shared", large)]
                + [("herding-cat-shared", small), ("herding-cat-shared", large)],
                "nodes_per_agent",
                _growth_ratio,
                "<=",
                1.0,
                trials,
            )
        )
    for (domain, prefix), measure in itertools.product(
        (("herding", "herding-nam"), ("traffic", "traffic")), TRIAL_MEASURES
    ):
        shared, individual = (f"{prefix}-shared", f"{prefix}-individual")
        teams = _teams(rows, shared, individual)
        for team in teams:
            found.append(
                _statistic(
                    f"{domain}: shared / individual {measure} at {team}",
                    rows,
                    [(shared, team), (individual, team)],
                    measure,
                    _ratio,
                    "<=",
                    1.0,
                    trials,
                )
            )
        if len(teams) >= 2:
            small, large = teams[0], teams[-1]
            found.append(
                _statistic(
                    f"{domain}: the shared / individual {measure} ratio at {large} over that at {small}",
                    rows,
                    [(shared, small), (individual, small), (shared, large), (individual, large)],
                    measure,
                    lambda s0, i0, s1, i1: _ratio(s1, i1) / _ratio(s0, i0),
                    "<=",
                    1.0,
                    trials,
                )
            )
    return [p for p in found if p is not None]


PLOTS = (  # file stem, measure, y label
    ("scale_success", "final_success", "final success (last 10% of trials)"),
    ("scale_nodes_total", "nodes_total", "cognitive nodes (total, end of run)"),
    ("scale_nodes_per_agent", "nodes_per_agent", "cognitive nodes per agent (end of run)"),
    ("scale_trials_to_80", "trials_to_80", "trials to 80% success"),
    ("scale_trials_to_50", "trials_to_50", "trials to 50% success"),
)


def plot(aggregates: list[dict[str, Any]], out: Path, trials: int, seeds: int) -> list[Path]:
    """One PNG per measure: the measure against team size, herding and traffic side by side, a line per
    setting, the mean over seeds with its bootstrap interval as error bars."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    paths = []
    labels = {s.name: s.label for s in SETTINGS}
    for stem, measure, ylabel in PLOTS:
        fig, axes = plt.subplots(1, 2, figsize=(10, 4.2), dpi=110)
        for ax, domain in zip(axes, ("herding", "traffic")):
            for s in SETTINGS:
                if s.domain != domain or (measure in TRIAL_MEASURES and s.sensing == "cat"):
                    continue
                points = [a for a in aggregates if a["setting"] == s.name]
                if not points:
                    continue
                x = np.array([a["team"] for a in points], float)
                y = np.array([a[measure]["mean"] for a in points])
                lo, hi = (np.array([a[measure]["ci"][i] for a in points]) for i in (0, 1))
                ax.errorbar(x, y, yerr=[y - lo, hi - y], marker="o", capsize=3, label=labels[s.name])
            ax.set_xscale("log", base=2)
            ax.set_xticks(sorted({a["team"] for a in aggregates}))
            ax.get_xaxis().set_major_formatter(matplotlib.ticker.ScalarFormatter())
            ax.set_xlabel("team size (agents)")
            ax.set_title(domain, fontsize=10)
            ax.grid(alpha=0.3)
            if measure == "final_success":
                ax.set_ylim(0, 1.02)
            elif measure in TRIAL_MEASURES:
                ax.axhline(trials + 1, color="grey", lw=0.8, ls=":")
            elif measure.startswith("nodes"):
                ax.set_yscale("log")
            if ax.get_legend_handles_labels()[0]:
                ax.legend(loc="best", fontsize=8)
        axes[0].set_ylabel(ylabel)
        note = f"; never reaching it counts as {trials + 1}" if measure in TRIAL_MEASURES else ""
        fig.suptitle(
            f"{ylabel} vs team size: mean of {seeds} seed(s), {trials} trials, "
            f"bars = {CI_LEVEL:.0%} bootstrap interval of the mean{note}",
            fontsize=9,
        )
        fig.tight_layout()
        path = out / f"{stem}.png"
        fig.savefig(path)
        plt.close(fig)
        paths.append(path)
    return paths


def _say(line: str) -> None:
    print(f"[scale] {line}", file=sys.stderr, flush=True)


def _run_pool(configs: dict[str, RunConfig], workers: int, done: Callable[[str, list[SeedResult]], None]) -> None:
    """Every seed of every run on up to `workers` spawned processes, the runs in the order given (put the
    costliest first); `done(name, results)` is called as soon as all seeds of a run are in, so each run's
    results are written while the others go on."""
    tasks = [(name, config, seed) for name, config in configs.items() for seed in config.seed_list]
    pending: dict[str, dict[int, SeedResult]] = {name: {} for name in configs}  # name -> seed -> its result
    if workers == 1:
        for name, config, seed in tasks:
            pending[name][seed] = run_seed(config, seed)
            if len(pending[name]) == config.seeds:
                done(name, [pending[name][s] for s in config.seed_list])
        return
    with ProcessPoolExecutor(max_workers=workers, mp_context=get_context("spawn"), initializer=_ignore_sigint) as pool:
        futures = {pool.submit(run_seed, config, seed): (name, seed) for name, config, seed in tasks}
        try:
            for future in as_completed(futures):
                name, seed = futures[future]
                pending[name][seed] = future.result()
                config = configs[name]
                if len(pending[name]) == config.seeds:
                    done(name, [pending[name][s] for s in config.seed_list])
        except KeyboardInterrupt:
            pool.shutdown(wait=False, cancel_futures=True)
            raise


def run_scale(
    sizes: Sequence[int],
    trials: int,
    seeds: int,
    out: Path,
    workers: int = 2,
    only: Sequence[str] = (),
    reuse: Path | None = None,
) -> dict[str, Any]:
    """Every selected setting at every team size it runs at (Setting.max_team), all seeds of all runs on one
    worker pool, the largest teams first; each run's results contract is written under out/runs/NAME-nTEAM as
    soon as its seeds are done; then scale.csv, scale.json and the figures in `out`. Returns the content of
    scale.json. A run whose identical configuration already lies in reuse/runs/ (an earlier `falconet scale
    --out REUSE`, possibly this very --out) is read back, not run again."""
    chosen = select_settings(only)
    out.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    plan = {  # run name -> (setting, team, config), the largest teams first
        f"{s.name}-n{team}": (s, team, run_config(s, team, trials, seeds, out, workers))
        for team in sorted(sizes, reverse=True)
        for s in chosen
        if s.runs_at(team)
    }
    summaries: dict[str, dict[str, Any]] = {}
    reused: list[str] = []
    for name, (_, _, config) in plan.items():
        earlier = _reusable(reuse / "runs" / name, config) if reuse is not None else None
        if reuse is not None and earlier is not None:
            summaries[name] = earlier[0]
            _copy_run(reuse / "runs" / name, Path(config.out))
            reused.append(name)

    def done(name: str, results: list[SeedResult]) -> None:
        setting, team, config = plan[name]
        info = config.info()
        summary = write_results(Path(config.out), info, results, sum(r.wall_s for r in results))
        summaries[name] = summary
        _say(
            f"{name} done ({len(summaries)}/{len(plan)} runs, {time.perf_counter() - start:.0f}s): final_success "
            f"{summary['final_success']:.3f} | trials_to_80 {summary['trials_to_80']} | nodes "
            f"{summary['nodes_total_final']:.0f} | options {config.domain_options}"
        )

    fresh = {name: plan[name][2] for name in plan if name not in summaries}
    if reused:
        _say(f"{len(reused)} run(s) reused from {reuse}")
    _say(f"{len(fresh)} run(s) x {seeds} seed(s) of {trials} trials on {workers} worker(s), the largest teams first")
    _run_pool(fresh, workers, done)
    rows = []
    for name, (s, team, config) in sorted(plan.items(), key=lambda kv: (kv[1][1], kv[0])):
        success = {seed: cols["success"] for seed, cols in read_trials(Path(config.out) / "trials.csv").items()}
        rows += seed_rows(s, team, summaries[name], success)
    aggregates = aggregate(rows, trials)
    report = {
        "sizes": list(sizes),
        "trials": trials,
        "seeds": list(range(seeds)),
        "settings": {s.name: [t for t in sizes if s.runs_at(t)] for s in chosen},
        "worlds": {d: {t: world_options(d, t) for t in sizes} for d in sorted({s.domain for s in chosen})},
        "rows": rows,
        "aggregates": aggregates,
        "predictions": predictions(rows, trials),
        "bootstrap": {"level": CI_LEVEL, "resamples": BOOTSTRAP_RESAMPLES, "seed": BOOTSTRAP_SEED},
        "reused": reused,
        "wall_s": time.perf_counter() - start,
    }
    with open(out / "scale.csv", "w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=ROW_COLUMNS)
        writer.writeheader()
        writer.writerows({k: "" if v is None else v for k, v in r.items()} for r in rows)
    (out / "scale.json").write_text(json.dumps(report, indent=2) + "\n")
    report["figures"] = [str(p) for p in plot(aggregates, out, trials, seeds)]
    return report


def table(report: dict[str, Any]) -> str:
    """The aggregates and the predictions as markdown tables (the numbers of docs/results.md)."""
    level = f"{report['bootstrap']['level']:.0%}"
    lines = [
        f"| team | setting | final_success [{level}] | trials_to_80 [{level}] | trials_to_50 [{level}] | "
        f"nodes total [{level}] | nodes per agent [{level}] |",
        "|---|---|---|---|---|---|---|",
    ]
    for a in report["aggregates"]:
        cells = []
        for m, fmt in (("final_success", ".3f"), ("trials_to_80", ",.0f"), ("trials_to_50", ",.0f")):
            cells.append(_cell(a[m], fmt) + _never(a[m]))
        cells += [_cell(a["nodes_total"], ",.0f"), _cell(a["nodes_per_agent"], ",.1f")]
        lines.append(f"| {a['team']} | {a['setting']} | " + " | ".join(cells) + " |")
    lines += ["", f"| prediction | holds | estimate [{level} interval] |", "|---|---|---|"]
    for p in report["predictions"]:
        verdict = {True: "yes", False: "no", None: "n/a (a seed never reached the threshold)"}[p["holds"]]
        if p["holds"] is False and p["ci"][0] < p["bound"] < p["ci"][1]:
            verdict = "no (the interval straddles the bound)"
        lines.append(
            f"| {p['statistic']} {p['side']} {p['bound']:g} | {verdict} | "
            f"{p['estimate']:.2f} [{p['ci'][0]:.2f}, {p['ci'][1]:.2f}] |"
        )
    return "\n".join(lines) + "\n"


def _never(value: dict[str, Any]) -> str:
    never = value.get("never")
    return f" (never: seed {', '.join(map(str, never))})" if never else ""


def _cell(value: dict[str, Any], fmt: str) -> str:
    low, high = value["ci"]
    return f"{value['mean']:{fmt}} [{low:{fmt}}, {high:{fmt}}]"
