"""Baseline shepherd policies for HerdingWorld: the measurements that show the game is a real game.

A `Policy` is one shepherd's move from its own 21-float NAM state and its action mask; a `TeamPolicy` chooses
every shepherd's move from the world. `stay_policy` and `random_policy` are the floor. `nam_policy` is
written for the fleeing sheep (`sheep_model="flee"`); `team_policy` for the encircling sheep
(`sheep_model="encircle"`): each shepherd takes its own side (west, north, east: its index modulo 3) of its
target sheep (the nearest one on the field), seeing only its NAM state; `ego_policy` is one policy that every
shepherd plays in its own ego frame (`frame="ego"`): the north side of the sheep there is the side of its
home border. `lone_herder` is one shepherd with full
information trying to win alone while the others stay. docs/worlds.md gives the measured figures (`falconet
baselines herding`).
"""

from __future__ import annotations

import collections
from collections.abc import Callable

import numpy as np

from world_server.domains.herding import MOVES, SHEPHERD_IDS, WAYS, HerdingWorld, blocked_sides
from world_server.grid import DIRECTIONS

Policy = Callable[[np.ndarray, np.ndarray, np.random.Generator], int]
TeamPolicy = Callable[[HerdingWorld, dict[str, np.ndarray], dict[str, dict], np.random.Generator], dict[str, int]]

STAY, N, E, S, W = range(5)
# the offset (dx, dy) of each 8-way bearing index 0 N, 1 NE, ... 7 NW
SIDES = ((-1, 0), (0, -1), (1, 0))  # shepherd i's side of the sheep in team_policy: west, north, east


def stay_policy(obs: np.ndarray, mask: np.ndarray, rng: np.random.Generator) -> int:
    return STAY


def random_policy(obs: np.ndarray, mask: np.ndarray, rng: np.random.Generator) -> int:
    valid = np.flatnonzero(mask)
    return int(valid[rng.integers(valid.size)])


def _first_valid(wanted: list[int], mask: np.ndarray) -> int:
    return next((a for a in wanted if mask[a]), STAY)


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
    return _first_valid(wanted, mask)


def side_policy(side: tuple[int, int]) -> Policy:
    """A shepherd that takes `side` of the sheep ((-1, 0) west, (0, -1) north, (1, 0) east), stays there while
    the sheep stays, and follows it: the part of team_policy one shepherd plays.

    From the NAM state it knows the sheep's bearing, and the sheep's exact cell when adjacent (sigma = 2). Far
    away it walks round to its side by the bearing and closes in along it. Adjacent it steps into its side from
    the diagonal cell next to it (this is also how it follows a sheep that has just moved away), goes round
    the sheep otherwise, and never waits on the sheep's south side (the way to the corral).
    """
    if side == (0, -1):
        return lambda obs, mask, rng: _first_valid([_north_move(*_offset(obs), rng)], mask)
    mirror = side == (1, 0)  # the east side is the west side mirrored

    def play(obs: np.ndarray, mask: np.ndarray, rng: np.random.Generator) -> int:
        (x, y), adjacent = _offset(obs)
        move = _west_move((-x if mirror else x, y), adjacent)
        return _first_valid([{E: W, W: E}.get(move, move) if mirror else move], mask)

    return play


def _offset(obs: np.ndarray) -> tuple[tuple[int, int], bool]:
    """My position relative to the sheep: its exact offset when adjacent, else only its signs; and adjacency."""
    dx, dy = DIRECTIONS[int(np.argmax(obs[2:10]))]
    return (-dx, -dy), bool(obs[0] > 0.1)


def _north_move(p: tuple[int, int], adjacent: bool, rng: np.random.Generator) -> int:
    x, y = p
    if (x, y) == (0, -1):
        return STAY if adjacent else S
    if x == 0:  # due south: step aside
        return W if rng.random() < 0.5 else E
    if y < 0:  # north-west or north-east: into the column
        return E if x < 0 else W
    return N  # level with the sheep or below it: up


def _west_move(p: tuple[int, int], adjacent: bool) -> int:
    x, y = p
    if x < 0:
        if y == 0:
            return STAY if adjacent else E
        return S if y < 0 else N  # into the row
    if x == 0:  # due north or due south: to the west
        return W
    if y == 0:  # on the east side: round by the north
        return N
    return (N if y < 0 else S) if adjacent else W  # east of the sheep: round it at a distance


ego_policy = side_policy((0, -1))
"""The one shared policy of a team in ego frames (HerdingWorld frame="ego", each shepherd's home border ego
north): take the sheep's ego-north side and follow it (side_policy of the north side). Played by every
shepherd it is the team policy without an index."""


def team_policy(world: HerdingWorld, obs: dict, infos: dict, rng: np.random.Generator) -> dict[str, int]:
    """Shepherd i takes side SIDES[i % 3] of its target sheep (side_policy), each from its own NAM state."""
    return {a: _SIDE_POLICIES[i % 3](obs[a], infos[a]["action_mask"], rng) for i, a in enumerate(world.agents)}


_SIDE_POLICIES = tuple(side_policy(s) for s in SIDES)


