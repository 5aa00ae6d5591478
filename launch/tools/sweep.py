"""`falconet sweep`: run a grid of parameter settings and collect their summaries into one CSV. Each
`--vary KEY=V1|V2|...` adds an axis (KEY a FieldParams name, values as for --param); the grid is their product.
Every (setting, seed) pair is one task for the worker pool, so every worker stays busy.
"""

from __future__ import annotations

import csv
import itertools
import json
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

from launch.config import RunConfig, parse_param
from launch.inprocess import run_tasks
from launch.results import summarize

SWEEP_COLUMNS = [
    "setting",
    "final_success",
    "final_success_min",
    "trials_to_80",
    "nodes_total_final",
    "nodes_max_field_final",
    "wall_s",
]


def parse_axes(items: list[str]) -> list[tuple[str, list[Any]]]:
    """['rho=0.2,0.2,0.8|0.2,0.2,0.9', 'eta=0.5|0.7'] -> [('rho', [...]), ('eta', [0.5, 0.7])]."""
    axes = []
    for item in items:
        key, _, raw = item.partition("=")
        values = [parse_param(f"{key}={v}")[1] for v in raw.split("|")]
        axes.append((key.strip(), values))
    return axes


def run_sweep(base: RunConfig, axes: list[tuple[str, list[Any]]], out: Path) -> list[dict[str, Any]]:
    """Run every grid point over base.seeds seeds; write out/sweep.csv and out/sweep.json; return the rows."""
    keys = [k for k, _ in axes]
    settings = [dict(zip(keys, combo)) for combo in itertools.product(*(v for _, v in axes))]
    configs = [replace(base, param_overrides={**base.param_overrides, **s}) for s in settings]
    tasks = [(c, seed) for c in configs for seed in c.seed_list]
    start = time.perf_counter()
    results = run_tasks(tasks, base.workers)
    rows = []
    for i, (setting, config) in enumerate(zip(settings, configs)):
        mine = results[i * base.seeds : (i + 1) * base.seeds]
        info = config.info()
        summary = summarize(info, mine, sum(r.wall_s for r in mine))
        rows.append(
            {
                "setting": json.dumps(setting),
                **{c: summary[c] for c in SWEEP_COLUMNS[1:] if c in summary},
                "final_success_min": min(summary["final_success_per_seed"]),
                "summary": summary,
            }
        )
    out.mkdir(parents=True, exist_ok=True)
    with open(out / "sweep.csv", "w", newline="") as fh:
        writer = csv.DictWriter(fh, SWEEP_COLUMNS, extrasaction="ignore")
        writer.writeheader()
        writer.writerows(rows)
    (out / "sweep.json").write_text(json.dumps([r["summary"] for r in rows], indent=2) + "\n")
    print(f"sweep of {len(settings)} setting(s) x {base.seeds} seed(s) in {time.perf_counter() - start:.0f}s")
    for row in sorted(rows, key=lambda r: -r["final_success"]):
        print(
            f"  final_success {row['final_success']:.3f} (min {row['final_success_min']:.3f}) "
            f"nodes {row['nodes_total_final']:.0f}  {row['setting']}"
        )
    return rows
