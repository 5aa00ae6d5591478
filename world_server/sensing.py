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

import contextlib
from collections.abc import Sequence

import numpy as np

from policy_store.aot import njit
from world_server.grid import BEARING_OF_SIGNS

NAM_DIM = 21
JOINT_MEMBER_DIM = 10
TEAM_PART = slice(10, NAM_DIM)
"""The team part [D_o, 1 - D_o, B_o[9]] of a NAM / CAT state."""

Cells = Sequence[Sequence[int]] | np.ndarray

_NO_EXTRA = np.zeros(0)
_NO_EXTRA_ROWS = np.zeros((1, 0))

# The kernels take cells as one flat C-contiguous int64 array, x then y per cell (`cells[2 j]`, `cells[2 j + 1]`),
# groups of cells one after the other (the team, then the targets, ...): a signature of the ahead-of-time module
# (policy_store/aot.py) fixes every argument's type, and a tuple's type includes its length, the team's size.
# They write into a zeroed array the caller allocates: a kernel that returned a new array would cost numba an
# unpickle of the array's type per call (about 0.7 us), and its arrays would carry a copy of the float64 dtype
# instead of numpy's own, which fast paths that test the dtype by identity miss.


@njit(cache=True)
def _target_part(out: np.ndarray, at: int, dx: int, dy: int, cut_off: bool, sigma: float, epsilon: float) -> None:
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
    out: np.ndarray,
    i: int,
    team: np.ndarray,
    n: int,
    tx: int,
    ty: int,
    sigma: float,
    epsilon: float,
    whole_team: bool,
) -> None:
    """Write the NAM (whole_team False: others within sigma) or CAT (whole_team True: everyone, no cut-off)
    state of agent i of the n cells at the start of `team` into out[:NAM_DIM] (zeros there)."""
    mx, my = team[2 * i], team[2 * i + 1]
    _target_part(out, 0, tx - mx, ty - my, not whole_team, sigma, epsilon)
    cx = cy = 0.0
    k = 0
    for j in range(n):
        dx, dy = team[2 * j] - mx, team[2 * j + 1] - my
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


