"""ParallelWorld: what every falconet world shares of the PettingZoo Parallel API.

A subclass sets `possible_agents`, calls `super().__init__(observation_space, action_space, render_mode)`,
and implements `reset`, `step` and `text`; seeding goes through `_seed`.
"""

from __future__ import annotations

import numpy as np
from gymnasium import spaces


class ParallelWorld:
    """Cached per-agent spaces (all agents alike), seeding, `unwrapped`, and text rendering."""

    metadata: dict = {"render_modes": ["ansi"], "is_parallelizable": True}
    possible_agents: list[str]

    def __init__(
        self, observation_space: spaces.Space, action_space: spaces.Space, render_mode: str | None = None
    ) -> None:
        if render_mode not in (None, "ansi"):
            raise ValueError(f"render_mode must be None or 'ansi', got {render_mode!r}")
        self.render_mode = render_mode
        self._observation_space, self._action_space = observation_space, action_space
        self.agents: list[str] = []
        self._rng = np.random.default_rng()

    def observation_space(self, agent: str) -> spaces.Space:
        return self._observation_space

    def action_space(self, agent: str) -> spaces.Space:
        return self._action_space

    @property
    def unwrapped(self) -> ParallelWorld:
        return self

    def _seed(self, seed: int | None) -> None:
        """A new RNG from `seed`; None keeps the current stream (PettingZoo's reset semantics)."""
        if seed is not None:
            self._rng = np.random.default_rng(seed)

    def text(self) -> str:
        raise NotImplementedError

    def render(self) -> str | None:
        return self.text() if self.render_mode == "ansi" else None

    def close(self) -> None:
        pass
