"""HerdingWorld: shepherds push sheep into a corral (paper §4.2; docs/worlds.md).

Field: `size` x `size` cells (default 16), (x, y) with x to the east and y to the south. The first sheep starts
at the centre cell (size//2 - 1, size//2 - 1), any others at distinct seeded random cells of the central square
[size//4, size - size//4); shepherd i starts on the west, north or east border (i modulo 3), the shepherds of
one border each at a seeded random cell of its own equal stretch of that border (corners excluded). The corral
is the run of south-border cells with x in [corral[0], corral[1]] (default: the middle half of the border).

Each step every shepherd stays or moves one square (actions 0 stay, 1 N, 2 E, 3 S, 4 W). A move off the field
or into a sheep's or another shepherd's cell is invalid (masked). Shepherds move in agent order; a valid
move into a cell that an earlier shepherd has just entered is cancelled (the shepherd stays).

Sheep model, applied to each sheep on the field in turn on every second step (steps 2, 4, ...):
- The sheep is *alerted* when some shepherd is within `alert_radius` (Chebyshev; default 1, i.e. adjacent,
  which is also exactly what a NAM shepherd with sigma = 2 can tell). An unalerted sheep grazes (stays): it
  only runs for a border when it is being herded.
- An alerted sheep looks at its four ways (N, E, S, W). A way is *blocked* when an alerting shepherd stands on
  that side of the sheep (north: dy < 0; east: dx > 0; south: dy > 0; west: dx < 0; a diagonal shepherd
  blocks two ways) or when the next cell that way is occupied (a shepherd or another sheep). Otherwise the
  path is *open*.
- sheep_model="flee" (default): of the open ways, the sheep keeps those that take it farthest (Euclidean)
  from the centre of the alerting shepherds, then takes the one towards the nearest border (remaining ties
  broken by the world's seeded RNG). sheep_model="nearest": it takes the open way towards the nearest border.
  With no open way it stays.
- sheep_model="encircle": a shepherd within the alert radius is on the one side of the sheep that the larger
  component of its offset points to (north: -dy > |dx|, ...); a shepherd exactly on a diagonal is on no side
  and neither alerts nor blocks. The alerted sheep takes the open way towards its nearest border (ties by the
  RNG). One shepherd closes one side, and from the start cell the south border is never the nearest of the
  other three, so a lone shepherd cannot herd; three on the west, north and east sides leave only the south.
This keeps the paper's rules: shepherds stay or move one square; the sheep moves one square every two steps,
towards a border, when a path is open. Encircling from three sides leaves one open path and the sheep takes
it, which is what "encircle and force" asks of the team.

A sheep that reaches a border cell leaves the field: corralled when the cell is in the corral, escaped
otherwise; it is no obstacle from then on. The trial ends when no sheep is left on the field, or after
`max_steps` steps (a truncation; by default in proportion to the size, 60 on 16). It succeeds (info
"success") when every sheep is corralled; info "score" is the fraction that is (the trial's success as the
runner counts it). Rewards: each step the
hybrid reward (world_server/sensing.py) towards the shepherd's target T, its nearest sheep still on the field
(Chebyshev; ties: the lower sheep index); at the end the fraction corralled, to every shepherd (1 or 0 with
one sheep).

Frames (`frame`): "world" (default): every agent senses and acts in the field's compass frame above. "ego": each
shepherd senses and acts in its own frame, turned so that its home border (the one it starts on: west, north
or east for i modulo 3) is ego north, "behind" it, and the corral side is ego west for the west and east
shepherds (the east one's frame is mirrored) and ego south for the north one. The bearings of its state, its
action mask and its 5 actions (stay and the ego N, E, S, W) are in that frame; the world maps them back
(EGO_FRAMES). Distances and rewards do not change. With it "stand between the sheep and your home border and
follow it" is one policy for every shepherd, which one shared field can learn.

Teams (`team`): "nam" (one agent per shepherd, NAM state, sigma and epsilon as given), "cat" (one agent per
shepherd, CAT state), "joint" (one agent "team" choosing every shepherd's move as one of 5**shepherds actions,
up to JOINT_MAX_SHEPHERDS shepherds, joint state, reward = the mean of the shepherds' rewards). Observation
layouts: world_server/sensing.py; `side_state` (NAM and CAT, off by default) appends each shepherd's side of
its target sheep and the sides its team-mates close (side_features).
"""