@njit(cache=True)
def _agent_state(
    out: np.ndarray,
    i: int,
    team: np.ndarray,
    tx: int,
    ty: int,
    sigma: float,
    epsilon: float,
    whole_team: bool,
    extra: np.ndarray,
) -> None:
    """Write the NAM or CAT state of agent i of `team` (its cells) towards (tx, ty) (_write_agent_state),
    followed by the floats of `extra`, into out (NAM_DIM + extra.size zeros)."""
    _write_agent_state(out, i, team, team.shape[0] // 2, tx, ty, sigma, epsilon, whole_team)
    out[NAM_DIM:] = extra


@njit(cache=True)
def _team_states(
    out: np.ndarray, cells: np.ndarray, sigma: float, epsilon: float, whole_team: bool, extra: np.ndarray
) -> bool:
    """Write row i of out (n = out.shape[0] rows of NAM_DIM + extra.shape[1] zeros): the NAM or CAT state of
    agent i towards its target, followed by row rows[i] of `extra`. `cells`: the n rows, the n team cells, then
    the n target cells. False, with nothing written, when a row is not one of extra's."""
    n = out.shape[0]
    for i in range(n):
        if not 0 <= cells[i] < extra.shape[0]:
            return False
    team = cells[n : 3 * n]
    for i in range(n):
        tx, ty = cells[3 * n + 2 * i], cells[3 * n + 2 * i + 1]
        _write_agent_state(out[i], i, team, n, tx, ty, sigma, epsilon, whole_team)
        out[i, NAM_DIM:] = extra[cells[i]]
    return True


@njit(cache=True)
def _joint_state(out: np.ndarray, cells: np.ndarray) -> None:
    """Write the joint state (JOINT_MEMBER_DIM per member) into out (that many zeros); `cells`: the members'
    cells, then their targets'."""
    n = cells.shape[0] // 4
    for j in range(n):
        dx, dy = cells[2 * n + 2 * j] - cells[2 * j], cells[2 * n + 2 * j + 1] - cells[2 * j + 1]
        _target_part(out, JOINT_MEMBER_DIM * j, dx, dy, False, 0.0, 0.0)


@njit(cache=True)
def _nearest_cells(out: np.ndarray, cells: np.ndarray) -> None:
    """Write into out[i], for each of the n = out.shape[0] team cells at the start of `cells`, the index of its
    nearest cell among the cells that follow them."""
    n = out.shape[0]
    m = cells.shape[0] // 2 - n
    for i in range(n):
        best = -1
        for j in range(m):
            d = max(abs(cells[2 * (n + j)] - cells[2 * i]), abs(cells[2 * (n + j) + 1] - cells[2 * i + 1]))
            if best < 0 or d < best:
                best, out[i] = d, j


_F1, _F2, _I1 = "float64[::1]", "float64[:, ::1]", "int64[::1]"
SIGNATURES = {
    "_agent_state": f"void({_F1}, int64, {_I1}, int64, int64, float64, float64, boolean, {_F1})",
    "_team_states": f"boolean({_F2}, {_I1}, float64, float64, boolean, {_F2})",
    "_joint_state": f"void({_F1}, {_I1})",
    "_nearest_cells": f"void({_I1}, {_I1})",
}
"""The kernels Python calls, with the signatures the ahead-of-time module exports them with (policy_store/aot.py):
nothing checks the types there, so the functions below pass exactly these (C-contiguous arrays of these dtypes)."""


def _flat(*groups: Cells, head: tuple[int, ...] = ()) -> np.ndarray:
    """The ints of `head`, then the cells of `groups`, one group after the other, as the kernels' flat int64
    array (x, y per cell)."""
    if all(type(group) is tuple for group in groups):  # tuples of (x, y) tuples, as the worlds pass them
        with contextlib.suppress(TypeError):  # TypeError: a cell that is not a tuple
            return np.array(sum(sum(groups, ()), head), np.int64)  # the quickest flattening of a few cells
    parts = [np.array(head, np.int64)] + [np.asarray(group, np.int64).reshape(-1) for group in groups]
    return np.concatenate(parts)


def _extra(extra: np.ndarray, ndim: int) -> np.ndarray:
    """`extra` as a C-contiguous float64 array of `ndim` dimensions (the kernels' type), else a ValueError."""
    if extra.ndim != ndim:
        raise ValueError(f"extra must have {ndim} dimension(s), got shape {extra.shape}")
    return np.ascontiguousarray(extra, np.float64)


def _agent_state_of(
    i: int, team: Cells, target: Sequence[int], sigma: float, epsilon: float, whole_team: bool, extra: np.ndarray
) -> np.ndarray:
    """A new array with the NAM or CAT state of agent i (_agent_state)."""
    cells = _flat(team)
    if not 0 <= i < cells.shape[0] // 2:
        raise ValueError(f"agent {i} is not in a team of {cells.shape[0] // 2}")
    extra = _extra(extra, 1)
    out = np.zeros(NAM_DIM + extra.shape[0])
    _agent_state(out, i, cells, int(target[0]), int(target[1]), float(sigma), float(epsilon), whole_team, extra)
    return out


def _joint_state_of(team: Cells, targets: Cells) -> np.ndarray:
    """A new array with the joint state of `team` towards `targets` (_joint_state)."""
    cells = _flat(team, targets)
    out = np.zeros(JOINT_MEMBER_DIM * (cells.shape[0] // 4))
    _joint_state(out, cells)
    return out


def nearest_cells(team: tuple[tuple[int, int], ...], cells: tuple[tuple[int, int], ...]) -> list[int]:
    """Per agent of `team`, the index of its nearest cell of `cells` (Chebyshev; ties: the lower index); both
    non-empty tuples of (x, y) int tuples."""
    out = np.zeros(len(team), np.int64)
    _nearest_cells(out, _flat(team, cells))
    return out.tolist()


def nam_state(
    i: int,
    team: Cells,
    target: Sequence[int],
    sigma: float = 2.0,
    epsilon: float = 0.001,
    extra: np.ndarray = _NO_EXTRA,
) -> np.ndarray:
    """The neighbouring-agent state of agent i (layout in the module docstring), then the floats of `extra`."""
    return _agent_state_of(i, team, target, sigma, epsilon, False, extra)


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
    (x, y) int tuples, as many targets as agents; rows index extra's rows."""
    if not 0.0 <= team_weight <= 1.0:
        raise ValueError(f"team_weight must be in [0, 1], got {team_weight}")
    if len(targets) != len(team):
        raise ValueError(f"{len(team)} agents and {len(targets)} targets")
    extra = _extra(extra, 2)
    if rows is None:
        rows = (0,) * len(team)
    elif len(rows) != len(team):
        raise ValueError(f"{len(team)} agents and {len(rows)} rows")
    states = np.zeros((len(team), NAM_DIM + extra.shape[1]))
    if not _team_states(states, _flat(team, targets, head=tuple(rows)), float(sigma), float(epsilon), cat, extra):
        raise ValueError(f"rows must index extra's {extra.shape[0]} rows, got {rows}")
    if team_weight != 1.0:
        states[:, TEAM_PART] *= team_weight
    return states


def cat_state(i: int, team: Cells, target: Sequence[int], epsilon: float = 0.001) -> np.ndarray:
    """The centre-of-agent-team state of agent i: no cut-off, A_I the centre of the whole team."""
    return _agent_state_of(i, team, target, 0.0, epsilon, True, _NO_EXTRA)


def joint_state(team: Cells, target: Sequence[int]) -> np.ndarray:
    """The joint learner's state: every member's target features, concatenated (10 per member)."""
    return _joint_state_of(team, [(target[0], target[1])] * len(team))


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
