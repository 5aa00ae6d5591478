"""`falconet figures`: the paper's four experiments in one command (docs/results.md).

Five normal `falconet run`s under OUT/runs/ (traffic with a shared and with individual fields, the paper's
Figures 2 and 3; herding with the NAM, CAT and joint-action teams on a shared field, Figures 5 and 6), or those
`--only` names, then in OUT/ the figures as PNG (mean over seeds with the 95% bootstrap interval of the mean as
the band) with a CSV of the plotted numbers beside each, results.md (headline numbers and each claim of the
paper judged by its bootstrap interval over seeds) and figures.json (the same, machine-readable). In-process
runs share one worker pool; distributed runs go one after another.
"""

from __future__ import annotations

import csv
import json
import shutil
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from launch.config import PRESETS, RunConfig, check_preset, option_types, parse_option, parse_param, preset_settings
from launch.results import (
    BOOTSTRAP_RESAMPLES,
    BOOTSTRAP_SEED,
    CI_LEVEL,
    SeedResult,
    TrialsCsvRow,
    bootstrap_interval,
    curve_stats,
    plot_curve,
    read_trials,
    write_results,
)


@dataclass(frozen=True)
class Experiment:
    """One run of the figures: a name, a label for the plots, and what differs from a plain run."""

    name: str
    label: str
    domain: str
    sharing: str = "shared"
    sensing: str = "nam"


EXPERIMENTS = (
    Experiment("traffic-shared", "policy sharing", "traffic", sharing="shared"),
    Experiment("traffic-individual", "no policy sharing", "traffic", sharing="individual"),
    Experiment("herding-nam", "NAM", "herding", sensing="nam"),
    Experiment("herding-cat", "CAT", "herding", sensing="cat"),
    Experiment("herding-joint", "joint action", "herding", sensing="joint"),
)

FIGURES = (  # file stem, column, experiments in the figure
    ("fig2_traffic_success", "success", ("traffic-shared", "traffic-individual")),
    ("fig3_traffic_nodes", "nodes", ("traffic-shared", "traffic-individual")),
    ("fig5_herding_success", "success", ("herding-cat", "herding-nam", "herding-joint")),
    ("fig6_herding_nodes", "nodes", ("herding-cat", "herding-nam", "herding-joint")),
)


SEED_SETS: dict[str, range] = {"tuning": range(0, 5), "holdout": range(5, 15)}
"""The seeds the defaults were tuned on, and those the claims are judged on (`--holdout-seeds`); docs/tuning.md."""
DEFAULT_SEEDS = range(0, 10)  # `falconet figures` without a seed option


def parse_seed_list(text: str) -> range:
    """`--seed-list`: FIRST-LAST (inclusive, e.g. 5-14) or one seed; seeds are consecutive and >= 0."""
    parts = text.strip().split("-")
    if len(parts) > 2 or not all(p.strip().isdigit() for p in parts):
        raise ValueError(f"--seed-list: expected FIRST-LAST of seeds >= 0 (e.g. 5-14) or one seed, got {text!r}")
    first, last = int(parts[0]), int(parts[-1])
    if last < first:
        raise ValueError(f"--seed-list: the last seed must not be below the first, got {text!r}")
    return range(first, last + 1)


def seed_range(count: int | None = None, seed_list: str | None = None, holdout: bool = False) -> range:
    """The seeds of `falconet figures` from at most one of --seeds N (seeds 0..N-1), --seed-list and
    --holdout-seeds (SEED_SETS["holdout"]); DEFAULT_SEEDS without any."""
    if count is not None and count < 1:
        raise ValueError(f"--seeds must be a positive integer, got {count}")
    flags = (("--seeds", count is not None), ("--seed-list", seed_list is not None), ("--holdout-seeds", holdout))
    given = [flag for flag, present in flags if present]
    if len(given) > 1:
        raise ValueError(f"{' and '.join(given)} both name the seeds; give one of them")
    if count is not None:
        return range(count)
    if seed_list is not None:
        return parse_seed_list(seed_list)
    return SEED_SETS["holdout"] if holdout else DEFAULT_SEEDS


def seed_text(seeds: range) -> str:
    """A seed range as --seed-list spells it, e.g. 5-14."""
    return f"{seeds.start}" if len(seeds) == 1 else f"{seeds.start}-{seeds.stop - 1}"