from __future__ import annotations

from functools import cache, lru_cache, reduce
from typing import Any

import numpy as np
from gymnasium import spaces

from world_server.domains.base import ParallelWorld
from world_server.grid import DIRECTIONS, SAME_PLACE
from world_server.sensing import (
    JOINT_MEMBER_DIM,
    NAM_DIM,
    hybrid_rewards_each,
    joint_action_members,
    joint_states,
    nearest_cells,
    team_states,
)

MOVES: tuple[tuple[int, int], ...] = ((0, 0), (0, -1), (1, 0), (0, 1), (-1, 0))  # stay, N, E, S, W
MAX_SHEPHERDS, MAX_SHEEP, MIN_SIZE, MAX_SIZE = 32, 8, 8, 64
JOINT_MAX_SHEPHERDS = 4  # the joint agent has 5**shepherds actions
SHEPHERD_IDS = tuple(f"shepherd-{i}" for i in range(MAX_SHEPHERDS))
"""The agent ids in order; a world of N shepherds has the first N. Shepherd i starts on the west, north or
east border for i modulo 3 = 0, 1, 2."""
SHEPHERDS = SHEPHERD_IDS[:3]  # the default team: west, north, east
SHEPHERD_MARKS = "0123456789ABCDEFGHIJKLMNOPQRSTUV"  # shepherd i's character in text()
TEAMS = ("nam", "cat", "joint")
SHEEP_MODELS = ("nearest", "flee", "encircle")
FRAMES = ("world", "ego")
EGO_FRAMES: tuple[tuple[tuple[int, int], tuple[int, int]], ...] = (
    ((0, -1), (1, 0)),
    ((1, 0), (0, 1)),
    ((0, -1), (-1, 0)),
)
"""The ego frame of a shepherd whose home border is west, north or east (index i % 3): the matrix ((a, b), (c, d))
taking a world offset (dx, dy) to the ego offset (a dx + b dy, c dx + d dy). West: a quarter turn (west to ego
north, south to ego west); north: the world frame; east: a reflection (east to ego north, south to ego west)."""
JOINT_AGENT = "team"
WAYS: tuple[tuple[int, int], ...] = MOVES[1:]  # the sheep's ways N, E, S, W
OFF_FIELD = (-1, -1)  # the cell a move off the field targets: always occupied, so the move is masked


def default_corral(size: int) -> tuple[int, int]:
    """The corral of a size x size field: the middle half of the south border ((4, 11) on 16)."""
    return size // 4, size - 1 - size // 4


def default_max_steps(size: int) -> int:
    """The step limit of a size x size field: 60 on 16, in proportion to the side (the sheep walks the
    distance to the corral at half speed)."""
    return 60 * size // 16


