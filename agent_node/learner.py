"""TDFalconLearner: the TD-FALCON cycle for one agent (docs/model.md), against any field interface.

The learner knows nothing of domains or of the bus. Per decision it asks its field for Q(s, a) of every
action once, and the same answer serves both the TD target of the previous step and the choice of the next
action, so a remote field costs one blocking round trip per decision; the learn call that follows may be
fire-and-forget. The greedy choice is one compiled pass over the valid actions' Q values (the valid actions
of a mask pattern are cached as an index array), and the TD arithmetic runs on Python floats: for a handful
to a hundred actions both cost less than numpy's per-call overhead.
"""

from __future__ import annotations

from collections.abc import Mapping
from functools import cache, lru_cache
from typing import Any, Protocol

import numpy as np

from policy_store.aot import njit
from policy_store.params import FieldParams

_F64 = np.dtype(np.float64)


def agent_rng(seed: int, agent_index: int) -> np.random.Generator:
    """The exploration RNG of agent number `agent_index` (its place in possible_agents) in seed `seed`'s run."""
    return np.random.default_rng(np.random.SeedSequence([seed, 1_000_003, agent_index]))


class FieldInterface(Protocol):
    """What a learner needs of a cognitive field: a local CognitiveField or a remote one."""

    def predict(self, state: np.ndarray) -> np.ndarray:
        """Q(state, a) for every action, shape (n_actions,), in [0, 1]."""
        ...

    def learn(self, state: np.ndarray, action: int, q: float) -> int | None:
        """Teach Q(state, action) = q; returns the node index where known."""
        ...


class TDFalconLearner:
    """Epsilon-greedy TD-FALCON agent (Q-learning or SARSA, bounded or unbounded rule).

    Use per trial: `a = start(s, mask)`, then `a = step(r, s, mask)` after every non-terminal step, and
    `finish(terminal_value)` once when the agent's trial ends (1 on success, 0 on failure); `finish` also
    decays epsilon and the TD learning rate eta (FieldParams' schedules). Masks are boolean arrays of valid
    actions (None: all valid).
    """

    def __init__(self, field: FieldInterface, n_actions: int, params: FieldParams, rng: np.random.Generator) -> None:
        if n_actions < 1:
            raise ValueError(f"n_actions must be >= 1, got {n_actions}")
        self.field = field
        self.n_actions = int(n_actions)
        self.params = params
        self.rng = rng
        self.epsilon = params.epsilon_start
        self.eta = params.eta  # the TD learning rate of this trial (FieldParams' eta schedule)
        self._prev: tuple[np.ndarray, int, float] | None = None  # (state, action, Q(state, action))
        # What every decision reads, looked up once: the TD rule's constants and the shape of Q and of a mask.
        self._sarsa = params.td_rule == "sarsa"
        self._reward_scale, self._discount = params.reward_scale, params.discount
        self._bounded = params.bounded
        self._shape = (self.n_actions,)

    def start(self, state: np.ndarray, mask: np.ndarray | None = None) -> int:
        """First decision of a trial: no previous transition to learn from."""
        self._prev = None
        action, q_action, _ = self._choose(self.field.predict(state), mask)
        self._prev = (state, action, q_action)
        return action

    def step(self, reward: float, state: np.ndarray, mask: np.ndarray | None = None) -> int:
        """Learn from (s, a, reward, state) and choose the next action in `state`."""
        action, q_action, best_q = self._choose(self.field.predict(state), mask)
        bootstrap = q_action if self._sarsa else best_q
        self._learn_prev(self._reward_scale * reward + self._discount * bootstrap)
        self._prev = (state, action, q_action)
        return action

    def finish(self, terminal_value: float) -> None:
        """End of this agent's trial: the TD target is the terminal value; then decay epsilon and eta."""
        if self._prev is not None:
            self._learn_prev(terminal_value)
        self._prev = None
        p = self.params
        self.epsilon = max(self.epsilon - p.epsilon_decay, p.epsilon_min)
        self.eta = max(self.eta - p.eta_decay, p.eta_min)

    def skip_to(self, finished: int) -> None:
        """Set epsilon and eta to their scheduled values after `finished` end-of-trial decays (a learner that
        joins a run late: docs/distributed.md, "Agents start and rejoin")."""
        p = self.params
        self.epsilon = max(p.epsilon_start - finished * p.epsilon_decay, p.epsilon_min)
        self.eta = max(p.eta - finished * p.eta_decay, p.eta_min)

    def state(self) -> dict[str, Any]:
        """What the learner carries from one trial to the next: epsilon, eta and its RNG's bit-generator state.

        Plain JSON-serialisable data (the RNG state holds integers wider than 64 bits); only defined between
        trials (after `finish`), where nothing else is pending. `load_state` restores it.
        """
        if self._prev is not None:
            raise RuntimeError("a learner's state is only defined between trials: finish() the trial first")
        return {"epsilon": float(self.epsilon), "eta": float(self.eta), "rng": self.rng.bit_generator.state}

    def load_state(self, state: Mapping[str, Any]) -> None:
        """Continue from `state()` of an earlier learner: its epsilon (in [0, 1]), eta (in [0, 1]; a state
        written before the eta schedule existed has none and continues at FieldParams.eta) and RNG stream, bit
        for bit."""
        try:
            epsilon, rng_state = float(state["epsilon"]), state["rng"]
            eta = float(state.get("eta", self.params.eta))
        except (KeyError, TypeError, ValueError, AttributeError) as exc:
            raise ValueError(
                f"learner state needs 'epsilon' (a number), 'rng' and, if present, 'eta' (a number): {exc!r}"
            ) from None
        if not 0.0 <= epsilon <= 1.0:
            raise ValueError(f"learner state: epsilon must lie in [0, 1], got {epsilon!r}")
        if not 0.0 <= eta <= 1.0:
            raise ValueError(f"learner state: eta must lie in [0, 1], got {eta!r}")
        try:
            self.rng.bit_generator.state = rng_state
        except (KeyError, TypeError, ValueError) as exc:
            raise ValueError(
                f"learner state: 'rng' is not a {type(self.rng.bit_generator).__name__} state ({exc})"
            ) from None
        self.epsilon, self.eta = epsilon, eta
        self._prev = None

    def td_update(self, q_sa: float, target: float) -> float:
        """The new value of Q(s, a) given the TD target, in [0, 1] (the bounded or unbounded rule)."""
        delta = target - q_sa
        new = q_sa + self.eta * delta * ((1.0 - q_sa) if self._bounded else 1.0)
        return min(max(new, 0.0), 1.0)

    def _learn_prev(self, target: float) -> None:
        assert self._prev is not None
        state, action, q_sa = self._prev
        self.field.learn(state, action, self.td_update(q_sa, target))

    def _choose(self, q: np.ndarray, mask: np.ndarray | None) -> tuple[int, float, float]:
        """Epsilon-greedy over valid actions, random tie-break among equal maxima, given Q of every action.
        Returns (action, its Q, the largest valid Q)."""
        shape = self._shape
        if mask is None:
            valid = _all_actions(self.n_actions)
        else:
            m = mask if type(mask) is np.ndarray else np.asarray(mask)
            if m.shape != shape:
                raise ValueError(f"action mask has shape {m.shape}, expected ({self.n_actions},)")
            valid = _valid_actions(m.dtype, m.tobytes())
            if len(valid) == 0:
                raise ValueError("no valid action: the action mask is all False")
        if type(q) is not np.ndarray or q.dtype is not _F64 or not q.flags.c_contiguous:
            q = np.ascontiguousarray(q, np.float64)  # the kernels' type (a field's own answer already is)
        if q.shape != shape:
            raise ValueError(f"the field answered Q of shape {q.shape}, expected ({self.n_actions},)")
        best_q, ties, first = _greedy(q, valid)
        rng = self.rng
        c = rng.bit_generator.ctypes
        if c.next_double(c.state) < self.epsilon:  # rng.random(), bit for bit, without the method's overhead
            i = draw_below(rng, len(valid))
        elif ties == 1:
            i = first
        else:
            i = _nth_max(q, valid, best_q, draw_below(rng, ties))
        action = int(valid[i])
        return action, float(q[action]), float(best_q)


