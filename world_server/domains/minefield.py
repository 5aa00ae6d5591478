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

from policy_store.aot import njit
from world_server import rng
from world_server.domains.base import ParallelWorld
from world_server.grid import BEARING_OF_SIGNS, DIRECTIONS, SAME_PLACE

AGENT = "vehicle"
TURNS = (-2, -1, 0, 1, 2)  # heading change per action, in eighths of a turn (-90 .. +90 degrees)
SONAR = (-2, -1, 0, 1, 2)  # left, front-left, front, front-right, right, relative to the heading
OBS_DIM = 18
Cell = tuple[int, int]


@njit(cache=True, _nrt=False)
def _observation(
    out: np.ndarray, blocked: np.ndarray, start: int, heading: int, ray_step: np.ndarray, dx: int, dy: int
) -> None:
    """Write into out (OBS_DIM zeros, allocated by the caller: world_server/sensing.py says why) the observation
    of a vehicle at flat index `start` of `blocked` (the field in its ring, 1 = mine or off the field) with the
    target at offset (dx, dy). A compiled loop: the rays are most of a step's work."""
    for k in range(len(SONAR)):
        step = ray_step[(heading + SONAR[k]) % 8]
        d, at = 1, start + step
        while blocked[at] == 0:
            d, at = d + 1, at + step
        out[2 * k], out[2 * k + 1] = 1.0 / d, 1.0 - 1.0 / d
    bearing = BEARING_OF_SIGNS[3 * ((dx > 0) - (dx < 0)) + (dy > 0) - (dy < 0) + 4]  # from the signs of (dx, dy)
    if bearing == SAME_PLACE:
        raise ValueError("no target bearing: the vehicle stands on the target")
    out[10 + (bearing - heading) % 8] = 1.0


SIGNATURES = {"_observation": "void(float64[::1], uint8[::1], int64, int64, int64[::1], int64, int64)"}
"""The observation kernel with the signature the ahead-of-time module exports it with (policy_store/aot.py):
`observe` passes exactly these types."""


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
        super().__init__(spaces.Box(0.0, 1.0, (OBS_DIM,), np.float64), spaces.Discrete(len(TURNS)), render_mode)
        self.size, self.n_mines, self.max_steps = size, n_mines, max_steps
        self.possible_agents = [AGENT]
        self._mask = np.ones(len(TURNS), np.int8)
        self._mask.flags.writeable = False  # one shared array: every action is always valid
        # The field with a ring of off-field squares round it, row-major, as one flat bytearray (1 = a mine or
        # off the field) and a numpy view of it for the sonar kernel: a ray is one index step per square and
        # stops at the first nonzero byte; a crash is one lookup.
        width = size + 2
        edge, middle = b"\x01" * width, b"\x01" + b"\x00" * size + b"\x01"
        self._border = edge + middle * size + edge
        self._blocked = bytearray(self._border)
        self._blocked_view = np.frombuffer(self._blocked, np.uint8)
        self._ray_step = np.array([dy * width + dx for dx, dy in DIRECTIONS], np.int64)  # index step per bearing
        # The random stream of the layouts: the PCG64 state of `np.random.default_rng(seed)` at the last reset,
        # drawn from by compiled code (world_server/rng.py) with the same results as the Generator's choice and
        # integers; an unseeded world continues the base class's unseeded stream.
        self._rng_state = rng.new_state()
        rng.load_state(self._rng_state, self._rng.bit_generator.state)
        self._cells = np.empty(n_mines + 2, np.int64)
        self.mines: frozenset[Cell] = frozenset()  # (x, y) cells
        self.pos = (0, 0)
        self.target = (0, 0)
        self.heading = 0
        self.steps = 0

    def reset(
        self, seed: int | None = None, options: dict | None = None
    ) -> tuple[dict[str, np.ndarray], dict[str, dict]]:
        """Place vehicle, target and mines on distinct random cells; random heading."""
        st = self._rng_state
        if seed is not None:
            rng.seed_any(st, seed)
        n = self.size
        rng.sample(st, n * n, self._cells)
        cells = self._cells.tolist()
        self.pos, self.target = (cells[0] % n, cells[0] // n), (cells[1] % n, cells[1] // n)
        self.set_mines([(c % n, c // n) for c in cells[2:]])
        self.heading = int(rng.below(st, 8))
        self.steps = 0
        self.agents = [AGENT]
        return {AGENT: self.observe()}, {AGENT: self._info()}

    def set_mines(self, cells: list[Cell]) -> None:
        """Put the mines on exactly these (x, y) cells of the field."""
        n = self.size
        outside = [c for c in cells if not (0 <= c[0] < n and 0 <= c[1] < n)]
        if outside:
            raise ValueError(f"mine cells {outside} are off the {n} x {n} field")
        self.mines = frozenset(cells)
        blocked = self._blocked
        blocked[:] = self._border
        for x, y in self.mines:
            blocked[(y + 1) * (n + 2) + x + 1] = 1

    def step(self, actions: dict[str, int]) -> tuple[dict, dict, dict, dict, dict]:
        """Turn, move one square, and judge: target (reward 1), mine/border (0, terminated), timeout."""
        if not self.agents:
            raise RuntimeError("step() called on a finished trial; call reset()")
        action = int(actions[AGENT])
        if not 0 <= action < len(TURNS):
            raise ValueError(f"action {action} out of range [0, {len(TURNS)})")
        self.heading = heading = (self.heading + TURNS[action]) % 8
        dx, dy = DIRECTIONS[heading]
        x, y = self.pos[0] + dx, self.pos[1] + dy
        self.pos = (x, y)
        self.steps += 1
        crashed = self._blocked[(y + 1) * (self.size + 2) + x + 1] == 1  # a mine, or the ring off the field
        success = not crashed and self.pos == self.target
        terminated = crashed or success
        truncated = not terminated and self.steps >= self.max_steps
        reward = 1.0 if success else 0.0
        info = self._info()
        if terminated or truncated:
            info["success"] = success
            info["outcome"] = "success" if success else ("crash" if crashed else "timeout")
            self.agents = []
            obs = self.observe() if truncated else np.zeros(OBS_DIM)
        else:
            obs = self.observe()
        return ({AGENT: obs}, {AGENT: reward}, {AGENT: terminated}, {AGENT: truncated}, {AGENT: info})

    def observe(self) -> np.ndarray:
        """The 18-float sensory state of the vehicle (layout in the module docstring)."""
        x, y = self.pos
        start = (y + 1) * (self.size + 2) + x + 1
        out = np.zeros(OBS_DIM)
        _observation(
            out, self._blocked_view, start, self.heading, self._ray_step, self.target[0] - x, self.target[1] - y
        )
        return out

    def text(self) -> str:
        """Text picture: '.' free, '*' mine, 'T' target, vehicle as an arrow of its heading."""
        rows = [["*" if (x, y) in self.mines else "." for x in range(self.size)] for y in range(self.size)]
        tx, ty = self.target
        rows[ty][tx] = "T"
        x, y = self.pos
        if 0 <= x < self.size and 0 <= y < self.size:
            rows[y][x] = "^/>\\v/<\\"[self.heading]
        return "\n".join("".join(r) for r in rows) + f"\nstep {self.steps}/{self.max_steps}"

    def _info(self) -> dict[str, Any]:
        return {"action_mask": self._mask}
