"""What a field that generalised over the team-mates would gain on the encircling sheep, in ego frames.

One Q table shared by the three shepherds (`--option sheep_model=encircle --option frame=ego`), keyed on the
whole 21-float NAM state or on its sheep part only (D_t, 1 - D_t and the bearing B_t: 16 values), learnt with
the herding defaults' TD rule and values (bounded Q-learning, eta 0.2, discount 0.9, reward_scale 0.1, initial
Q 0.2, epsilon 0.5 falling by 0.0005 a trial to 0.005). Keying on the sheep part is the generalisation a field
would make if it could ignore the team part of the state; prints final_success (the last 10% of the trials)
and the table's entries per seed (docs/tuning.md, "Herding with the encircling sheep: ego frames").

    python scripts/herding_ego_table.py --key sheep --seeds 5
"""

from __future__ import annotations

import argparse

import numpy as np

from world_server.domains.herding import HerdingWorld

ETA, DISCOUNT, REWARD_SCALE, INITIAL_Q = 0.2, 0.9, 0.1, 0.2
EPSILON, EPSILON_DECAY, EPSILON_MIN = 0.5, 0.0005, 0.005


def learn(key: str, seed: int, trials: int) -> tuple[float, int]:
    """(final_success, table entries) of one seed; `key` "full" or "sheep"."""
    world, rng = HerdingWorld(sheep_model="encircle", frame="ego"), np.random.default_rng(seed)
    table: dict[tuple[float, ...], np.ndarray] = {}
    width = 10 if key == "sheep" else None

    def values(obs: np.ndarray) -> np.ndarray:
        return table.setdefault(tuple(np.round(obs[:width], 4)), np.full(5, INITIAL_Q))

    epsilon, wins = EPSILON, []
    for trial in range(trials):
        obs, infos = world.reset(seed=seed * 100_000 + trial)
        while world.agents:
            chosen = {}
            for a in world.agents:
                q, valid = values(obs[a]), np.flatnonzero(infos[a]["action_mask"])
                explore = rng.random() < epsilon
                chosen[a] = (q, int(rng.choice(valid)) if explore else int(valid[np.argmax(q[valid])]))
            obs, rewards, _, _, infos = world.step({a: move for a, (_, move) in chosen.items()})
            for a, (q, move) in chosen.items():
                if world.agents:
                    target = REWARD_SCALE * rewards[a] + DISCOUNT * values(obs[a])[infos[a]["action_mask"] == 1].max()
                else:
                    target = rewards[a]
                q[move] = min(max(q[move] + ETA * (target - q[move]) * (1 - q[move]), 0.0), 1.0)
        wins.append(infos["shepherd-0"]["success"])
        epsilon = max(epsilon - EPSILON_DECAY, EPSILON_MIN)
    return float(np.mean(wins[-max(1, trials // 10) :])), 5 * len(table)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--key", choices=("full", "sheep"), default="sheep", help="the state part the table is keyed on")
    p.add_argument("--seeds", type=int, default=5, help="seeds 0 .. SEEDS - 1 (default 5)")
    p.add_argument("--trials", type=int, default=3000, help="trials per seed (default 3000)")
    args = p.parse_args()
    results = [learn(args.key, seed, args.trials) for seed in range(args.seeds)]
    for seed, (success, entries) in enumerate(results):
        print(f"key {args.key} seed {seed}: final_success {success:.3f}, {entries} entries")
    print(f"key {args.key}: mean final_success {np.mean([s for s, _ in results]):.3f}")


if __name__ == "__main__":
    main()