def draw_below(rng: np.random.Generator, n: int) -> int:
    """`int(rng.integers(n))` for 1 <= n <= 2**32, bit for bit and with the same effect on the RNG's state.

    numpy draws a bounded integer below 2**32 by Lemire's multiply-and-reject on the bit generator's
    next_uint32; this does the same through the bit generator's ctypes interface, without the Generator
    method's per-call overhead (several times the cost of the draw itself). It does not take the bit
    generator's lock: for an RNG that one thread uses at a time, as a learner's is.
    """
    if n == 1:
        return 0
    c = rng.bit_generator.ctypes
    m = c.next_uint32(c.state) * n
    if (m & 0xFFFFFFFF) < n:
        threshold = (0x100000000 - n) % n
        while (m & 0xFFFFFFFF) < threshold:
            m = c.next_uint32(c.state) * n
    return m >> 32


@njit(cache=True)
def _greedy(q: np.ndarray, valid: np.ndarray) -> tuple[float, int, int]:
    """Over the valid actions' Q values: the largest, how many valid actions have it, and the position (in
    `valid`) of the first of them."""
    best, ties, first = q[valid[0]], 1, 0
    for i in range(1, valid.shape[0]):
        v = q[valid[i]]
        if v > best:
            best, ties, first = v, 1, i
        elif v == best:
            ties += 1
    return best, ties, first


@njit(cache=True)
def _nth_max(q: np.ndarray, valid: np.ndarray, best: float, k: int) -> int:
    """The position (in `valid`) of the k-th (from 0) valid action whose Q equals `best`."""
    for i in range(valid.shape[0]):
        if q[valid[i]] == best:
            if k == 0:
                return i
            k -= 1
    raise ValueError("fewer maxima than asked for")


SIGNATURES = {
    "_greedy": "Tuple((float64, int64, int64))(float64[::1], int64[::1])",
    "_nth_max": "int64(float64[::1], int64[::1], float64, int64)",
}
"""The greedy choice's kernels with their signatures (exported by the ahead-of-time module, policy_store/aot.py):
Q values as a C-contiguous float64 vector (what every field interface returns), valid actions as int64."""


@cache
def _all_actions(n_actions: int) -> np.ndarray:
    return np.arange(n_actions)


@lru_cache(maxsize=65536)
def _valid_actions(dtype: np.dtype, mask_bytes: bytes) -> np.ndarray:
    """A mask given as its dtype and raw bytes: the indices of its nonzero entries (int64, ascending)."""
    return np.flatnonzero(np.frombuffer(mask_bytes, dtype) != 0).astype(np.int64)