def select(only: list[str] | None) -> tuple[str, ...]:
    """The experiments `--only` names (a domain names all of its experiments), in EXPERIMENTS order; all without."""
    if not only:
        return tuple(e.name for e in EXPERIMENTS)
    known = {e.name for e in EXPERIMENTS} | {e.domain for e in EXPERIMENTS}
    unknown = [name for name in only if name not in known]
    if unknown:
        raise ValueError(f"--only: unknown experiment {unknown[0]!r}; choose from {', '.join(sorted(known))}")
    return tuple(e.name for e in EXPERIMENTS if e.name in only or e.domain in only)


Overrides = dict[str, dict[str, Any]]
"""Per experiment name, KEY -> value: world options (`--option`) or FieldParams values (`--param`)."""


def parse_overrides(texts: list[str], flag: str, names: tuple[str, ...]) -> Overrides:
    """`falconet figures --option`/`--param` [NAME:]KEY=VALUE, for the experiments `names`: NAME (an
    experiment or a domain, as --only spells them) restricts a setting to those experiments; without it an
    option goes to every experiment whose world has KEY (at least one must), a parameter to all; a later
    setting of a KEY wins. VALUE is parsed as launch.config parses `falconet run`'s (ValueError naming what was
    wrong)."""
    out: Overrides = {name: {} for name in names}
    for text in texts:
        head, eq, tail = text.partition("=")
        prefix, colon, key = (part.strip() for part in head.rpartition(":"))
        setting = key + eq + tail
        if colon:
            target = [e for e in EXPERIMENTS if prefix in (e.name, e.domain)]
            if not target:
                known = sorted({e.name for e in EXPERIMENTS} | {e.domain for e in EXPERIMENTS})
                raise ValueError(f"{flag} {text!r}: unknown experiment {prefix!r}; choose from {', '.join(known)}")
        elif flag == "--option":
            target = [e for e in EXPERIMENTS if e.name in names and key in option_types(e.domain)]
            if not target:
                raise ValueError(f"--option {text!r}: no experiment run here has a world option {key!r}")
        else:
            target = list(EXPERIMENTS)
        k, v = parse_param(setting) if flag == "--param" else parse_option(target[0].domain, setting)
        for e in target:
            if e.name in out:
                out[e.name][k] = v
    return out


def preset_overrides(presets: list[str], names: tuple[str, ...]) -> tuple[Overrides, Overrides]:
    """The world options and FieldParams values of the PRESETS `presets` (`falconet figures --preset`), per
    experiment of `names` whose domain a preset covers; a ValueError names an unknown preset or one that covers
    none of the experiments run."""
    options: Overrides = {name: {} for name in names}
    params: Overrides = {name: {} for name in names}
    domains = {e.name: e.domain for e in EXPERIMENTS}
    for preset in presets:
        check_preset(preset)
        covered = [name for name in names if domains[name] in PRESETS[preset]]
        if not covered:
            raise ValueError(f"--preset {preset}: a preset of {', '.join(sorted(PRESETS[preset]))}; no such run here")
        for name in covered:
            preset_options, preset_params = preset_settings([preset], domains[name])
            options[name].update(preset_options)
            params[name].update(preset_params)
    return options, params


def merged(under: Overrides, over: Overrides) -> Overrides:
    """Per experiment, the settings of `over` on top of those of `under`."""
    return {name: {**under.get(name, {}), **over.get(name, {})} for name in {**under, **over}}


def configs(
    trials: int,
    seeds: range,
    mode: str,
    out: Path,
    workers: int,
    vehicles: int = 4,
    names: tuple[str, ...] | None = None,
    options: Overrides | None = None,
    params: Overrides | None = None,
) -> dict[str, RunConfig]:
    """The RunConfig of every experiment (or of those in `names`) on the consecutive seeds `seeds`, with the
    domain defaults (launch.config.DOMAIN_PARAMS) and, per experiment name, the world `options` and FieldParams
    `params` given (parse_overrides)."""
    if seeds.step != 1 or len(seeds) < 1:
        raise ValueError(f"the figures run on consecutive seeds, got {list(seeds)}")
    options, params = options or {}, params or {}
    return {
        e.name: RunConfig(
            domain=e.domain,
            trials=trials,
            seeds=len(seeds),
            first_seed=seeds.start,
            mode=mode,
            sharing=e.sharing,
            sensing=e.sensing,
            workers=workers,
            out=str(out / "runs" / e.name),
            domain_options={**({"vehicles": vehicles} if e.domain == "traffic" else {}), **options.get(e.name, {})},
            param_overrides=dict(params.get(e.name, {})),
        )
        for e in EXPERIMENTS
        if names is None or e.name in names
    }


