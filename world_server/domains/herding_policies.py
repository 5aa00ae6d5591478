"""Baseline shepherd policies for HerdingWorld: the measurements that show the game is a real game.

`nam_policy` sees only what the NAM state tells one shepherd (bearing to the sheep, whether it is adjacent,
and where its detectable neighbours are); `stay_policy` and `random_policy` are the floor.
"""

from __future__ import annotations

import collections
from collections.abc import Callable

import numpy as np

from world_server.domains.herding import SHEPHERDS, HerdingWorld

Policy = Callable[[np.ndarray, np.ndarray, np.random.Generator], int]

STAY, N, E, S, W = range(5)


def stay_policy(obs: np.ndarray, mask: np.ndarray, rng: np.random.Generator) -> int:
    return STAY


def random_policy(obs: np.ndarray, mask: np.ndarray, rng: np.random.Generator) -> int:
    valid = np.flatnonzero(mask)
    return int(valid[rng.integers(valid.size)])


def nam_policy(obs: np.ndarray, mask: np.ndarray, rng: np.random.Generator) -> int:
    """Take a flank on the sheep's north side (north-west or north-east), then follow it south.

    Uses only the 21-float NAM state. A diagonal shepherd blocks two of the sheep's ways, so two flankers on
    the north-west and north-east leave only the way south open.
    - Sheep north of me, or level with me: go north (sidestep when it is dead ahead).
    - Sheep south-east / south-west of me (I am a flank): close in diagonally, alternating S and E/W moves.
    - Sheep due south of me: step aside to become a flank, away from my detectable neighbours' centre.
    """
    bearing = int(np.argmax(obs[2:10]))   # from me to the sheep: 0 N, 1 NE, ... 7 NW
    adjacent = obs[0] > 0.1
    if bearing == 0:
        wanted = [E, W] if rng.random() < 0.5 else [W, E]
    elif bearing in (1, 7, 2, 6):
        wanted = [N]
    elif bearing in (3, 5):
        side = E if bearing == 3 else W
        wanted = [STAY] if adjacent else ([S, side] if rng.random() < 0.5 else [side, S])
    else:  # due south
        from_centre = int(np.argmax(obs[12:21])) if obs[12:21].any() else 8   # bearing centre -> me
        if from_centre in (1, 2, 3):
            wanted = [E]
        elif from_centre in (5, 6, 7):
            wanted = [W]
        else:
            wanted = [E, W] if rng.random() < 0.5 else [W, E]
    for action in wanted:
        if mask[action]:
            return action
    return STAY


def measure(policy: Policy, trials: int, **options) -> collections.Counter:
    """Outcome counts ("success", "escape", "timeout") of `policy` played by every shepherd.

    Trial t uses world seed 10_000 + t; the policies' coin flips come from one RNG seeded 0.
    """
    world, rng, outcomes = HerdingWorld(**options), np.random.default_rng(0), collections.Counter()
    for trial in range(trials):
        obs, infos = world.reset(seed=10_000 + trial)
        while world.agents:
            obs, _, _, _, infos = world.step({a: policy(obs[a], infos[a]["action_mask"], rng)
                                              for a in world.agents})
        outcomes[infos[SHEPHERDS[0]]["outcome"]] += 1
    return outcomes
