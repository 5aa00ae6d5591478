"""MinefieldWorld: minefield navigation from the TD-FALCON literature, the engine's validation task.

A vehicle on a 16 x 16 field with 10 mines must reach a target within 30 steps. Each step it turns by -90,
-45, 0, +45 or +90 degrees relative to its heading and moves one square. Hitting a mine or leaving the field
ends the trial as a failure; so does the step limit (a truncation). Reward is delayed: 1 on reaching the
target, 0 otherwise.

Observation (18 floats in [0, 1]): five sonar readings s = 1/d, d the number of squares to the nearest mine or
border (the first square off the field) along left, front-left, front, front-right and right, each
complement-coded as (s, 1-s); then the one-hot 8-way bearing of the target relative to the heading
(0 = straight ahead, 2 = right, 4 = behind, 6 = left).

Pure and seeded: no bus, no global randomness. Follows the PettingZoo Parallel API with one agent.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from gymnasium import spaces

from world_server.domains.base import ParallelWorld
from world_server.grid import DIRECTIONS, bearing8

AGENT = "vehicle"
TURNS = (-2, -1, 0, 1, 2)  # heading change per action, in eighths of a turn (-90 .. +90 degrees)
SONAR = (-2, -1, 0, 1, 2)  # left, front-left, front, front-right, right, relative to the heading
_BEARING_ONE_HOT = tuple(tuple(float(k == b) for k in range(8)) for b in range(8))


class MinefieldWorld(ParallelWorld):
    """Minefield navigation with the PettingZoo Parallel API (one agent, "vehicle").

    Args:
        size: side of the square field in cells (>= 4).
        n_mines: number of mines (>= 0, fewer than size**2 - 2).
        max_steps: step limit of a trial (>= 1).
        render_mode: None or "ansi".
    """

    metadata = {"name": "minefield_v0", "render_modes": ["ansi"], "is_parallelizable": True}
    default_action = 2  # go straight: what the world server plays for an agent whose action is missing

    def __init__(self, size: int = 16, n_mines: int = 10, max_steps: int = 30, render_mode: str | None = None) -> None:
        if size < 4:
            raise ValueError(f"size must be >= 4, got {size}")
        if not 0 <= n_mines < size * size - 2:
            raise ValueError(f"n_mines must be in [0, {size * size - 2}), got {n_mines}")
        if max_steps < 1:
            raise ValueError(f"max_steps must be >= 1, got {max_steps}")
        super().__init__(spaces.Box(0.0, 1.0, (18,), np.float64), spaces.Discrete(len(TURNS)), render_mode)
        self.size, self.n_mines, self.max_steps = size, n_mines, max_steps
        self.possible_agents = [AGENT]
        self._mask = np.ones(len(TURNS), np.int8)
        self._mask.flags.writeable = False  # one shared array: every action is always valid
        self.mines = np.zeros((size, size), bool)  # indexed [y, x]
        self.pos = (0, 0)
        self.target = (0, 0)
        self.heading = 0
        self.steps = 0

    def reset(
        self, seed: int | None = None, options: dict | None = None
    ) -> tuple[dict[str, np.ndarray], dict[str, dict]]:
        """Place vehicle, target and mines on distinct random cells; random heading."""
        self._seed(seed)
        cells = self._rng.choice(self.size * self.size, self.n_mines + 2, replace=False)
        ys, xs = np.divmod(cells, self.size)
        self.pos, self.target = (int(xs[0]), int(ys[0])), (int(xs[1]), int(ys[1]))
        self.mines[:] = False
        self.mines[ys[2:], xs[2:]] = True
        self.heading = int(self._rng.integers(8))
        self.steps = 0
        self.agents = [AGENT]
        return {AGENT: self.observe()}, {AGENT: self._info()}

    def step(self, actions: dict[str, int]) -> tuple[dict, dict, dict, dict, dict]:
        """Turn, move one square, and judge: target (reward 1), mine/border (0, terminated), timeout."""
        if not self.agents:
            raise RuntimeError("step() called on a finished trial; call reset()")
        action = int(actions[AGENT])
        if not 0 <= action < len(TURNS):
            raise ValueError(f"action {action} out of range [0, {len(TURNS)})")
        self.heading = (self.heading + TURNS[action]) % 8
        dx, dy = DIRECTIONS[self.heading]
        x, y = self.pos[0] + dx, self.pos[1] + dy
        self.pos = (x, y)
        self.steps += 1
        crashed = not (0 <= x < self.size and 0 <= y < self.size) or bool(self.mines[y, x])
        success = not crashed and self.pos == self.target
        terminated = crashed or success
        truncated = not terminated and self.steps >= self.max_steps
        reward = 1.0 if success else 0.0
        info = self._info()
        if terminated or truncated:
            info["success"] = success
            info["outcome"] = "success" if success else ("crash" if crashed else "timeout")
            self.agents = []
            obs = self.observe() if truncated else np.zeros(18)
        else:
            obs = self.observe()
        return ({AGENT: obs}, {AGENT: reward}, {AGENT: terminated}, {AGENT: truncated}, {AGENT: info})

    def observe(self) -> np.ndarray:
        """The 18-float sensory state of the vehicle (layout in the module docstring)."""
        obs: list[float] = []
        x0, y0 = self.pos
        n, mines, heading = self.size, self.mines, self.heading
        for offset in SONAR:
            dx, dy = DIRECTIONS[(heading + offset) % 8]
            d, x, y = 1, x0 + dx, y0 + dy
            while 0 <= x < n and 0 <= y < n and not mines[y, x]:
                d, x, y = d + 1, x + dx, y + dy
            obs += (1.0 / d, 1.0 - 1.0 / d)
        obs += _BEARING_ONE_HOT[(bearing8(self.target[0] - x0, self.target[1] - y0) - heading) % 8]
        return np.array(obs)

    def text(self) -> str:
        """Text picture: '.' free, '*' mine, 'T' target, vehicle as an arrow of its heading."""
        rows = [["*" if m else "." for m in row] for row in self.mines]
        tx, ty = self.target
        rows[ty][tx] = "T"
        x, y = self.pos
        if 0 <= x < self.size and 0 <= y < self.size:
            rows[y][x] = "^/>\\v/<\\"[self.heading]
        return "\n".join("".join(r) for r in rows) + f"\nstep {self.steps}/{self.max_steps}"

    def _info(self) -> dict[str, Any]:
        return {"action_mask": self._mask}
