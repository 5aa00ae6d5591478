"""Sensing and rewards of the multi-agent mechanisms (SPEC §2): NAM, CAT, joint action, hybrid reward.

Positions are (x, y) cells, x to the east, y to the south; `team` is an (n, 2) array of the agents' cells and
`target` the target's cell. Distances are Chebyshev. All functions are pure.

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

import numpy as np

from world_server.grid import bearing9, chebyshev

NAM_DIM = 21
JOINT_MEMBER_DIM = 10


def target_features(offset: tuple[float, float], sigma: float | None, epsilon: float) -> np.ndarray:
    """[D_t, 1 - D_t, B_t[8]] for the offset from the agent to the target; sigma None means no cut-off."""
    out = np.zeros(JOINT_MEMBER_DIM)
    d = chebyshev(*offset)
    dt = 1.0 / (1.0 + d) if sigma is None or d < sigma else epsilon
    out[0], out[1] = dt, 1.0 - dt
    b = bearing9(*offset)
    if b < 8:
        out[2 + b] = 1.0
    return out


def _state(
    me: np.ndarray, target: tuple[float, float], sigma: float | None, epsilon: float, centre_of: np.ndarray
) -> np.ndarray:
    """Shared layout of NAM and CAT; centre_of: cells relative to `me` whose mean is A_I (empty: nobody)."""
    out = np.empty(NAM_DIM)
    out[:10] = target_features((target[0] - me[0], target[1] - me[1]), sigma, epsilon)
    out[12:] = 0.0
    if len(centre_of) == 0:
        out[10], out[11] = epsilon, 1.0 - epsilon
        return out
    cx, cy = centre_of.mean(axis=0)
    do = 1.0 / (1.0 + chebyshev(cx, cy))
    out[10], out[11] = do, 1.0 - do
    out[12 + bearing9(-cx, -cy, fractional=True)] = 1.0
    return out


def nam_state(
    i: int, team: np.ndarray, target: tuple[float, float], sigma: float = 2.0, epsilon: float = 0.001
) -> np.ndarray:
    """The neighbouring-agent state of agent i (layout in the module docstring)."""
    team = np.asarray(team, float)
    others = np.delete(team - team[i], i, axis=0)
    return _state(team[i], target, sigma, epsilon, others[np.abs(others).max(axis=1) < sigma])


def cat_state(i: int, team: np.ndarray, target: tuple[float, float], epsilon: float = 0.001) -> np.ndarray:
    """The centre-of-agent-team state of agent i: no cut-off, A_I the centre of the whole team."""
    team = np.asarray(team, float)
    return _state(team[i], target, None, epsilon, team - team[i])


def joint_state(team: np.ndarray, target: tuple[float, float]) -> np.ndarray:
    """The joint learner's state: every member's target features, concatenated (10 per member)."""
    return np.concatenate([target_features((target[0] - x, target[1] - y), None, 0.0) for x, y in team])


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


def hybrid_reward(i: int, team: np.ndarray, target: tuple[float, float]) -> float:
    """r_i = 1 / ((1 + d_i)(1 + d_c)): d_i from agent i and d_c from the team centre to the target."""
    team = np.asarray(team, float)
    cx, cy = team.mean(axis=0)
    d_i = chebyshev(target[0] - team[i][0], target[1] - team[i][1])
    d_c = chebyshev(target[0] - cx, target[1] - cy)
    return 1.0 / ((1.0 + d_i) * (1.0 + d_c))


__all__ = [
    "NAM_DIM",
    "JOINT_MEMBER_DIM",
    "nam_state",
    "cat_state",
    "joint_state",
    "joint_action_index",
    "joint_action_members",
    "hybrid_reward",
    "target_features",
]