class HerdingWorld(ParallelWorld):
    """The herding game with the PettingZoo Parallel API (rules in the module docstring).

    Args:
        team: "nam", "cat" or "joint" (the sensing mechanism and agent layout).
        shepherds: team size, 3..32 (joint: up to 4); ids "shepherd-0", "shepherd-1", ...
        sheep: sheep to corral, 1..8.
        size: side of the field in cells, 8..64, and at least 2 + ceil(shepherds / 3) (each border holds its
            shepherds on distinct cells).
        corral: inclusive x range of the corral on the south border; None: default_corral(size).
        max_steps: step limit of a trial, >= 1; None: default_max_steps(size) (60 on 16).
        alert_radius: Chebyshev distance within which a shepherd alerts a sheep and blocks a side, >= 1.
        sheep_model: "flee" (run away first), "nearest" (run for the nearest open border) or "encircle" (the
            same, a shepherd closing only the one side it stands on); module docstring.
        sigma, epsilon: NAM critical-point distance and dummy value.
        side_state: NAM and CAT: append the shepherd's side of its target sheep and the sides its team-mates
            close to its state (side_features; off by default).
        frame: "world" (default) or "ego": each shepherd's state, mask and actions in its own frame (module
            docstring; EGO_FRAMES).
        team_weight: NAM and CAT: the factor in [0, 1] of the team part of the state (sensing.TEAM_PART; default
            1, the state unchanged; 0 drops the team-mates), so that a field's state match weighs them less.
        hybrid: weight of the hybrid reward in a shepherd's per-step reward, >= 0 (default 1).
        progress: weight w of the flock's progress in the per-step reward, >= 0 (default 0): the potential-based
            term Phi(s') - Phi(s) on every step but the last, with Phi = -w times the mean Chebyshev distance of
            the sheep to the corral over size - 1 (sheep_potential), the same for every shepherd.
        hybrid_potential: weight u of the hybrid reward's potential-based form, >= 0 (default 0): the term
            u (h_i(s') - h_i(s)) on every step but the last, h_i the shepherd's hybrid reward in a state. It pays
            an approach on the step it happens and keeping a position nothing, so holding the sheep in play earns
            what the timeout pays (0). With hybrid=0 the per-step reward is this term (and the progress term).
        render_mode: None or "ansi".
    """

    metadata = {"name": "herding_v0", "render_modes": ["ansi"], "is_parallelizable": True}
    default_action = 0  # stay
    teams = TEAMS  # the world takes a `team` option (RunConfig passes --team through)

    def __init__(
        self,
        team: str = "nam",
        shepherds: int = 3,
        sheep: int = 1,
        size: int = 16,
        corral: tuple[int, int] | None = None,
        max_steps: int | None = None,
        alert_radius: int = 1,
        sheep_model: str = "flee",
        sigma: float = 2.0,
        epsilon: float = 0.001,
        side_state: bool = False,
        frame: str = "world",
        team_weight: float = 1.0,
        hybrid: float = 1.0,
        progress: float = 0.0,
        hybrid_potential: float = 0.0,
        render_mode: str | None = None,
    ) -> None:
        if team not in TEAMS:
            raise ValueError(f"team must be one of {TEAMS}, got {team!r}")
        if not 3 <= shepherds <= MAX_SHEPHERDS:
            raise ValueError(f"shepherds must be in 3..{MAX_SHEPHERDS}, got {shepherds}")
        if team == "joint" and shepherds > JOINT_MAX_SHEPHERDS:
            raise ValueError(
                f"team=joint takes shepherds <= {JOINT_MAX_SHEPHERDS} (5**shepherds joint actions), got {shepherds}"
            )
        if not 1 <= sheep <= MAX_SHEEP:
            raise ValueError(f"sheep must be in 1..{MAX_SHEEP}, got {sheep}")
        if not MIN_SIZE <= size <= MAX_SIZE:
            raise ValueError(f"size must be in {MIN_SIZE}..{MAX_SIZE}, got {size}")
        if size - 2 < -(-shepherds // 3):
            raise ValueError(f"size must be >= {2 - (-shepherds // 3)} for {shepherds} shepherds, got {size}")
        bounds = default_corral(size) if corral is None else tuple(int(c) for c in corral)
        if len(bounds) != 2 or not 1 <= bounds[0] <= bounds[1] <= size - 2:
            raise ValueError(f"corral must be an x range [a, b] with 1 <= a <= b <= {size - 2}, got {bounds}")
        max_steps = default_max_steps(size) if max_steps is None else max_steps
        if max_steps < 1:
            raise ValueError(f"max_steps must be >= 1, got {max_steps}")
        if alert_radius < 1:
            raise ValueError(f"alert_radius must be >= 1, got {alert_radius}")
        if not sigma > 0 or not 0 < epsilon < 1:
            raise ValueError(f"sigma must be > 0 and epsilon in (0, 1), got {sigma}, {epsilon}")
        if sheep_model not in SHEEP_MODELS:
            raise ValueError(f"sheep_model must be one of {SHEEP_MODELS}, got {sheep_model!r}")
        if not (hybrid >= 0 and progress >= 0 and hybrid_potential >= 0):
            raise ValueError(
                f"hybrid, progress and hybrid_potential must be >= 0, got {hybrid}, {progress}, {hybrid_potential}"
            )
        if frame not in FRAMES:
            raise ValueError(f"frame must be one of {FRAMES}, got {frame!r}")
        if not 0.0 <= team_weight <= 1.0 or (team == "joint" and team_weight != 1.0):
            raise ValueError(f"team_weight must be in [0, 1] and 1 for team=joint (no team part), got {team_weight}")
        self.team, self.size, self.corral, self.max_steps = team, size, (bounds[0], bounds[1]), max_steps
        self.n_shepherds, self.n_sheep, self.sheep_model = shepherds, sheep, sheep_model
        self.alert_radius, self.sigma, self.epsilon = alert_radius, sigma, epsilon
        self.shepherd_ids = list(SHEPHERD_IDS[:shepherds])
        self.possible_agents = [JOINT_AGENT] if team == "joint" else list(self.shepherd_ids)
        self.side_state = bool(side_state) and team != "joint"
        dim = JOINT_MEMBER_DIM * shepherds if team == "joint" else NAM_DIM + SIDE_DIM * self.side_state
        n_actions = len(MOVES) ** shepherds if team == "joint" else len(MOVES)
        super().__init__(spaces.Box(0.0, 1.0, (dim,), np.float64), spaces.Discrete(n_actions), render_mode)
        self.flock: list[tuple[int, int]] = [(0, 0)] * sheep
        """Each sheep's cell (for a sheep that has left the field, the border cell where it left)."""
        self.fate: list[str | None] = [None] * sheep
        """Each sheep's state: None on the field, "corral" or "escape" once it has left it."""
        self.shepherds: list[tuple[int, int]] = []
        self.steps = 0
        self._border_stretches = _border_stretches(shepherds, size)
        self.frame, self.hybrid, self.progress = frame, float(hybrid), float(progress)
        self.hybrid_potential = float(hybrid_potential)
        self.team_weight = float(team_weight)
        homes = tuple(i % 3 for i in range(shepherds)) if frame == "ego" else (WORLD_FRAME,) * shepherds
        self._world_moves = tuple(_ego_moves(h) for h in homes)
        """Per shepherd, the world move of each of its 5 actions."""
        self._ego_codes = tuple(_ego_codes(h) for h in homes)
        """Per shepherd, its mask code in its frame of each world mask code (used in ego frames only)."""
        self._columns = _ego_columns(homes, team, dim) if frame == "ego" else None
        """The observations in each agent's frame: the world observations (agents x dim, row-major) taken at
        these flat positions (one row per agent)."""

    @property
    def sheep(self) -> tuple[int, int]:
        """The first sheep's cell: the sheep of the one-sheep game."""
        return self.flock[0]

    @sheep.setter
    def sheep(self, cell: tuple[int, int]) -> None:
        self.flock[0] = cell

    # ------------------------------------------------------------------ episode

    def reset(
        self, seed: int | None = None, options: dict | None = None
    ) -> tuple[dict[str, np.ndarray], dict[str, dict]]:
        self._seed(seed)
        n = self.size
        lows, highs, borders = self._border_stretches
        spots = self._rng.integers(lows, highs)
        self.shepherds = [
            (0, int(v)) if b == 0 else (int(v), 0) if b == 1 else (n - 1, int(v)) for v, b in zip(spots, borders)
        ]
        centre = (n // 2 - 1, n // 2 - 1)
        self.flock = [centre]
        while len(self.flock) < self.n_sheep:
            x, y = (int(v) for v in self._rng.integers(n // 4, n - n // 4, size=2))
            if (x, y) not in self.flock:
                self.flock.append((x, y))
        self.fate = [None] * self.n_sheep
        self.steps = 0
        self.agents = list(self.possible_agents)
        return self.observations(), self._infos()

    def step(self, actions: dict[str, int]) -> tuple[dict, dict, dict, dict, dict]:
        if not self.agents:
            raise RuntimeError("step() called on a finished trial; call reset()")
        shepherds, n = self.shepherds, self.size
        potential = self.sheep_potential() if self.progress else 0.0
        u = self.hybrid_potential
        before = hybrid_rewards_each(shepherds, self.targets()) if u else [0.0] * len(shepherds)  # h(s)
        occupied = {*shepherds, *self.on_field()}
        for i, action in enumerate(self._member_actions(actions)):
            dx, dy = MOVES[self._world_moves[i][action]]
            x, y = shepherds[i][0] + dx, shepherds[i][1] + dy
            if 0 <= x < n and 0 <= y < n and (x, y) not in occupied:
                occupied.discard(shepherds[i])
                occupied.add((x, y))
                shepherds[i] = (x, y)
        self.steps += 1
        if self.steps % 2 == 0:
            for k in range(self.n_sheep):
                if self.fate[k] is None:
                    self._move_sheep(k)
        flock = self.on_field()
        corralled = self.fate.count("corral") / self.n_sheep
        terminated = not flock
        truncated = not terminated and self.steps >= self.max_steps
        targets = self.targets(flock)
        if terminated or truncated:
            rewards = [corralled] * len(shepherds)
        else:
            rewards = hybrid_rewards_each(shepherds, targets)
            if self.hybrid != 1.0 or self.progress or u:
                shaping = self.sheep_potential() - potential if self.progress else 0.0
                rewards = [self.hybrid * r + shaping + u * (r - b) for r, b in zip(rewards, before)]
        obs, infos = self._observations(targets), self._infos(flock)
        agents = self.agents
        if terminated or truncated:
            success = corralled == 1.0
            outcome = "success" if success else ("escape" if terminated else "timeout")
            for info in infos.values():
                info.update(success=success, outcome=outcome, score=corralled)
            self.agents = []
        if self.team == "joint":
            rewards = [sum(rewards) / len(rewards)]
        return (
            obs,
            dict(zip(agents, rewards)),
            dict.fromkeys(agents, terminated),
            dict.fromkeys(agents, truncated),
            infos,
        )

    # ------------------------------------------------------------------ rules

    def on_field(self) -> list[tuple[int, int]]:
        """The cells of the sheep still on the field."""
        return [c for c, f in zip(self.flock, self.fate) if f is None]

    def targets(self, flock: list[tuple[int, int]] | None = None) -> tuple[tuple[int, int], ...]:
        """Each shepherd's target T: its nearest sheep still on the field (Chebyshev; ties: the lower index);
        the first sheep's cell when none is left. `flock`: on_field(), when the caller has it."""
        if flock is None:
            flock = self.on_field()
        if len(flock) <= 1:
            return (flock[0] if flock else self.flock[0],) * len(self.shepherds)
        return tuple(flock[j] for j in nearest_cells(tuple(self.shepherds), tuple(flock)))

    def sheep_potential(self) -> float:
        """Phi of the progress reward: -progress times the mean over the sheep of the Chebyshev distance from its
        cell (where it left, for one that has left the field) to the nearest corral cell, over size - 1."""
        n, (a, b) = self.size - 1, self.corral
        far = sum(max(n - y, max(a - x, x - b, 0)) for x, y in self.flock)
        return -self.progress * far / (len(self.flock) * n)

    def _move_sheep(self, k: int) -> None:
        """Sheep k takes its step (sheep_move) and leaves the field if it lands on a border cell."""
        self.flock[k] = x, y = self.sheep_move(k)
        n = self.size - 1
        if y == n and self.corral[0] <= x <= self.corral[1]:
            self.fate[k] = "corral"
        elif x in (0, n) or y in (0, n):
            self.fate[k] = "escape"

    def sheep_move(self, k: int = 0) -> tuple[int, int]:
        """Sheep k's next cell under the sheep model (module docstring); its cell if it stays."""
        sx, sy = self.flock[k]
        r = self.alert_radius
        near = [(x - sx, y - sy) for x, y in self.shepherds if max(abs(x - sx), abs(y - sy)) <= r]
        if self.sheep_model == "encircle":
            near = [(dx, dy) for dx, dy in near if abs(dx) != abs(dy)]  # a diagonal shepherd is on no side
        if not near:
            return sx, sy
        n = self.size - 1
        blockers = set(self.shepherds)
        if self.n_sheep > 1:
            blockers.update(c for j, c in enumerate(self.flock) if j != k and self.fate[j] is None)
        # (step, distance to that border, blocked by a shepherd on that side) for N, E, S, W
        ways = zip(WAYS, (sy, n - sx, n - sy, sx), blocked_sides(near, self.sheep_model))
        open_ways = [
            (dist, step) for step, dist, blocked in ways if not blocked and (sx + step[0], sy + step[1]) not in blockers
        ]
        if not open_ways:
            return sx, sy
        if self.sheep_model == "flee":
            # away from the alerting shepherds first (squared distance of the new cell from their centre)
            cx, cy = sum(dx for dx, _ in near) / len(near), sum(dy for _, dy in near) / len(near)
            key = {step: -((step[0] - cx) ** 2 + (step[1] - cy) ** 2) for _, step in open_ways}
            best = min(key.values())
            open_ways = [(d, step) for d, step in open_ways if key[step] == best]
        nearest = min(d for d, _ in open_ways)
        choices = [step for d, step in open_ways if d == nearest]
        dx, dy = choices[0] if len(choices) == 1 else choices[int(self._rng.integers(len(choices)))]
        return sx + dx, sy + dy

    def action_masks(self) -> list[np.ndarray]:
        """Per shepherd, the valid moves (read-only int8, 5): on the field and not into a sheep or another
        shepherd."""
        return [_MASKS[code] for code in self._mask_codes()]

    def _mask_codes(self, flock: list[tuple[int, int]] | None = None) -> list[int]:
        """Per shepherd, its valid moves 1..4 (N, E, S, W) as the bits 0..3 of an int; stay is always valid.
        `flock`: on_field(), when the caller has it."""
        if flock is None:
            flock = self.on_field()
        occupied = {OFF_FIELD, *flock, *self.shepherds}  # a move never targets the mover's own cell
        neighbours = _neighbours(self.size)
        codes = []
        for pos in self.shepherds:
            north, east, south, west = neighbours[pos]
            codes.append(
                (north not in occupied)
                | (east not in occupied) << 1
                | (south not in occupied) << 2
                | (west not in occupied) << 3
            )
        return codes

    def _member_actions(self, actions: dict[str, int]) -> tuple[int, ...]:
        if self.team == "joint":
            return joint_action_members(int(actions[JOINT_AGENT]), self.n_shepherds, len(MOVES))
        moves = tuple(int(actions[a]) for a in self.shepherd_ids)
        for agent, move in zip(self.shepherd_ids, moves):
            if not 0 <= move < len(MOVES):
                raise ValueError(f"{agent}: action {move} out of range [0, {len(MOVES)})")
        return moves

    # ------------------------------------------------------------------ sensing

    def observations(self) -> dict[str, np.ndarray]:
        return self._observations(self.targets())

    def _observations(self, targets: tuple[tuple[int, int], ...]) -> dict[str, np.ndarray]:
        """Every agent's observation, each shepherd's towards its target in `targets`."""
        team = tuple(self.shepherds)
        if self.team == "joint":
            states = joint_states(team, targets)[None]
        else:  # one kernel call for every state; each agent gets its row
            states = team_states(
                team, targets, self.sigma, self.epsilon, cat=self.team == "cat", team_weight=self.team_weight
            )
            if self.side_state:
                sides = [side_features(i, list(team), targets[i], self.alert_radius) for i in range(len(team))]
                states = np.concatenate((states, np.array(sides)), axis=1)
        if self._columns is not None:
            states = states.take(self._columns)  # one gather (np.take_along_axis costs ~8 us a call here)
        return dict(zip(self.possible_agents, states))

    def _infos(self, flock: list[tuple[int, int]] | None = None) -> dict[str, dict[str, Any]]:
        codes = self._mask_codes(flock)
        if self._columns is not None:  # ego frames
            codes = [ego[code] for ego, code in zip(self._ego_codes, codes)]
        if self.team == "joint":
            return {JOINT_AGENT: {"action_mask": _joint_mask_array(tuple(codes))}}
        return {a: {"action_mask": _MASKS[code]} for a, code in zip(self.shepherd_ids, codes)}

    # ------------------------------------------------------------------ rendering

    def text(self) -> str:
        """Text picture: '.' grass, '=' corral, 'o' a sheep (one that has left the field where it left),
        shepherd i as SHEPHERD_MARKS[i] ('0' '1' '2' ...)."""
        rows = [["." for _ in range(self.size)] for _ in range(self.size)]
        for x in range(self.corral[0], self.corral[1] + 1):
            rows[self.size - 1][x] = "="
        for (x, y), fate in zip(self.flock, self.fate):
            if fate is not None:  # where it left the field, under any shepherd that has come there since
                rows[y][x] = "o"
        for i, (x, y) in enumerate(self.shepherds):
            rows[y][x] = SHEPHERD_MARKS[i]
        for x, y in self.on_field():
            rows[y][x] = "o"
        return "\n".join("".join(r) for r in rows) + f"\nstep {self.steps}/{self.max_steps}"


def blocked_sides(offsets: list[tuple[int, int]], sheep_model: str) -> tuple[bool, bool, bool, bool]:
    """Whether a shepherd at one of `offsets` (from the sheep, within the alert radius) is on the sheep's
    N, E, S, W side (the order of WAYS; y grows to the south). "encircle": on the one side its larger offset
    component points to (a diagonal one on none); the other models: on every side its offset points to (a
    diagonal one on two)."""
    north = east = south = west = False
    if sheep_model == "encircle":
        for dx, dy in offsets:
            north, east = north or -dy > abs(dx), east or dx > abs(dy)
            south, west = south or dy > abs(dx), west or -dx > abs(dy)
    else:
        for dx, dy in offsets:
            north, east, south, west = north or dy < 0, east or dx > 0, south or dy > 0, west or dx < 0
    return north, east, south, west


# ------------------------------------------------------------------ side state (option side_state)

SIDE_DIM = 8


def side_features(i: int, shepherds: list[tuple[int, int]], sheep: tuple[int, int], alert_radius: int) -> np.ndarray:
    """Shepherd i's side of a sheep (its target) and the sides its team-mates close there, SIDE_DIM floats
    (docs/worlds.md).

    [0:4]  one-hot over N, E, S, W: the side of the sheep shepherd i stands on, by its larger offset
           component at any distance (all zeros exactly on a diagonal);
    [4:8]  per side N, E, S, W: 1 when another shepherd within the alert radius closes it (blocked_sides,
           "encircle").
    """
    return _side_features(tuple(shepherds[i]), tuple(c for j, c in enumerate(shepherds) if j != i), sheep, alert_radius)


@lru_cache(maxsize=65536)
def _side_features(
    me: tuple[int, int], others: tuple[tuple[int, int], ...], sheep: tuple[int, int], alert_radius: int
) -> np.ndarray:
    sx, sy = sheep
    near = [(x - sx, y - sy) for x, y in others if max(abs(x - sx), abs(y - sy)) <= alert_radius]
    out = np.array(blocked_sides([(me[0] - sx, me[1] - sy)], "encircle") + blocked_sides(near, "encircle"), float)
    out.flags.writeable = False
    return out


# ------------------------------------------------------------------ frames (option frame)

WORLD_FRAME = 1  # the north shepherd's ego frame is the world frame


def to_ego(home: int, offset: tuple[int, int]) -> tuple[int, int]:
    """A world offset (dx, dy) in the ego frame of a shepherd with home border `home` (0 W, 1 N, 2 E)."""
    (a, b), (c, d) = EGO_FRAMES[home]
    return a * offset[0] + b * offset[1], c * offset[0] + d * offset[1]


@cache
def _ego_moves(home: int) -> tuple[int, ...]:
    """The world move (index into MOVES) of each ego action 0..4 of a shepherd with home border `home`."""
    return tuple(next(m for m in range(len(MOVES)) if to_ego(home, MOVES[m]) == step) for step in MOVES)


@cache
def _ego_codes(home: int) -> tuple[int, ...]:
    """Per world mask code (bits 0..3: moves N, E, S, W valid), the same mask in the ego frame of `home`."""
    moves = _ego_moves(home)
    return tuple(sum(((code >> (moves[k + 1] - 1)) & 1) << k for k in range(4)) for code in range(16))


def _bearing_columns(home: int, at: int, nine: bool) -> list[int]:
    """The world columns of a one-hot 8-way (or 9-way, with the same place last) bearing at column `at`, in the
    order of the ego bearings of `home`: ego bearing e reads world column at + (the world bearing of e)."""
    world = {to_ego(home, step): b for b, step in enumerate(DIRECTIONS)}
    return [at + world[step] for step in DIRECTIONS] + ([at + SAME_PLACE] if nine else [])


@cache
def _ego_columns(homes: tuple[int, ...], team: str, dim: int) -> np.ndarray:
    """Per agent, the flat positions in the row-major (agents x dim) world observations of its observation in
    its ego frame (rows: the agents)."""
    rows = []
    if team == "joint":  # one agent; member j's [D_t, 1 - D_t, B_t] at JOINT_MEMBER_DIM * j
        row: list[int] = []
        for j, home in enumerate(homes):
            at = JOINT_MEMBER_DIM * j
            row += [at, at + 1, *_bearing_columns(home, at + 2, False)]
        rows.append(row)
    else:
        for home in homes:
            ways = [next(w for w, s in enumerate(WAYS) if to_ego(home, s) == e) for e in WAYS]  # of each ego way
            row = [0, 1, *_bearing_columns(home, 2, False), 10, 11, *_bearing_columns(home, 12, True)]
            if dim > NAM_DIM:  # side_state: own side and closed sides, each over the ways N, E, S, W
                row += [NAM_DIM + w for w in ways] + [NAM_DIM + 4 + w for w in ways]
            rows.append(row)
    out = np.array(rows, np.intp)
    out += dim * np.arange(len(rows), dtype=np.intp)[:, None]  # row i's columns in the flat array
    out.flags.writeable = False
    return out


@cache
def _neighbours(size: int) -> dict[tuple[int, int], tuple[tuple[int, int], ...]]:
    """Per cell of a size x size field, the cells of moves 1..4 (OFF_FIELD where the move leaves the field)."""
    return {
        (x, y): tuple(
            (x + dx, y + dy) if 0 <= x + dx < size and 0 <= y + dy < size else OFF_FIELD for dx, dy in MOVES[1:]
        )
        for x in range(size)
        for y in range(size)
    }


def _read_only(values: list[int]) -> np.ndarray:
    """A read-only int8 mask array of `values`."""
    mask = np.array(values, np.int8)
    mask.flags.writeable = False
    return mask


_MASKS = tuple(_read_only([1] + [(code >> k) & 1 for k in range(4)]) for code in range(16))
"""The read-only int8 mask (stay, N, E, S, W) of each 4-bit code of valid moves N, E, S, W (bits 0..3): one
shared array per pattern, so a step allocates no masks."""


@cache
def _joint_mask_array(codes: tuple[int, ...]) -> np.ndarray:
    """The read-only int8 mask of the joint action (member 0 most significant) from the members' mask codes."""
    bits = [_MASKS[code] for code in codes]
    return _read_only(reduce(np.multiply.outer, bits).reshape(-1).tolist())


@cache
def _border_stretches(shepherds: int, size: int) -> tuple[np.ndarray, np.ndarray, tuple[int, ...]]:
    """Where each shepherd starts: (lowest cell, one past the highest, border 0 W, 1 N, 2 E) along its border.

    Shepherd i is on border i % 3; the m shepherds of a border split its cells 1..size - 2 (corners excluded)
    into m equal stretches in index order, and each starts at a seeded random cell of its own stretch."""
    lows, highs, borders = [], [], []
    for i in range(shepherds):
        border, k = i % 3, i // 3
        m = len(range(border, shepherds, 3))
        lows.append(1 + k * (size - 2) // m)
        highs.append(1 + (k + 1) * (size - 2) // m)
        borders.append(border)
    return np.array(lows), np.array(highs), tuple(borders)