def run_figures(
    trials: int,
    seeds: range,
    mode: str,
    out: Path,
    workers: int = 2,
    reuse: Path | None = None,
    only: list[str] | None = None,
    options: Overrides | None = None,
    params: Overrides | None = None,
) -> dict[str, Any]:
    """Run the five experiments (or those `only` names, see select; or reuse identical earlier runs) on `seeds`,
    with the per-experiment world `options` and FieldParams `params` on top of the defaults (parse_overrides),
    write the figures, their CSVs, results.md and figures.json; return the latter.

    `reuse`: a run whose reuse/runs/NAME/summary.json (of an earlier `falconet figures --out REUSE`) records the
    very configuration this command would run (domain, team, sharing, mode, trials, seeds, every learning
    parameter and merged world option) is not run again: its trials.csv and summary.json are copied and its curves
    read back. In-process runs are deterministic given their seeds, so this changes nothing but the time (a
    distributed run is copied as it was measured); a run whose configuration differs in anything is run
    afresh. figures.json lists the reused runs.
    """
    runs = configs(trials, seeds, mode, out, workers, names=select(only), options=options, params=params)
    start = time.perf_counter()
    summaries, results = {}, {}
    for name, config in runs.items():
        earlier = _reusable(reuse / "runs" / name, config) if reuse is not None else None
        if reuse is not None and earlier is not None:
            summaries[name], results[name] = earlier
            _copy_run(reuse / "runs" / name, Path(config.out))
    fresh = {name: config for name, config in runs.items() if name not in results}
    if fresh:
        results.update(_run_all(fresh, workers))
    for name, config in fresh.items():
        info = config.info()
        summaries[name] = write_results(Path(config.out), info, results[name], sum(r.wall_s for r in results[name]))
    labels = {e.name: e.label for e in EXPERIMENTS}
    for stem, column, names in FIGURES:
        curves = {labels[n]: results[n] for n in names if n in results}
        if curves:
            plot_curve(curves, column, out / f"{stem}.png", title_prefix=f"{stem.split('_')[0]}: ", band="ci")
            _write_curve_csv(out / f"{stem}.csv", curves, column)
    claims = check_claims(summaries)
    report = {
        "trials": trials,
        "seeds": list(seeds),
        "mode": mode,
        "wall_s": time.perf_counter() - start,
        "runs": {n: _headline(summaries[n]) for n in runs},
        "settings": {  # what --option and --param changed, per run
            n: {"options": (options or {}).get(n, {}), "params": (params or {}).get(n, {})}
            for n in runs
            if (options or {}).get(n) or (params or {}).get(n)
        },
        "claims": claims,
        "bootstrap": {"level": CI_LEVEL, "resamples": BOOTSTRAP_RESAMPLES, "seed": BOOTSTRAP_SEED},
        "reused": {n: str(reuse / "runs" / n) for n in runs if n not in fresh and reuse is not None},
    }
    (out / "figures.json").write_text(json.dumps(report, indent=2) + "\n")
    (out / "results.md").write_text(markdown(report))
    return report


def _reusable(run_dir: Path, config: RunConfig) -> tuple[dict[str, Any], list[SeedResult]] | None:
    """The summary and per-seed results of an earlier run in `run_dir` if it ran exactly `config`, else None."""
    try:
        summary = json.loads((run_dir / "summary.json").read_text())
        trials = read_trials(run_dir / "trials.csv")
    except (OSError, ValueError, KeyError):
        return None
    wanted = {
        "domain": config.domain,
        "sensing": config.sensing,
        "sharing": config.sharing,
        "mode": config.mode,
        "trials": config.trials,
        "seeds": config.seed_list,
        "params": config.params.to_dict(),
        "world_options": config.world_options,
    }
    if any(summary.get(k) != v for k, v in wanted.items()) or sorted(trials) != config.seed_list:
        return None
    if any(len(trials[s]["trial"]) != config.trials for s in config.seed_list):
        return None
    results = []
    for seed, nodes in zip(config.seed_list, summary["field_nodes_final"]):
        cols = trials[seed]
        rows = [
            TrialsCsvRow(seed, int(t), float(su), int(st), int(n), float(e), float(w))
            for t, su, st, n, e, w in zip(
                cols["trial"], cols["success"], cols["steps"], cols["nodes"], cols["epsilon"], cols["wall_s"]
            )
        ]
        results.append(SeedResult(seed, rows, dict(nodes), int(cols["steps"].sum()), 0, float(cols["wall_s"][-1])))
    return summary, results


