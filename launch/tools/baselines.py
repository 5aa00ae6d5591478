"""`falconet baselines herding|traffic`: the hand-written and trivial policies of a world, measured over many
trials, printed as a table and optionally written as JSON; the figures in docs/worlds.md come from it.

Herding trial t uses world seed first_seed + t (default 10,000 on: seeds no run uses), the policies' coin flips
one RNG seeded 0. Traffic trial t uses seed first_seed + t for the world and the policy (default 0 on).
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from launch.config import DOMAIN_OPTIONS, domain_defaults
from world_server.domains import herding_policies as hp
from world_server.domains.herding import SHEPHERDS, HerdingWorld
from world_server.domains.traffic import TrafficWorld
from world_server.domains.traffic_policies import POLICIES, play

DOMAINS = ("herding", "traffic")
FIRST_SEEDS = {"herding": 10_000, "traffic": 0}

# name -> (what it is, the frame its policies see and move in, its variants: one team policy each; a row reports
# the best variant)
HERDING_ROWS: dict[str, tuple[str, str, dict[str, hp.TeamPolicy]]] = {
    "stay": ("every shepherd stays", "world", {"team": hp.each(hp.stay_policy)}),
    "random": ("every shepherd takes uniformly random valid moves", "world", {"team": hp.each(hp.random_policy)}),
    "lone": (
        "one shepherd alone, the others stay: the best of each of the first three shepherds (one per border) "
        "herding with full information (lone_herder), playing its team side, or playing the fleeing sheep's "
        "nam_policy",
        "world",
        {
            **{f"{agent} lone_herder": hp.lone_herder(i) for i, agent in enumerate(SHEPHERDS)},
            **{f"{agent} side": hp.alone(i, hp.side_policy(hp.SIDES[i])) for i, agent in enumerate(SHEPHERDS)},
            **{f"{agent} nam_policy": hp.alone(i, hp.nam_policy) for i, agent in enumerate(SHEPHERDS)},
        },
    ),
    "team": (
        "team_policy: each shepherd takes its side (west, north, east by its index modulo 3) of its nearest "
        "sheep from its NAM state",
        "world",
        {"team": hp.team_policy},
    ),
    "ego-shared": (
        "ego_policy: one policy played by every shepherd in its own ego frame (frame=ego), no index",
        "ego",
        {"team": hp.each(hp.ego_policy)},
    ),
    "flee-policy": (
        "nam_policy, written for the fleeing sheep, played by every shepherd",
        "world",
        {"team": hp.each(hp.nam_policy)},
    ),
}


def herding_baselines(trials: int, first_seed: int = FIRST_SEEDS["herding"], **options: Any) -> list[dict[str, Any]]:
    """One row per HERDING_ROWS entry: success, escape and timeout fractions of its best variant (the one with
    the most sheep corralled), the fraction of the sheep it corralled, and every variant's success."""
    sheep = HerdingWorld(**options).n_sheep  # bad options fail before any trial
    rows = []
    for name, (what, frame, variants) in HERDING_ROWS.items():
        start = time.perf_counter()
        framed = {**options, "frame": frame}  # a policy sees the frame it is written for, whatever --option says
        counts = {v: hp.measure(team, trials, first_seed, **framed) for v, team in variants.items()}
        best = max(counts, key=lambda v: (counts[v]["corralled"], counts[v]["success"]))
        rows.append(
            {
                "policy": name,
                "what": what,
                **{k: counts[best][k] / trials for k in ("success", "escape", "timeout")},
                "corralled": counts[best]["corralled"] / (trials * sheep),
                "best_variant": best,
                "variants": {v: c["success"] / trials for v, c in counts.items()},
                "wall_s": round(time.perf_counter() - start, 2),
            }
        )
    return rows


