"""Sensing and rewards of the multi-agent mechanisms: NAM, CAT, joint action and the hybrid reward.

Positions are (x, y) cells, x to the east, y to the south; `team` is a sequence of the agents' cells ((x, y)
pairs or an (n, 2) array) and `target` the target's cell. Distances are Chebyshev. All functions are pure; they
compute on plain Python numbers and lookup tables, which for a handful of agents is faster than numpy's
per-call overhead, and return float64 arrays. docs/model.md gives the equations.

NAM / CAT state of agent i, 21 floats in [0, 1] (NAM_DIM):
    [0]      D_t       1/(1 + d(i, T)); NAM: only if d < sigma, else epsilon
    [1]      1 - D_t
    [2:10]   B_t       one-hot 8-way bearing from i to T (all zeros if i stands on T)
    [10]     D_o       1/(1 + d(i, A_I)); epsilon when no agent is detectable (NAM only)
    [11]     1 - D_o
    [12:21]  B_o       one-hot 9-way bearing from A_I to i (index 8: A_I coincides with i, within 0.5);
                       all zeros when no agent is detectable
NAM: A_I is the centre of the other agents with d(i, j) < sigma. CAT: no cut-off, and A_I is the centre of the
whole team, i included.

Joint state, 10 floats per member (JOINT_MEMBER_DIM): the member's [D_t, 1 - D_t, B_t[8]] with no cut-off.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from world_server.grid import bearing9

NAM_DIM = 21
JOINT_MEMBER_DIM = 10

Cells = Sequence[Sequence[float]] | np.ndarray

_ONE_HOT_8 = tuple(tuple(float(k == b) for k in range(8)) for b in range(9))
"""B_t of each 9-way bearing index: one-hot over the 8 directions, all zeros for SAME_PLACE."""
_ONE_HOT_9 = tuple(tuple(float(k == b) for k in range(9)) for b in range(9))
_NOBODY_9 = (0.0,) * 9


def _target_part(dx: float, dy: float, sigma: float | None, epsilon: float) -> list[float]:
    """[D_t, 1 - D_t, B_t[8]] for the offset (dx, dy) from the agent to the target."""
    d = max(abs(dx), abs(dy))
    dt = 1.0 / (1.0 + d) if sigma is None or d < sigma else epsilon
    return [dt, 1.0 - dt, *_ONE_HOT_8[bearing9(dx, dy)]]


def _agent_part(row: list[float], offsets: list[tuple[float, float]], epsilon: float) -> list[float]:
    """`row` (the target part) extended by [D_o, 1 - D_o, B_o[9]]; A_I is the mean of `offsets` (cells
    relative to the agent; empty: nobody detectable)."""
    if not offsets:
        row += [epsilon, 1.0 - epsilon, *_NOBODY_9]
        return row
    n = len(offsets)
    cx = sum(dx for dx, _ in offsets) / n
    cy = sum(dy for _, dy in offsets) / n
    do = 1.0 / (1.0 + max(abs(cx), abs(cy)))
    row += [do, 1.0 - do, *_ONE_HOT_9[bearing9(-cx, -cy, fractional=True)]]
    return row


def target_features(offset: tuple[float, float], sigma: float | None, epsilon: float) -> np.ndarray:
    """[D_t, 1 - D_t, B_t[8]] for the offset from the agent to the target; sigma None means no cut-off."""
    return np.array(_target_part(offset[0], offset[1], sigma, epsilon))


def nam_features(
    i: int, team: Cells, target: Sequence[float], sigma: float = 2.0, epsilon: float = 0.001
) -> list[float]:
    """nam_state as a list of floats, for callers that append their own features."""
    mx, my = team[i]
    near = []
    for j, (x, y) in enumerate(team):
        dx, dy = x - mx, y - my
        if j != i and max(abs(dx), abs(dy)) < sigma:
            near.append((dx, dy))
    return _agent_part(_target_part(target[0] - mx, target[1] - my, sigma, epsilon), near, epsilon)


def nam_state(i: int, team: Cells, target: Sequence[float], sigma: float = 2.0, epsilon: float = 0.001) -> np.ndarray:
    """The neighbouring-agent state of agent i (layout in the module docstring)."""
    return np.array(nam_features(i, team, target, sigma, epsilon))


def cat_state(i: int, team: Cells, target: Sequence[float], epsilon: float = 0.001) -> np.ndarray:
    """The centre-of-agent-team state of agent i: no cut-off, A_I the centre of the whole team."""
    mx, my = team[i]
    offsets = [(x - mx, y - my) for x, y in team]
    return np.array(_agent_part(_target_part(target[0] - mx, target[1] - my, None, epsilon), offsets, epsilon))


def joint_state(team: Cells, target: Sequence[float]) -> np.ndarray:
    """The joint learner's state: every member's target features, concatenated (10 per member)."""
    tx, ty = target
    row: list[float] = []
    for x, y in team:
        row += _target_part(tx - x, ty - y, None, 0.0)
    return np.array(row)


def joint_action_index(actions: tuple[int, ...], n_actions: int) -> int:
    """Members' actions -> one index over the product of their action sets (member 0 most significant)."""
    index = 0
    for a in actions:
        if not 0 <= a < n_actions:
            raise ValueError(f"member action {a} out of range [0, {n_actions})")
        index = index * n_actions + a
    return index


def joint_action_members(index: int, n_members: int, n_actions: int) -> tuple[int, ...]:
    """Inverse of joint_action_index."""
    if not 0 <= index < n_actions**n_members:
        raise ValueError(f"joint action {index} out of range [0, {n_actions**n_members})")
    out = []
    for _ in range(n_members):
        index, a = divmod(index, n_actions)
        out.append(a)
    return tuple(reversed(out))


def hybrid_rewards(team: Cells, target: Sequence[float]) -> list[float]:
    """Every member's r_i = 1 / ((1 + d_i)(1 + d_c)): d_i from agent i and d_c from the team centre to the
    target."""
    tx, ty = target
    n = len(team)
    cx = sum(float(x) for x, _ in team) / n
    cy = sum(float(y) for _, y in team) / n
    centre = 1.0 + max(abs(tx - cx), abs(ty - cy))
    return [1.0 / ((1.0 + max(abs(tx - x), abs(ty - y))) * centre) for x, y in team]


def hybrid_reward(i: int, team: Cells, target: Sequence[float]) -> float:
    """Agent i's hybrid reward (hybrid_rewards)."""
    return hybrid_rewards(team, target)[i]


__all__ = [
    "NAM_DIM",
    "JOINT_MEMBER_DIM",
    "nam_state",
    "nam_features",
    "cat_state",
    "joint_state",
    "joint_action_index",
    "joint_action_members",
    "hybrid_reward",
    "hybrid_rewards",
    "target_features",
]