def each(policy: Policy) -> TeamPolicy:
    """Every shepherd plays `policy` on its own observation."""
    return lambda world, obs, infos, rng: {a: policy(obs[a], infos[a]["action_mask"], rng) for a in world.agents}


def alone(index: int, policy: Policy) -> TeamPolicy:
    """Shepherd `index` plays `policy`; the others stay."""
    agent = SHEPHERD_IDS[index]
    return lambda world, obs, infos, rng: {
        a: policy(obs[a], infos[a]["action_mask"], rng) if a == agent else STAY for a in world.agents
    }


def lone_herder(index: int) -> TeamPolicy:
    """Shepherd `index` herds its target sheep (the nearest one on the field) alone with full information; the
    others stay.

    It knows the sheep's rule for the encircling sheep: alone it can close one side, and the sheep then runs
    for its nearest other open border. Each step it picks the side whose closing sends the sheep to the best
    cell (the corral best, any other border worst, else farther south and nearer the corral's centre), walks
    there without stepping next to the sheep on another side, and waits there while that side is the best.
    """
    agent = SHEPHERD_IDS[index]

    def play(world: HerdingWorld, obs: dict, infos: dict, rng: np.random.Generator) -> dict[str, int]:
        actions = {a: STAY for a in world.agents}
        sheep = world.targets()[index]
        sx, sy = sheep
        me = world.shepherds[index]
        others = [c for i, c in enumerate(world.shepherds) if i != index]
        flock = [c for c in world.on_field() if c != sheep]
        slots = [(sx + dx, sy + dy) for dx, dy in WAYS]  # the cells N, E, S, W of the sheep
        free = [c for c in slots if _on_field(world, c) and c not in others and c not in flock]
        if not free:
            return actions
        goal = max(free, key=lambda slot: _herding_value(world, _flight(world, sheep, slot, others, flock)))
        moves = [m for m in range(len(MOVES)) if infos[agent]["action_mask"][m]]
        actions[agent] = min(moves, key=lambda m: _walk_cost(me, m, goal, slots))
        return actions

    return play


def _on_field(world: HerdingWorld, cell: tuple[int, int]) -> bool:
    return 0 <= cell[0] < world.size and 0 <= cell[1] < world.size


def _flight(
    world: HerdingWorld,
    sheep: tuple[int, int],
    blocker: tuple[int, int],
    others: list[tuple[int, int]],
    flock: list[tuple[int, int]],
) -> tuple[int, int]:
    """Where the encircling sheep at `sheep` goes when one shepherd stands at `blocker` beside it (the other
    shepherds and the other sheep of `flock` where they are): towards its nearest open border (ties broken by a
    fixed order of the ways)."""
    sx, sy = sheep
    n, r = world.size - 1, world.alert_radius
    shepherds = (blocker, *others)
    near = [(x - sx, y - sy) for x, y in shepherds if max(abs(x - sx), abs(y - sy)) <= r]
    blocked = blocked_sides(near, "encircle")
    open_ways = [
        (dist, step)
        for step, dist, closed in zip(WAYS, (sy, n - sx, n - sy, sx), blocked)
        if not closed and (sx + step[0], sy + step[1]) not in shepherds and (sx + step[0], sy + step[1]) not in flock
    ]
    if not open_ways:
        return sheep
    step = min(open_ways)[1]
    return sx + step[0], sy + step[1]


def _herding_value(world: HerdingWorld, cell: tuple[int, int]) -> float:
    x, y = cell
    n = world.size - 1
    if y == n and world.corral[0] <= x <= world.corral[1]:
        return float("inf")
    if x in (0, n) or y in (0, n):
        return float("-inf")
    return y - abs(x - (world.corral[0] + world.corral[1]) / 2)


def _walk_cost(me: tuple[int, int], move: int, goal: tuple[int, int], slots: list[tuple[int, int]]) -> tuple[int, int]:
    """Distance to the goal after `move`, with cells beside the sheep other than the goal costing a detour."""
    x, y = me[0] + MOVES[move][0], me[1] + MOVES[move][1]
    alerting = (x, y) != goal and (x, y) in slots
    return (int(alerting), abs(goal[0] - x) + abs(goal[1] - y))


def measure(
    team: TeamPolicy, trials: int, first_seed: int = 10_000, frames: list[str] | None = None, **options
) -> collections.Counter[str]:
    """Outcome counts ("success", "escape", "timeout") of `trials` trials of `team`, and under "corralled" the
    number of sheep corralled in all of them.

    Trial t uses world seed first_seed + t; the policies' coin flips come from one RNG seeded 0. With `frames`
    given, the text pictures of the first trial are appended to it.
    """
    world, rng = HerdingWorld(**options), np.random.default_rng(0)
    outcomes: collections.Counter[str] = collections.Counter()
    for trial in range(trials):
        obs, infos = world.reset(seed=first_seed + trial)
        record = frames if trial == 0 and frames is not None else None
        if record is not None:
            record.append(world.text())
        while world.agents:
            obs, _, _, _, infos = world.step(team(world, obs, infos, rng))
            if record is not None:
                record.append(world.text())
        info = infos[world.possible_agents[0]]
        outcomes[info["outcome"]] += 1
        outcomes["corralled"] += round(info["score"] * world.n_sheep)
    return outcomes
