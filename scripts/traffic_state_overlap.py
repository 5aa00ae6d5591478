"""How much of their sensed world the traffic vehicles share: the bound on what one shared field can save.

Plays --trials trials of each baseline policy (world_server/domains/traffic_policies.py) and collects the
distinct observations (the 25-float NAM state plus road bits, rounded to 4 decimals) each vehicle sees. Prints,
per policy, the distinct states per vehicle, their sum (what individual tables would hold), their union (what
one shared table would hold), the ratio of the two, and how many states each pair of vehicles shares. A field
grows with the states its agents visit, so sum / union bounds the node saving of policy sharing from above
when the values learnt in a shared state agree.

    python scripts/traffic_state_overlap.py --trials 500
"""

from __future__ import annotations

import argparse
import itertools

import numpy as np

from world_server.domains.traffic import TrafficWorld
from world_server.domains.traffic_policies import POLICIES, make_policy


def visited_states(world: TrafficWorld, name: str, trials: int) -> dict[str, set[tuple[float, ...]]]:
    """The distinct observations each vehicle saw over `trials` trials of policy `name` (seeds 0, 1, ...)."""
    seen: dict[str, set[tuple[float, ...]]] = {a: set() for a in world.possible_agents}
    for seed in range(trials):
        policy = make_policy(name, np.random.default_rng(seed))
        obs, _ = world.reset(seed=seed)
        while world.agents:
            for agent in world.agents:
                seen[agent].add(tuple(np.round(obs[agent], 4).tolist()))
            obs, *_ = world.step(policy(world))
    return seen


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--trials", type=int, default=500, help="trials per policy (default 500)")
    p.add_argument("--vehicles", type=int, default=4, help="team size (default 4)")
    args = p.parse_args()
    world = TrafficWorld(vehicles=args.vehicles)
    for name in POLICIES:
        seen = visited_states(world, name, args.trials)
        total, union = sum(len(s) for s in seen.values()), len(set.union(*seen.values()))
        per = ", ".join(f"{a} {len(s)}" for a, s in seen.items())
        pairs = ", ".join(f"{a}&{b} {len(seen[a] & seen[b])}" for a, b in itertools.combinations(seen, 2))
        print(
            f"{name:<9} states per vehicle: {per} | sum {total} | union {union} | sum / union "
            f"{total / union:.2f}\n          shared by each pair: {pairs}"
        )


if __name__ == "__main__":
    main()
