"""Sensing and rewards of the multi-agent mechanisms: NAM, CAT, joint action and the hybrid reward.

Positions are (x, y) cells, x to the east, y to the south; `team` is a sequence of the agents' cells ((x, y)
tuples or an (n, 2) array) and `target` the target's cell. Distances are Chebyshev. All functions are pure. The
states come from small compiled kernels (policy_store/aot.py) on the cells packed into one int64 buffer (on
arrays this small, numpy's per-call overhead would dominate; docs/performance.md); the hybrid reward is plain
Python. docs/model.md gives the equations.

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

import functools
import struct
from collections.abc import Sequence

import numpy as np

from policy_store.aot import njit
from world_server.grid import BEARING_OF_SIGNS

NAM_DIM = 21
JOINT_MEMBER_DIM = 10
TEAM_START = 10  # the first index of the team part
TEAM_PART = slice(TEAM_START, NAM_DIM)
"""The team part [D_o, 1 - D_o, B_o[9]] of a NAM / CAT state."""

Cells = Sequence[Sequence[int]] | np.ndarray

_NO_EXTRA = np.zeros(0)
_NO_EXTRA_ROWS = np.zeros((1, 0))

# The kernels take the cells of a call as one flat, read-only int64 buffer (a memoryview of packed bytes,
# `_flat`): x then y per cell, groups of cells one after the other (the team, then the targets, ...). A
# signature of the ahead-of-time module (policy_store/aot.py) fixes every argument's type, and a tuple's type
# includes its length (the team's size); packing the ints with a cached struct costs a third of numpy's
# conversion of a tuple (docs/kernels.md, "The worlds' kernels"). Each kernel checks the buffer's length, so a
# wrong one is an error, not a read past its end.
# They write into a zeroed array the caller allocates: a kernel that returned a new array would cost numba an
# unpickle of the array's type per call (about 0.7 us), and its arrays would carry a copy of the float64 dtype
# instead of numpy's own, which fast paths that test the dtype by identity miss.


@njit(cache=True, inline="always")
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


@njit(cache=True, inline="always")
def _write_agent_state(
    out: np.ndarray,
    i: int,
    cells: np.ndarray,
    base: int,
    n: int,
    tx: int,
    ty: int,
    sigma: float,
    epsilon: float,
    whole_team: bool,
) -> None:
    """Write the NAM (whole_team False: others within sigma) or CAT (whole_team True: everyone, no cut-off)
    state of agent i of the team of n cells from cells[base] on into out[:NAM_DIM] (zeros there)."""
    mx, my = cells[base + 2 * i], cells[base + 2 * i + 1]
    _target_part(out, 0, tx - mx, ty - my, not whole_team, sigma, epsilon)
    cx = cy = 0.0
    k = 0
    for j in range(n):
        dx, dy = cells[base + 2 * j] - mx, cells[base + 2 * j + 1] - my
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


@njit(cache=True, _nrt=False)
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
) -> bool:
    """Write the NAM or CAT state of agent i of `team` (its cells) towards (tx, ty) (_write_agent_state),
    followed by the floats of `extra`, into out (NAM_DIM + extra.size zeros). False, with nothing written, when
    i is not an agent of the team or out is not that size."""
    n = team.shape[0] // 2
    if not 0 <= i < n or out.shape[0] != NAM_DIM + extra.shape[0]:
        return False
    _write_agent_state(out, i, team, 0, n, tx, ty, sigma, epsilon, whole_team)
    for k in range(extra.shape[0]):  # a loop, not a slice assignment: that needs numba's reference counting
        out[NAM_DIM + k] = extra[k]
    return True


@njit(cache=True, _nrt=False)
def _team_states(
    out: np.ndarray,
    cells: np.ndarray,
    sigma: float,
    epsilon: float,
    whole_team: bool,
    extra: np.ndarray,
    team_weight: float,
) -> bool:
    """Write row i of out (n = out.shape[0] rows of NAM_DIM + extra.shape[1] zeros): the NAM or CAT state of
    agent i towards its target, its team part (TEAM_PART) times team_weight, followed by row rows[i] of
    `extra`. `cells`: the n rows, the n team cells, then the n target cells. False, with nothing written, when
    `cells` is not that long or a row is not one of extra's."""
    n = out.shape[0]
    if cells.shape[0] != 5 * n or out.shape[1] != NAM_DIM + extra.shape[1]:
        return False
    for i in range(n):
        if not 0 <= cells[i] < extra.shape[0]:
            return False
    for i in range(n):
        tx, ty = cells[3 * n + 2 * i], cells[3 * n + 2 * i + 1]
        _write_agent_state(out[i], i, cells, n, n, tx, ty, sigma, epsilon, whole_team)
        if team_weight != 1.0:  # one product per entry, as numpy's in-place multiply of the part would make
            for k in range(TEAM_START, NAM_DIM):
                out[i, k] *= team_weight
        for k in range(extra.shape[1]):
            out[i, NAM_DIM + k] = extra[cells[i], k]
    return True


@njit(cache=True, _nrt=False)
def _joint_state(out: np.ndarray, cells: np.ndarray) -> bool:
    """Write the joint state (JOINT_MEMBER_DIM per member) into out (that many zeros); `cells`: the members'
    cells, then their targets'. False, with nothing written, when out or cells is not the right size."""
    n = out.shape[0] // JOINT_MEMBER_DIM
    if cells.shape[0] != 4 * n or out.shape[0] != JOINT_MEMBER_DIM * n:
        return False
    for j in range(n):
        dx, dy = cells[2 * n + 2 * j] - cells[2 * j], cells[2 * n + 2 * j + 1] - cells[2 * j + 1]
        _target_part(out, JOINT_MEMBER_DIM * j, dx, dy, False, 0.0, 0.0)
    return True