def _copy_run(src: Path, dst: Path) -> None:
    """The results contract of a reused run, copied into this command's output."""
    dst.mkdir(parents=True, exist_ok=True)
    for name in ("trials.csv", "summary.json", "success.png", "nodes.png"):
        if (src / name).exists() and (src / name).resolve() != (dst / name).resolve():
            shutil.copyfile(src / name, dst / name)


def _run_all(runs: dict[str, RunConfig], workers: int) -> dict[str, list[SeedResult]]:
    if next(iter(runs.values())).mode == "inprocess":
        from launch.inprocess import run_tasks

        tasks = [(c, s) for c in runs.values() for s in c.seed_list]
        flat = run_tasks(tasks, workers)
        out, i = {}, 0
        for name, config in runs.items():
            out[name], i = flat[i : i + config.seeds], i + config.seeds
        return out
    from launch.distributed import DistributedOptions, run_distributed

    out = {}
    for name, config in runs.items():
        print(f"falconet figures: {name} over the bus", file=sys.stderr, flush=True)
        out[name] = run_distributed(config, DistributedOptions())[0]
    return out


CURVE_CSV_COLUMNS = ("mean", "ci_low", "ci_high")  # per curve in a figure's CSV: the line and its band


def _write_curve_csv(path: Path, curves: dict[str, list[SeedResult]], column: str) -> None:
    stats = {label: curve_stats(res, column, band="ci") for label, res in curves.items()}
    x = next(iter(stats.values()))[0]
    with open(path, "w", newline="") as fh:
        writer = csv.writer(fh)
        writer.writerow(["trial"] + [f"{label} {k}" for label in stats for k in CURVE_CSV_COLUMNS])
        for i, t in enumerate(x):
            writer.writerow([int(t)] + [f"{stats[label][k][i]:.4f}" for label in stats for k in (1, 2, 3)])


def _headline(summary: dict[str, Any]) -> dict[str, Any]:
    keys = (
        "final_success",
        "final_success_per_seed",
        "trials_to_80",
        "trials_to_80_per_seed",
        "nodes_total_final",
        "nodes_max_field_final",
        "wall_s",
    )
    return {k: summary[k] for k in keys}


@dataclass(frozen=True)
class Bound:
    """One inequality of a claim: a statistic of per-seed measures of one or two runs against a bound.

    `kind` "mean" is the mean over seeds of runs[0]'s measure, "ratio" the mean of runs[0]'s over the mean of
    runs[1]'s, "difference" the mean of runs[0]'s minus the mean of runs[1]'s. It holds when its whole
    bootstrap interval lies on the bound's side (`side` ">=", ">" or "<="). `paper` is the paper's own number
    for the statistic, where it states one."""

    statistic: str
    kind: str
    measure: str
    runs: tuple[str, ...]
    side: str
    bound: float
    paper: float | None = None


@dataclass(frozen=True)
class Claim:
    """A claim of the paper as testable bounds; it holds when every one of them holds."""

    text: str
    bounds: tuple[Bound, ...]


MEASURES = ("final_success", "trials_to_80", "nodes_total", "nodes_max_field")
STATISTICS: dict[str, Callable[..., np.ndarray]] = {  # per kind: one (resamples x seeds) array per run -> values
    "mean": lambda a: a.mean(axis=1),
    "ratio": lambda a, b: a.mean(axis=1) / b.mean(axis=1),
    "difference": lambda a, b: a.mean(axis=1) - b.mean(axis=1),
}
SIDES: dict[str, Callable[[float, float], bool]] = {
    ">=": lambda x, bound: x >= bound,
    ">": lambda x, bound: x > bound,
    "<=": lambda x, bound: x <= bound,
}

