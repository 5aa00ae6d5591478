"""EchoWorld: a tiny N-agent domain for benchmarks and tests of the bus (not a research task).

Every agent sees a cue: one of `n_actions` symbols, one-hot (its state, `n_actions` floats). The right action
is to repeat the cue of the current step. Each agent's cue sequence is drawn from the trial's seed. A step
rewards 1 for a right action and 0 otherwise; after `max_steps` steps the trial ends for every agent (a
truncation). An agent succeeds when at least half of its actions were right; its last reward is then 1 and
otherwise 0 (the terminal value: 1 on success, 0 on failure). All actions are always valid.

The field of a learner needs at most `n_actions` x `n_actions` nodes, so the cost of a step is the bus, not
the engine: that is what it is for. Pure and seeded; PettingZoo Parallel API.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from gymnasium import spaces

from world_server.domains.base import ParallelWorld


class EchoWorld(ParallelWorld):
    """N agents that learn to echo a cue.

    Args:
        n_agents: number of agents (>= 1), named agent_0 .. agent_{n-1}.
        n_actions: number of cue symbols and actions (>= 2).
        max_steps: steps per trial (>= 1).
    """

    metadata = {"name": "echo_v0", "render_modes": [], "is_parallelizable": True}
    default_action = 0

    def __init__(self, n_agents: int = 3, n_actions: int = 3, max_steps: int = 10) -> None:
        for name, value, low in (("n_agents", n_agents, 1), ("n_actions", n_actions, 2), ("max_steps", max_steps, 1)):
            if isinstance(value, bool) or not isinstance(value, int) or value < low:
                raise ValueError(f"{name} must be an int >= {low}, got {value!r}")
        self.n_agents, self.n_actions, self.max_steps = n_agents, n_actions, max_steps
        self.possible_agents = [f"agent_{i}" for i in range(n_agents)]
        super().__init__(spaces.Box(0.0, 1.0, (n_actions,), np.float64), spaces.Discrete(n_actions))
        self._cues = np.zeros((n_agents, max_steps + 1), np.int64)
        self._right = np.zeros(n_agents, np.int64)
        self.steps = 0

    def reset(
        self, seed: int | None = None, options: dict | None = None
    ) -> tuple[dict[str, np.ndarray], dict[str, dict]]:
        self._seed(seed)
        self._cues = self._rng.integers(self.n_actions, size=(self.n_agents, self.max_steps + 1))
        self._right[:] = 0
        self.steps = 0
        self.agents = list(self.possible_agents)
        return ({a: self._observe(i) for i, a in enumerate(self.agents)}, {a: self._info() for a in self.agents})

    def step(self, actions: dict[str, int]) -> tuple[dict, dict, dict, dict, dict]:
        if not self.agents:
            raise RuntimeError("step() called on a finished trial; call reset()")
        obs, rewards, terms, truncs, infos = {}, {}, {}, {}, {}
        t = self.steps
        self.steps += 1
        last = self.steps >= self.max_steps
        for i, agent in enumerate(self.possible_agents):
            action = int(actions[agent])
            if not 0 <= action < self.n_actions:
                raise ValueError(f"action {action} of {agent} out of range [0, {self.n_actions})")
            right = action == self._cues[i, t]
            self._right[i] += right
            info = self._info()
            if last:
                success = 2 * self._right[i] >= self.max_steps
                info["success"] = bool(success)
                rewards[agent] = 1.0 if success else 0.0
            else:
                rewards[agent] = 1.0 if right else 0.0
            obs[agent] = self._observe(i)
            terms[agent], truncs[agent], infos[agent] = False, last, info
        if last:
            self.agents = []
        return obs, rewards, terms, truncs, infos

    def _observe(self, i: int) -> np.ndarray:
        obs = np.zeros(self.n_actions)
        obs[self._cues[i, self.steps]] = 1.0
        return obs

    def _info(self) -> dict[str, Any]:
        return {"action_mask": np.ones(self.n_actions, np.int8)}

    def text(self) -> str:
        """Text picture: each agent's current cue and right answers so far."""
        rows = [
            f"{a}: cue {int(self._cues[i, min(self.steps, self.max_steps)])}, right {int(self._right[i])}"
            for i, a in enumerate(self.possible_agents)
        ]
        return "\n".join(rows) + f"\nstep {self.steps}/{self.max_steps}"
