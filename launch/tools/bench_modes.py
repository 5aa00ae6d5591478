"""Modes benchmark (`falconet bench modes DOMAIN`): the same trials in-process and distributed in each of a list
of modes, (label, DistributedOptions overrides) each, with the env steps/s of every mode and their ratios to
the first distributed one. docs/performance.md, "Modes", explains the numbers.
"""

from __future__ import annotations

import argparse
import json
import tempfile
from dataclasses import fields
from importlib.metadata import version
from pathlib import Path
from typing import Any

from launch.config import RunConfig

INPROCESS = "in-process"
MODES: tuple[tuple[str, dict[str, Any]], ...] = (
    ("central over clients", {"policy": "central", "transport": "client"}),
    ("replica over clients", {"policy": "replica", "transport": "client"}),
    ("replica over peers", {"policy": "replica", "transport": "peer"}),
)
"""The distributed rows of `falconet bench modes`: (label, DistributedOptions overrides) each."""


def check_modes(modes: tuple[tuple[str, dict[str, Any]], ...]) -> None:
    """ValueError naming a label used twice or an override that DistributedOptions does not have."""
    from launch.distributed import DistributedOptions

    known = {f.name for f in fields(DistributedOptions)}
    labels = [label for label, _ in modes]
    if len(set(labels)) != len(labels) or INPROCESS in labels:
        raise ValueError(f"mode labels must be distinct and not {INPROCESS!r}, got {labels}")
    for label, overrides in modes:
        unknown = sorted(set(overrides) - known)
        if unknown:
            raise ValueError(f"mode {label!r}: DistributedOptions has no field {', '.join(unknown)}")


def bench_modes(
    domain: str,
    trials: int = 300,
    seed: int = 0,
    modes: tuple[tuple[str, dict[str, Any]], ...] = MODES,
    domain_options: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """One seed of `trials` trials of `domain` in-process, then distributed with each mode's overrides.

    A row's env steps/s is the seed's env steps over its wall time (the trials only: in-process from the
    seed's start, distributed the world's clock from its first trial; process start-up is not counted).
    """
    from launch.api import run
    from launch.distributed import DistributedOptions

    check_modes(modes)
    rows: list[dict[str, Any]] = []
    with tempfile.TemporaryDirectory(prefix="falconet-modes-") as tmp:
        for label, overrides in ((INPROCESS, None), *modes):
            config = RunConfig(
                domain,
                trials=trials,
                first_seed=seed,
                mode="inprocess" if overrides is None else "distributed",
                out=str(Path(tmp) / f"run{len(rows)}"),
                domain_options=dict(domain_options or {}),
            )
            options = None if overrides is None else DistributedOptions(**{"log_level": "WARNING", **overrides})
            result = run(config, options)  # its progress lines go to stderr
            (s,) = result.seeds
            rows.append(
                {
                    "mode": label,
                    "options": overrides,
                    "env_steps": s.env_steps,
                    "wall_s": s.wall_s,
                    "env_steps_per_s": s.env_steps / s.wall_s,
                    "final_success": result.final_success,
                    "missing": (s.faults or {}).get("missing_actions", 0),
                }
            )
    base = rows[1]["env_steps_per_s"] if len(rows) > 1 else rows[0]["env_steps_per_s"]
    for row in rows:
        row["vs_inprocess"] = row["env_steps_per_s"] / rows[0]["env_steps_per_s"]
        row["vs_first_distributed"] = row["env_steps_per_s"] / base
    return {"domain": domain, "trials": trials, "seed": seed, "rows": rows, "engine": _engine()}


def _engine() -> str:
    return f"the compiled field (policy_store/kernels.py, numba {version('numba')})"


def format_modes(result: dict[str, Any]) -> str:
    rows = result["rows"]
    first = rows[1]["mode"] if len(rows) > 1 else rows[0]["mode"]
    lines = [
        f"{result['domain']}, seed {result['seed']}, {result['trials']} trials; engine: {result['engine']}",
        f"  {'mode':<34} env steps/s | x in-process | x {first:<26} | final success | missing",
    ]
    for r in rows:
        lines.append(
            f"  {r['mode']:<34} {r['env_steps_per_s']:11,.0f} | {r['vs_inprocess']:12.2f} | "
            f"{r['vs_first_distributed']:{28}.2f} | {r['final_success']:13.3f} | {r['missing']:>7}"
        )
    return "\n".join(lines)


def modes_main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="falconet bench modes",
        description="The same trials in-process and distributed in each mode (central over clients, replica over clients "
        "and over peers): "
        "env steps/s and their ratios.",
    )
    p.add_argument("domain", help="minefield, herding, traffic or echo")
    p.add_argument("--trials", type=int, default=300, help="trials of the one seed (default 300)")
    p.add_argument("--seed", type=int, default=0, help="the seed (default 0)")
    p.add_argument("--json", type=Path, default=None, metavar="FILE", help="also write the numbers to FILE")
    args = p.parse_args(argv)
    if args.trials < 1 or args.seed < 0:
        raise ValueError(f"--trials must be >= 1 and --seed >= 0, got {args.trials} and {args.seed}")
    result = bench_modes(args.domain, args.trials, args.seed)
    print(format_modes(result))
    if args.json:
        args.json.write_text(json.dumps(result, indent=2) + "\n")
    return 0


__all__ = ["bench_modes", "format_modes", "modes_main", "check_modes", "MODES", "INPROCESS"]