NAM, CAT, JOINT = "herding-nam", "herding-cat", "herding-joint"
SHARED, INDIVIDUAL = "traffic-shared", "traffic-individual"
CLAIMS = (
    Claim(
        "herding: NAM final success >= 0.80", (Bound("NAM final_success", "mean", "final_success", (NAM,), ">=", 0.8),)
    ),
    Claim(
        "herding: CAT learns (>= 0.5) but ends below NAM",
        (
            Bound("CAT final_success", "mean", "final_success", (CAT,), ">=", 0.5),
            Bound("NAM - CAT final_success", "difference", "final_success", (NAM, CAT), ">", 0.0),
        ),
    ),
    Claim(
        "herding: joint action learns (> 0) but ends below NAM and CAT",
        (
            Bound("joint final_success", "mean", "final_success", (JOINT,), ">", 0.0),
            Bound("NAM - joint final_success", "difference", "final_success", (NAM, JOINT), ">", 0.0),
            Bound("CAT - joint final_success", "difference", "final_success", (CAT, JOINT), ">", 0.0),
        ),
    ),
    Claim(
        "herding: nodes NAM < CAT < joint",
        (
            Bound("CAT / NAM nodes", "ratio", "nodes_total", (CAT, NAM), ">", 1.0),
            Bound("joint / CAT nodes", "ratio", "nodes_total", (JOINT, CAT), ">", 1.0),
        ),
    ),
    Claim(
        "traffic: trials_to_80 shared <= 0.6 x individual",
        (Bound("shared / individual trials_to_80", "ratio", "trials_to_80", (SHARED, INDIVIDUAL), "<=", 0.6, 0.5),),
    ),
    Claim(
        "traffic: total nodes individual >= 1.3 x shared",
        (Bound("individual / shared nodes", "ratio", "nodes_total", (INDIVIDUAL, SHARED), ">=", 1.3, 1.5),),
    ),
    Claim(
        "traffic: the shared field is larger than the largest individual field",
        (Bound("shared / largest individual field", "ratio", "nodes_max_field", (SHARED, INDIVIDUAL), ">", 1.0),),
    ),
)


def per_seed(summary: dict[str, Any], measure: str) -> list[float | None]:
    """One run's per-seed values of a measure (MEASURES) from its summary.json; None: the seed never reached 0.8."""
    if measure == "final_success":
        return [float(v) for v in summary["final_success_per_seed"]]
    if measure == "trials_to_80":
        return [None if v is None else float(v) for v in summary["trials_to_80_per_seed"]]
    if measure == "nodes_total":
        return [float(sum(f.values())) for f in summary["field_nodes_final"]]
    if measure == "nodes_max_field":
        return [float(max(f.values())) for f in summary["field_nodes_final"]]
    raise ValueError(f"unknown measure {measure!r}; known: {', '.join(MEASURES)}")


def judge(low: float, high: float, side: str, bound: float) -> bool:
    """Whether the interval [low, high] lies wholly on the bound's side: above it for ">=" and ">", below for "<="."""
    return SIDES[side](high if side == "<=" else low, bound)


def check_bound(b: Bound, summaries: dict[str, dict[str, Any]]) -> dict[str, Any]:
    """A bound measured: the statistic over all seeds, its bootstrap interval over seeds (the same resampled
    seeds for each run) and whether it holds. A seed that never reaches 0.8 leaves a trials_to_80 bound
    undecided (holds None); the interval then counts that seed at its run's trial count + 1."""
    seeds = [summaries[r]["seeds"] for r in b.runs]
    if any(s != seeds[0] for s in seeds):
        raise ValueError(f"{b.statistic}: the runs {', '.join(b.runs)} ran on different seeds {seeds}")
    values = {r: per_seed(summaries[r], b.measure) for r in b.runs}
    never = {r: [s for s, v in zip(seeds[0], vs) if v is None] for r, vs in values.items()}
    samples = [np.array([summaries[r]["trials"] + 1 if v is None else v for v in vs]) for r, vs in values.items()]
    statistic = STATISTICS[b.kind]
    estimate = float(statistic(*(a[None, :] for a in samples))[0])
    low, high = bootstrap_interval(samples, statistic)
    return {
        "statistic": b.statistic,
        "kind": b.kind,
        "measure": b.measure,
        "estimate": estimate,
        "ci": [low, high],
        "side": b.side,
        "bound": b.bound,
        "holds": None if any(never.values()) else judge(low, high, b.side, b.bound),
        "straddles_bound": low < b.bound < high,
        "paper": b.paper,
        "ci_contains_paper": None if b.paper is None else low <= b.paper <= high,
        "means": {r: float(a.mean()) for r, a in zip(b.runs, samples)},
        "never_reached_80": {r: s for r, s in never.items() if s},
    }


def check_claims(s: dict[str, dict[str, Any]]) -> list[dict[str, Any]]:
    """Every claim whose runs are all in `s` (a summary.json per run name), each bound with its estimate and
    bootstrap interval; a claim holds when all its bounds do, fails when one fails, and is undecided (None)
    otherwise."""
    checked = []
    for claim in CLAIMS:
        if not all(r in s for b in claim.bounds for r in b.runs):
            continue
        bounds = [check_bound(b, s) for b in claim.bounds]
        verdicts = [b["holds"] for b in bounds]
        holds = False if False in verdicts else (True if all(verdicts) else None)
        checked.append({"claim": claim.text, "holds": holds, "bounds": bounds})
    return checked


