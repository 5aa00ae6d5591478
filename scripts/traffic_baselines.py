"""Measure the traffic world with its baseline policies (world_server/domains/traffic_policies.py).

Plays --trials trials of each policy and prints, per policy, the mean success fraction (the fraction of vehicles
that succeed in a trial, averaged over trials), the fractions of vehicles that collided or timed out and of
trials with at least one collision, and the longest trial. A lone random vehicle (A alone) is measured too, to show
what the step limit alone allows random driving.

    python scripts/traffic_baselines.py --trials 1000
"""

from __future__ import annotations

import argparse
import time

from world_server.domains.traffic import TrafficWorld
from world_server.domains.traffic_policies import POLICIES, play


def measure(world: TrafficWorld, name: str, trials: int, first_seed: int = 0) -> dict[str, float]:
    """Outcome statistics of `trials` trials of policy `name` (seeds first_seed, first_seed + 1, ...)."""
    counts = {"success": 0, "collision": 0, "timeout": 0}
    crashed_trials = longest = 0
    for seed in range(first_seed, first_seed + trials):
        outcomes = play(world, name, seed).values()
        for outcome in outcomes:
            counts[outcome] += 1
        crashed_trials += "collision" in outcomes
        longest = max(longest, world.steps)
    vehicles = trials * len(world.possible_agents)
    return {
        **{k: v / vehicles for k, v in counts.items()},
        "trials_with_collision": crashed_trials / trials,
        "longest_trial": longest,
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--trials", type=int, default=1000, help="trials per policy (default 1000)")
    p.add_argument("--vehicles", type=int, default=4, help="team size 1..6 (default 4)")
    p.add_argument("--max-steps", type=int, default=None, help="step limit (default: the world's)")
    p.add_argument("--map", default=None, help="map file (default: the shipped map)")
    p.add_argument("--first-seed", type=int, default=0, help="first policy seed (default 0)")
    args = p.parse_args(argv)
    options = {"map_path": args.map, "vehicles": args.vehicles}
    if args.max_steps is not None:
        options["max_steps"] = args.max_steps
    world = TrafficWorld(**options)
    print(f"traffic: {args.vehicles} vehicles, max_steps {world.max_steps}, {args.trials} trials per policy")
    runs = [(name, world) for name in POLICIES] + [("random (A alone)", TrafficWorld(**{**options, "vehicles": 1}))]
    for label, w in runs:
        start = time.perf_counter()
        r = measure(w, label.split()[0], args.trials, args.first_seed)
        print(
            f"  {label:17s} success {r['success']:.3f} | collided {r['collision']:.3f} | "
            f"timed out {r['timeout']:.3f} | trials with a collision {r['trials_with_collision']:.3f} | "
            f"longest trial {r['longest_trial']} steps | {time.perf_counter() - start:.1f}s"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