@njit(cache=True, _nrt=False)
def _nearest_cells(out: np.ndarray, cells: np.ndarray) -> bool:
    """Write into out[i], for each of the n = out.shape[0] team cells at the start of `cells`, the index of its
    nearest cell among the cells that follow them. False when `cells` holds no such cell or half a cell."""
    n = out.shape[0]
    m = cells.shape[0] // 2 - n
    if m < 1 or cells.shape[0] % 2 != 0:
        return False
    for i in range(n):
        best = -1
        for j in range(m):
            d = max(abs(cells[2 * (n + j)] - cells[2 * i]), abs(cells[2 * (n + j) + 1] - cells[2 * i + 1]))
            if best < 0 or d < best:
                best, out[i] = d, j
    return True


_F1, _F2, _I1 = "float64[::1]", "float64[:, ::1]", "int64[::1]"
_CELLS = "MemoryView(int64, 1, 'C', readonly=True)"  # what _flat returns
SIGNATURES = {
    "_agent_state": f"boolean({_F1}, int64, {_CELLS}, int64, int64, float64, float64, boolean, {_F1})",
    "_team_states": f"boolean({_F2}, {_CELLS}, float64, float64, boolean, {_F2}, float64)",
    "_joint_state": f"boolean({_F1}, {_CELLS})",
    "_nearest_cells": f"boolean({_I1}, {_CELLS})",
}
"""The kernels Python calls, with the signatures the ahead-of-time module exports them with (policy_store/aot.py):
nothing checks the types there, so the functions below pass exactly these (C-contiguous arrays of these dtypes,
cells from `_flat`)."""


@functools.cache
def _packer(n: int) -> struct.Struct:
    return struct.Struct(f"{n}q")


def _flat(team: Cells, targets: Cells = (), head: tuple[int, ...] = ()) -> memoryview:
    """The ints of `head`, then the cells of `team`, then those of `targets` (each a sequence of (x, y) int
    cells or an (n, 2) array), as the kernels' flat int64 buffer (x, y per cell)."""
    ints = None
    if type(team) is tuple and type(targets) is tuple:  # tuples of (x, y) tuples, as the worlds pass them
        try:
            ints = sum(team + targets, head)  # the quickest flattening of a few cells
        except (TypeError, ValueError):  # a cell that is not a tuple (a list; an array: numpy's + of a tuple)
            pass
    if type(ints) is not tuple:
        pairs = [np.asarray(group, np.int64).reshape(len(group), 2) for group in (team, targets)]
        ints = head + tuple(np.concatenate(pairs).reshape(-1).tolist())
    return memoryview(_packer(len(ints)).pack(*ints)).cast("q")


def _extra(extra: np.ndarray, ndim: int) -> np.ndarray:
    """`extra` as a C-contiguous float64 array of `ndim` dimensions (the kernels' type), else a ValueError."""
    if extra.ndim != ndim:
        raise ValueError(f"extra must have {ndim} dimension(s), got shape {extra.shape}")
    return np.ascontiguousarray(extra, np.float64)


def _agent_state_of(
    i: int, team: Cells, target: Sequence[int], sigma: float, epsilon: float, whole_team: bool, extra: np.ndarray
) -> np.ndarray:
    """A new array with the NAM or CAT state of agent i (_agent_state)."""
    extra = _extra(extra, 1)
    out = np.zeros(NAM_DIM + extra.shape[0])
    tx, ty = int(target[0]), int(target[1])
    cells = _flat(tuple(team) if type(team) is list else team)  # a list of tuples (traffic's) takes the fast path
    if not _agent_state(out, i, cells, tx, ty, float(sigma), float(epsilon), whole_team, extra):
        raise ValueError(f"agent {i} is not one of a team of {len(team)}")
    return out


def _joint_state_of(team: Cells, targets: Cells) -> np.ndarray:
    """A new array with the joint state of `team` towards `targets` (_joint_state)."""
    out = np.zeros(JOINT_MEMBER_DIM * len(team))
    if not _joint_state(out, _flat(team, targets)):
        raise ValueError(f"{len(team)} members and {len(targets)} targets")
    return out


def nearest_cells(team: tuple[tuple[int, int], ...], cells: tuple[tuple[int, int], ...]) -> list[int]:
    """Per agent of `team`, the index of its nearest cell of `cells` (Chebyshev; ties: the lower index); both
    non-empty tuples of (x, y) int tuples."""
    out = np.zeros(len(team), np.int64)
    if not _nearest_cells(out, _flat(team, cells)):
        raise ValueError(f"no cells to be nearest to: {cells}")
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
    extra = _extra(extra, 2)
    if rows is None:
        rows = (0,) * len(team)
    states = np.zeros((len(team), NAM_DIM + extra.shape[1]))
    cells = _flat(team, targets, head=tuple(rows))
    if not _team_states(states, cells, float(sigma), float(epsilon), cat, extra, float(team_weight)):
        raise ValueError(
            f"{len(team)} agents need as many targets and rows of extra's {extra.shape[0]}: got {len(targets)} "
            f"targets and rows {rows}"
        )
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