def _fmt(v: float | None) -> str:
    return "never" if v is None else f"{v:,.0f}"


def markdown(report: dict[str, Any]) -> str:
    """results.md: one table of headline numbers, one of the paper's claims with their bootstrap intervals."""
    seeds, boot = report["seeds"], report["bootstrap"]
    lines = [
        f"# falconet figures: {report['trials']} trials x {len(seeds)} seed(s) "
        f"(seeds {seed_text(range(seeds[0], seeds[-1] + 1))}), {report['mode']}",
        "",
        "| run | final_success | trials_to_80 | nodes (total) | nodes (largest field) |",
        "|---|---|---|---|---|",
    ]
    for name, h in report["runs"].items():
        lines.append(
            f"| {name} | {h['final_success']:.3f} | {_fmt(h['trials_to_80'])} | "
            f"{_fmt(h['nodes_total_final'])} | {_fmt(h['nodes_max_field_final'])} |"
        )
    level = f"{boot['level']:.0%}"
    lines += [
        "",
        f"| claim (the paper's) | holds | statistic: estimate [{level} interval] | holds when | means over seeds |",
        "|---|---|---|---|---|",
    ]
    for c in report["claims"]:
        verdict = {True: "yes", False: "no", None: "n/a"}[c["holds"]]
        if c["holds"] is False and not any(b["holds"] is False and not b["straddles_bound"] for b in c["bounds"]):
            verdict = "no (the interval straddles the bound)"
        stats = "; ".join(_bound_estimate(b) for b in c["bounds"])
        needs = "; ".join(_bound_needs(b) for b in c["bounds"])
        means = "; ".join(_bound_means(b) for b in c["bounds"])
        lines.append(f"| {c['claim']} | {verdict} | {stats} | {needs} | {means} |")
    if report.get("settings"):
        lines += [
            "",
            "Changed from the domain defaults: "
            + "; ".join(
                f"{n} " + ", ".join(f"{k}={_setting(v)}" for k, v in {**s["options"], **s["params"]}.items())
                for n, s in report["settings"].items()
            )
            + ".",
        ]
    if report.get("reused"):
        lines += [
            "",
            "Reused from an identical earlier run (not run again): "
            + ", ".join(f"{n} ({path})" for n, path in report["reused"].items())
            + ".",
        ]
    lines += [
        "",
        f"wall time {report['wall_s']:.0f} s. final_success: mean success over the last 10% of trials, "
        "averaged over seeds; trials_to_80: first trial where the 100-trial moving average reaches 0.8 "
        "(mean over seeds; never if a seed does not reach it). Each claim's statistic is a mean, ratio of means "
        f"or difference of means over seeds; its {level} interval is a percentile bootstrap over seeds "
        f"({boot['resamples']:,} resamples, the same seeds for every run, bootstrap seed {boot['seed']}), and a "
        'claim holds only when every interval lies wholly on its side of the bound; "straddles": the interval '
        "holds the bound, so these seeds show the claim neither way; n/a: a seed never reached 0.8 (counted at "
        "the trial count + 1 in the interval shown).",
        "",
    ]
    return "\n".join(lines)


def _setting(value: Any) -> str:
    """A setting's value as --option and --param spell it (tuples comma-separated)."""
    return ",".join(map(str, value)) if isinstance(value, (tuple, list)) else str(value)


def _bound_estimate(b: dict[str, Any]) -> str:
    digits = 2 if b["kind"] == "ratio" else 3
    low, high = b["ci"]
    return f"{b['statistic']}: {b['estimate']:.{digits}f} [{low:.{digits}f}, {high:.{digits}f}]"


def _bound_needs(b: dict[str, Any]) -> str:
    text = f"interval {b['side']} {b['bound']:g}"
    if b["paper"] is not None:
        where = "inside" if b["ci_contains_paper"] else "outside"
        text += f" (paper {b['paper']:g}: {where} the interval)"
    return text


def _bound_means(b: dict[str, Any]) -> str:
    success = b["measure"] == "final_success"
    text = ", ".join(f"{run} {m:.3f}" if success else f"{run} {m:,.0f}" for run, m in b["means"].items())
    never = [f"{run} on seed(s) {', '.join(map(str, seeds))}" for run, seeds in b["never_reached_80"].items()]
    return text + (f" (never reached 0.8: {'; '.join(never)})" if never else "")