def traffic_baselines(trials: int, first_seed: int = FIRST_SEEDS["traffic"], **options: Any) -> list[dict[str, Any]]:
    """One row per traffic policy, and random driving of a lone vehicle (what the step limit alone allows):
    the fractions of vehicles that succeed, collide and time out, of trials with a collision, the longest
    trial."""
    world = TrafficWorld(**options)
    runs = [(name, name, world) for name in POLICIES]
    runs.append(("random-alone", "random", TrafficWorld(**{**options, "vehicles": 1})))
    rows = []
    for label, policy, w in runs:
        start = time.perf_counter()
        counts = {"success": 0, "collision": 0, "timeout": 0}
        crashed = longest = 0
        for seed in range(first_seed, first_seed + trials):
            outcomes = play(w, policy, seed).values()
            for outcome in outcomes:
                counts[outcome] += 1
            crashed += "collision" in outcomes
            longest = max(longest, w.steps)
        vehicles = trials * len(w.possible_agents)
        rows.append(
            {
                "policy": label,
                "vehicles": len(w.possible_agents),
                **{k: v / vehicles for k, v in counts.items()},
                "trials_with_collision": crashed / trials,
                "longest_trial": longest,
                "wall_s": round(time.perf_counter() - start, 2),
            }
        )
    return rows


MEASURES: dict[str, Callable[..., list[dict[str, Any]]]] = {"herding": herding_baselines, "traffic": traffic_baselines}
COLUMNS = {
    "herding": ("success", "corralled", "escape", "timeout"),
    "traffic": ("success", "collision", "timeout", "trials_with_collision"),
}


def table(domain: str, rows: list[dict[str, Any]]) -> str:
    """The rows as a Markdown table, fractions as percentages."""
    columns = COLUMNS[domain]
    lines = ["| policy | " + " | ".join(columns) + " |", "|---" * (len(columns) + 1) + "|"]
    for row in rows:
        lines.append(f"| {row['policy']} | " + " | ".join(f"{100 * row[c]:.1f}%" for c in columns) + " |")
    return "\n".join(lines)


def run_baselines(
    domain: str,
    trials: int,
    first_seed: int | None,
    options: dict[str, Any],
    json_path: Path | None,
    replay: Path | None = None,
) -> dict[str, Any]:
    """Measure `domain`'s baselines in the world a default run plays (launch.config.DOMAIN_OPTIONS, NAM sensing)
    with `options` over it, print the table and the options, write the report to `json_path` when given and, for
    herding, the first trial of the team policy as a GIF (or PNG strip) to `replay`; returns the report."""
    if domain not in MEASURES:
        raise ValueError(f"baselines: no baselines for {domain!r}; choose one of {', '.join(DOMAINS)}")
    if replay is not None and domain != "herding":
        raise ValueError("--replay draws the herding team policy's first trial; it is a herding option")
    if trials < 1:
        raise ValueError(f"--trials must be a positive integer, got {trials}")
    first = FIRST_SEEDS[domain] if first_seed is None else first_seed
    if first < 0:
        raise ValueError(f"--first-seed must be >= 0, got {first}")
    options = {**domain_defaults(DOMAIN_OPTIONS, domain, "nam"), **options}  # the game a default run plays
    rows = MEASURES[domain](trials, first, **options)
    report = {"domain": domain, "trials": trials, "first_seed": first, "options": options, "rows": rows}
    print(f"{domain} baselines: {trials} trials per policy, seeds {first}-{first + trials - 1}, options {options}")
    print(table(domain, rows))
    if json_path is not None:
        json_path.parent.mkdir(parents=True, exist_ok=True)
        json_path.write_text(json.dumps(report, indent=2) + "\n")
    if replay is not None:
        from launch.tools.replay import recording, render

        frames: list[str] = []
        counts = hp.measure(hp.team_policy, 1, first, frames=frames, **{**options, "frame": "world"})
        render(recording("herding", first, 0, frames, f"team policy, {next(iter(counts))}"), replay)
    return report
