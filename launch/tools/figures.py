"""`falconet figures`: the paper's four experiments in one command (docs/results.md).

Five normal `falconet run`s under OUT/runs/ (traffic with a shared and with individual fields, the paper's
Figures 2 and 3; herding with the NAM, CAT and joint-action teams on a shared field, Figures 5 and 6), then in
OUT/ the four figures as PNG (mean over seeds with a min-max band) with a CSV of the plotted numbers beside
each, results.md (headline numbers and each claim of the paper checked against them) and figures.json (the
same, machine-readable). In-process runs share one worker pool; distributed runs go one after another.
"""

from __future__ import annotations

import csv
import json
import shutil
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from launch.config import RunConfig
from launch.results import SeedResult, TrialsCsvRow, curve_stats, plot_curve, read_trials, write_results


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


def configs(trials: int, seeds: int, mode: str, out: Path, workers: int, vehicles: int = 4) -> dict[str, RunConfig]:
    """The RunConfig of every experiment, with the domain defaults (launch.config.DOMAIN_PARAMS)."""
    return {
        e.name: RunConfig(
            domain=e.domain,
            trials=trials,
            seeds=seeds,
            mode=mode,
            sharing=e.sharing,
            sensing=e.sensing,
            workers=workers,
            out=str(out / "runs" / e.name),
            domain_options={"vehicles": vehicles} if e.domain == "traffic" else {},
        )
        for e in EXPERIMENTS
    }


def run_figures(
    trials: int, seeds: int, mode: str, out: Path, workers: int = 2, reuse: Path | None = None
) -> dict[str, Any]:
    """Run the five experiments (or reuse identical earlier runs), write the figures, their CSVs, results.md and
    figures.json; return the latter.

    `reuse`: a run whose reuse/runs/NAME/summary.json (of an earlier `falconet figures --out REUSE`) records the
    very configuration this command would run (domain, team, sharing, mode, trials, seeds, every learning
    parameter and domain option) is not run again: its trials.csv and summary.json are copied and its curves
    read back. In-process runs are deterministic given their seeds, so this changes nothing but the time (a
    distributed run is copied as it was measured); a run whose configuration differs in anything is run
    afresh. figures.json lists the reused runs.
    """
    runs = configs(trials, seeds, mode, out, workers)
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
        info = {**config.to_dict(), "params": config.params.to_dict()}
        summaries[name] = write_results(Path(config.out), info, results[name], sum(r.wall_s for r in results[name]))
    labels = {e.name: e.label for e in EXPERIMENTS}
    for stem, column, names in FIGURES:
        curves = {labels[n]: results[n] for n in names}
        plot_curve(curves, column, out / f"{stem}.png", title_prefix=f"{stem.split('_')[0]}: ")
        _write_curve_csv(out / f"{stem}.csv", curves, column)
    claims = check_claims(summaries)
    report = {
        "trials": trials,
        "seeds": seeds,
        "mode": mode,
        "wall_s": time.perf_counter() - start,
        "runs": {n: _headline(summaries[n]) for n in runs},
        "claims": claims,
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
        "domain_options": config.domain_options,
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


def _write_curve_csv(path: Path, curves: dict[str, list[SeedResult]], column: str) -> None:
    stats = {label: curve_stats(res, column) for label, res in curves.items()}
    x = next(iter(stats.values()))[0]
    with open(path, "w", newline="") as fh:
        writer = csv.writer(fh)
        writer.writerow(["trial"] + [f"{label} {k}" for label in stats for k in ("mean", "min", "max")])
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


def check_claims(s: dict[str, dict[str, Any]]) -> list[dict[str, Any]]:
    """The paper's claims as testable thresholds, each with whether it holds and the measured numbers."""
    nam, cat, joint = (s[f"herding-{t}"] for t in ("nam", "cat", "joint"))
    shared, indiv = s["traffic-shared"], s["traffic-individual"]
    t80_s, t80_i = shared["trials_to_80"], indiv["trials_to_80"]

    def claim(text: str, holds: bool | None, measured: str) -> dict[str, Any]:
        return {"claim": text, "holds": holds, "measured": measured}

    return [
        claim("herding: NAM final success >= 0.80", nam["final_success"] >= 0.80, f"{nam['final_success']:.3f}"),
        claim(
            "herding: CAT learns (>= 0.5) but ends below NAM",
            0.5 <= cat["final_success"] < nam["final_success"],
            f"CAT {cat['final_success']:.3f}, NAM {nam['final_success']:.3f}",
        ),
        claim(
            "herding: joint action ends below NAM and CAT",
            joint["final_success"] < min(nam["final_success"], cat["final_success"]),
            f"joint {joint['final_success']:.3f}",
        ),
        claim(
            "herding: nodes NAM < CAT < joint",
            nam["nodes_total_final"] < cat["nodes_total_final"] < joint["nodes_total_final"],
            f"{nam['nodes_total_final']:.0f} < {cat['nodes_total_final']:.0f} < {joint['nodes_total_final']:.0f}",
        ),
        claim(
            "traffic: trials_to_80 shared <= 0.6 x individual",
            None if t80_s is None or t80_i is None else t80_s <= 0.6 * t80_i,
            f"shared {_fmt(t80_s)}, individual {_fmt(t80_i)}"
            + ("" if t80_s is None or t80_i is None else f" (ratio {t80_s / t80_i:.2f})"),
        ),
        claim(
            "traffic: total nodes individual >= 1.3 x shared",
            indiv["nodes_total_final"] >= 1.3 * shared["nodes_total_final"],
            f"individual {indiv['nodes_total_final']:.0f}, shared {shared['nodes_total_final']:.0f} "
            f"(ratio {indiv['nodes_total_final'] / max(shared['nodes_total_final'], 1):.2f})",
        ),
        claim(
            "traffic: the shared field is larger than the largest individual field",
            shared["nodes_max_field_final"] > indiv["nodes_max_field_final"],
            f"shared {shared['nodes_max_field_final']:.0f}, largest individual {indiv['nodes_max_field_final']:.0f}",
        ),
    ]


def _fmt(v: float | None) -> str:
    return "never" if v is None else f"{v:.0f}"


def markdown(report: dict[str, Any]) -> str:
    """results.md: one table of headline numbers, one of the paper's claims."""
    lines = [
        f"# falconet figures: {report['trials']} trials x {report['seeds']} seed(s), {report['mode']}",
        "",
        "| run | final_success | trials_to_80 | nodes (total) | nodes (largest field) |",
        "|---|---|---|---|---|",
    ]
    for name, h in report["runs"].items():
        lines.append(
            f"| {name} | {h['final_success']:.3f} | {_fmt(h['trials_to_80'])} | "
            f"{h['nodes_total_final']:.0f} | {h['nodes_max_field_final']:.0f} |"
        )
    lines += ["", "| claim (the paper's) | holds | measured |", "|---|---|---|"]
    for c in report["claims"]:
        verdict = {True: "yes", False: "no", None: "n/a"}[c["holds"]]
        lines.append(f"| {c['claim']} | {verdict} | {c['measured']} |")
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
        "(mean over seeds; never if a seed does not reach it).",
        "",
    ]
    return "\n".join(lines)
