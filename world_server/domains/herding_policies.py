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
    """Come round to the sheep's north side and push it south; uses only the 21-float NAM state.

    With the default sheep (alerted only by adjacent shepherds, sigma = 2 makes "adjacent" exactly what D_t
    tells) a shepherd next to the sheep knows its cell from the bearing alone.
    - Sheep due south: close in, then wait beside it (it flees south, away from me).
    - Sheep south-east / south-west: close in diagonally (S and E/W moves in random order), then wait.
    - Sheep level with me or north of me (I would push it the wrong way): go north.
    - Sheep due north: sidestep east or west at random.
    """
    bearing = int(np.argmax(obs[2:10]))  # from me to the sheep: 0 N, 1 NE, ... 7 NW
    adjacent = obs[0] > 0.1
    if bearing == 4:
        wanted = [STAY] if adjacent else [S]
    elif bearing in (3, 5):
        side = E if bearing == 3 else W
        wanted = [STAY] if adjacent else ([side, S] if rng.random() < 0.5 else [S, side])
    elif bearing == 0:
        wanted = [E, W] if rng.random() < 0.5 else [W, E]
    else:  # 1 NE, 2 E, 6 W, 7 NW
        wanted = [N]
    for action in wanted:
        if mask[action]:
            return action
    return STAY


def measure(policy: Policy, trials: int, frames: list[str] | None = None, **options) -> collections.Counter[str]:
    """Outcome counts ("success", "escape", "timeout") of `policy` played by every shepherd.

    Trial t uses world seed 10_000 + t; the policies' coin flips come from one RNG seeded 0. With `frames`
    given, the text pictures of the first trial are appended to it.
    """
    world, rng = HerdingWorld(**options), np.random.default_rng(0)
    outcomes: collections.Counter[str] = collections.Counter()
    for trial in range(trials):
        obs, infos = world.reset(seed=10_000 + trial)
        record = frames if trial == 0 and frames is not None else None
        if record is not None:
            record.append(world.text())
        while world.agents:
            obs, _, _, _, infos = world.step({a: policy(obs[a], infos[a]["action_mask"], rng) for a in world.agents})
            if record is not None:
                record.append(world.text())
        outcomes[infos[SHEPHERDS[0]]["outcome"]] += 1
    return outcomes
