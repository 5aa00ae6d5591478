"""Sensing and rewards of the multi-agent mechanisms: NAM, CAT, joint action and the hybrid reward.

Positions are (x, y) cells, x to the east, y to the south; `team` is a sequence of the agents' cells ((x, y)
tuples or an (n, 2) array) and `target` the target's cell. Distances are Chebyshev. All functions are pure. The
states come from small numba kernels on a tuple of cell tuples (on arrays this small, numpy's per-call
overhead would dominate; docs/performance.md); the hybrid reward is plain Python. docs/model.md gives the
equations.

NAM / CAT state of agent i, 21 floats in [0, 1] (NAM_DIM):
    [0]      D_t       1/(1 + d(i, T)); NAM: only if d < sigma, else epsilon
    [1]      1 - D_t
    [2:10]   B_t       one-hot 8-way bearing from i to T (all zeros if i stands on T)
    [10]     D_o       1/(1 + d(i, A_I)); epsilon when no agent is detectable (NAM only)
    [11]     1 - D_o
    [12:21]  B_o       one-hot 9-way bearing from A_I to i (index 8: A_I coincides with i, within 0.5);
                       all zeros when no agent is detectable
NAM: A_I is the centre of the other agents with d(i, j) < sigma. CAT: no cut-off, and A_I is the centre of the
whole team, i included. [0:10] is the target part, [10:21] (TEAM_PART) the team part; team_states can scale the
team part by a weight, so that in a fuzzy-ART match |x ^ w| / |x| the team-mates count less.

Joint state, 10 floats per member (JOINT_MEMBER_DIM): the member's [D_t, 1 - D_t, B_t[8]] with no cut-off.
Where members have targets of their own (herding with several sheep), each state and reward is towards the
agent's own target.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from numba import njit

from world_server.grid import BEARING_OF_SIGNS

NAM_DIM = 21
JOINT_MEMBER_DIM = 10
TEAM_PART = slice(10, NAM_DIM)
"""The team part [D_o, 1 - D_o, B_o[9]] of a NAM / CAT state."""

Cells = Sequence[Sequence[float]] | np.ndarray

_NO_EXTRA = np.zeros(0)
_NO_EXTRA_ROWS = np.zeros((1, 0))


@njit(cache=True)
def _target_part(out: np.ndarray, at: int, dx: float, dy: float, cut_off: bool, sigma: float, epsilon: float) -> None:
    """Write [D_t, 1 - D_t, B_t[8]] of the offset (dx, dy) to the target into out[at:at + 10] (zeros there);
    with cut_off, D_t is epsilon from distance sigma on."""
    d = max(abs(dx), abs(dy))
    dt = 1.0 / (1.0 + d) if not cut_off or d < sigma else epsilon
    out[at], out[at + 1] = dt, 1.0 - dt
    sx = 1 if dx > 0 else (-1 if dx < 0 else 0)
    sy = 1 if dy > 0 else (-1 if dy < 0 else 0)
    b = BEARING_OF_SIGNS[3 * sx + sy + 4]
    if b < 8:
        out[at + 2 + b] = 1.0


@njit(cache=True)
def _write_agent_state(
    out: np.ndarray, i: int, team: tuple, tx: float, ty: float, sigma: float, epsilon: float, whole_team: bool
) -> None:
    """Write the NAM (whole_team False: others within sigma) or CAT (whole_team True: everyone, no cut-off)
    state of agent i into out[:NAM_DIM] (zeros there)."""
    mx, my = team[i]
    _target_part(out, 0, tx - mx, ty - my, not whole_team, sigma, epsilon)
    cx = cy = 0.0
    k = 0
    for j in range(len(team)):
        dx, dy = team[j][0] - mx, team[j][1] - my
        if whole_team or (j != i and max(abs(dx), abs(dy)) < sigma):
            cx += dx
            cy += dy
            k += 1
    if k == 0:
        out[10], out[11] = epsilon, 1.0 - epsilon
    else:
        cx, cy = cx / k, cy / k
        do = 1.0 / (1.0 + max(abs(cx), abs(cy)))
        out[10], out[11] = do, 1.0 - do
        sx = 0 if abs(cx) < 0.5 else (-1 if cx > 0 else 1)  # the bearing from A_I to the agent: -(cx, cy)
        sy = 0 if abs(cy) < 0.5 else (-1 if cy > 0 else 1)
        out[12 + BEARING_OF_SIGNS[3 * sx + sy + 4]] = 1.0


# The state kernels write into a zeroed array the caller allocates: a kernel that returned a new array would
# cost numba an unpickle of the array's type per call (about 0.7 us), and its arrays would carry a copy of the
# float64 dtype instead of numpy's own, which fast paths that test the dtype by identity miss.


@njit(cache=True)
def _agent_state(
    out: np.ndarray,
    i: int,
    team: tuple,
    tx: float,
    ty: float,
    sigma: float,
    epsilon: float,
    whole_team: bool,
    extra: np.ndarray,
) -> None:
    """Write the NAM or CAT state of agent i (_write_agent_state), followed by the floats of `extra`, into out
    (NAM_DIM + extra.size zeros)."""
    _write_agent_state(out, i, team, tx, ty, sigma, epsilon, whole_team)
    out[NAM_DIM:] = extra


@njit(cache=True)
def _team_states(
    out: np.ndarray,
    team: tuple,
    targets: tuple,
    sigma: float,
    epsilon: float,
    whole_team: bool,
    extra: np.ndarray,
    rows: tuple,
) -> None:
    """Write row i of out (len(team) rows of NAM_DIM + extra.shape[1] zeros): the NAM or CAT state of agent i
    towards targets[i], followed by row rows[i] of `extra`."""
    for i in range(len(team)):
        _write_agent_state(out[i], i, team, targets[i][0], targets[i][1], sigma, epsilon, whole_team)
        out[i, NAM_DIM:] = extra[rows[i]]


@njit(cache=True)
def _joint_state(out: np.ndarray, team: tuple, targets: tuple) -> None:
    """Write the joint state (JOINT_MEMBER_DIM per member) into out (that many zeros)."""
    for j in range(len(team)):
        dx, dy = targets[j][0] - team[j][0], targets[j][1] - team[j][1]
        _target_part(out, JOINT_MEMBER_DIM * j, dx, dy, False, 0.0, 0.0)


def _agent_state_of(
    i: int, team: tuple, target: Sequence[float], sigma: float, epsilon: float, whole_team: bool, extra: np.ndarray
) -> np.ndarray:
    """A new array with the NAM or CAT state of agent i (_agent_state)."""
    out = np.zeros(NAM_DIM + extra.size)
    _agent_state(out, i, team, target[0], target[1], sigma, epsilon, whole_team, extra)
    return out


def _joint_state_of(team: tuple, targets: tuple) -> np.ndarray:
    """A new array with the joint state of `team` towards `targets` (_joint_state)."""
    out = np.zeros(JOINT_MEMBER_DIM * len(team))
    _joint_state(out, team, targets)
    return out


@njit(cache=True)
def _nearest_cells(team: tuple, cells: tuple) -> np.ndarray:
    out = np.zeros(len(team), np.int64)
    for i in range(len(team)):
        best = -1
        for j in range(len(cells)):
            d = max(abs(cells[j][0] - team[i][0]), abs(cells[j][1] - team[i][1]))
            if best < 0 or d < best:
                best, out[i] = d, j
    return out


def nearest_cells(team: tuple[tuple[int, int], ...], cells: tuple[tuple[int, int], ...]) -> list[int]:
    """Per agent of `team`, the index of its nearest cell of `cells` (Chebyshev; ties: the lower index); both
    non-empty tuples of (x, y) int tuples."""
    return _nearest_cells(team, cells).tolist()


def _cells(team: Cells) -> tuple:
    """The team as a tuple of (x, y) tuples, the argument type the compiled kernels take."""
    if isinstance(team, np.ndarray):
        return tuple(map(tuple, team.tolist()))
    return tuple(team) if all(type(c) is tuple for c in team) else tuple(tuple(c) for c in team)


def nam_state(
    i: int,
    team: Cells,
    target: Sequence[float],
    sigma: float = 2.0,
    epsilon: float = 0.001,
    extra: np.ndarray = _NO_EXTRA,
) -> np.ndarray:
    """The neighbouring-agent state of agent i (layout in the module docstring), then the floats of `extra`."""
    return _agent_state_of(i, _cells(team), target, float(sigma), float(epsilon), False, extra)


def team_states(
    team: tuple[tuple[int, int], ...],
    targets: tuple[tuple[int, int], ...],
    sigma: float,
    epsilon: float,
    cat: bool = False,
    extra: np.ndarray = _NO_EXTRA_ROWS,
    rows: tuple[int, ...] | None = None,
    team_weight: float = 1.0,
) -> np.ndarray:
    """Every agent's NAM state (CAT state with `cat`; sigma is then unused) in one call: row i is nam_state(i,
    team, targets[i], sigma, epsilon), its team part (TEAM_PART) times team_weight in [0, 1] (1: unchanged),
    followed by row rows[i] of the 2-D `extra` (default: nothing). The team and the targets are tuples of
    (x, y) int tuples."""
    if not 0.0 <= team_weight <= 1.0:
        raise ValueError(f"team_weight must be in [0, 1], got {team_weight}")
    if not team:  # no agents: no rows (the kernel types a tuple by its length and cannot take an empty one)
        return np.zeros((0, NAM_DIM + extra.shape[1]))
    if rows is None:
        rows = (0,) * len(team)
    states = np.zeros((len(team), NAM_DIM + extra.shape[1]))
    _team_states(states, team, targets, float(sigma), float(epsilon), cat, extra, rows)
    if team_weight != 1.0:
        states[:, TEAM_PART] *= team_weight
    return states


def cat_state(i: int, team: Cells, target: Sequence[float], epsilon: float = 0.001) -> np.ndarray:
    """The centre-of-agent-team state of agent i: no cut-off, A_I the centre of the whole team."""
    return _agent_state_of(i, _cells(team), target, 0.0, float(epsilon), True, _NO_EXTRA)


def joint_state(team: Cells, target: Sequence[float]) -> np.ndarray:
    """The joint learner's state: every member's target features, concatenated (10 per member)."""
    cells = _cells(team)
    return _joint_state_of(cells, ((target[0], target[1]),) * len(cells))


def joint_states(team: tuple[tuple[int, int], ...], targets: tuple[tuple[int, int], ...]) -> np.ndarray:
    """joint_state with member j's features towards its own target targets[j] (tuples of (x, y) int tuples)."""
    return _joint_state_of(team, targets)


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
    return hybrid_rewards_each(team, [target] * len(team))


def hybrid_rewards_each(team: Cells, targets: Sequence[Sequence[float]]) -> list[float]:
    """hybrid_rewards with member i's own target targets[i]: d_i and d_c both measured to targets[i]."""
    cx = cy = 0.0
    for x, y in team:
        cx, cy = cx + x, cy + y
    cx, cy = cx / len(team), cy / len(team)
    return [
        1.0 / ((1.0 + max(abs(tx - x), abs(ty - y))) * (1.0 + max(abs(tx - cx), abs(ty - cy))))
        for (x, y), (tx, ty) in zip(team, targets)
    ]


def hybrid_reward(i: int, team: Cells, target: Sequence[float]) -> float:
    """Agent i's hybrid reward (hybrid_rewards)."""
    return hybrid_rewards(team, target)[i]


__all__ = [
    "NAM_DIM",
    "TEAM_PART",
    "JOINT_MEMBER_DIM",
    "nam_state",
    "cat_state",
    "team_states",
    "joint_state",
    "joint_states",
    "joint_action_index",
    "joint_action_members",
    "hybrid_reward",
    "hybrid_rewards",
    "hybrid_rewards_each",
    "nearest_cells",
]
