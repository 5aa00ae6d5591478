"""Compiled loops of the cognitive field: prediction, resonance search and learning over its weight buffer.

Every function takes the field's one float64 buffer `w` of shape (rows, capacity), one column per node, laid out
by `Layout` (templates, then the cached norms, choice denominators, action terms and values), the support bit
words `sup` (words, capacity), the number of committed nodes `n` (column n is the uncommitted node), and the
parameter vector of `param_vector`. The arithmetic repeats the numpy reference (policy_store/field_reference.py)
operation for operation, so both give the same bits; docs/kernels.md explains the loops and the tests.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from policy_store.aot import entry_point, njit
from policy_store.params import FieldParams

# Offsets into the parameter vector.
ALPHA, GAMMA, RHO, RHO_PREDICT = 0, 3, 6, 9
PSI, BETA, INITIAL_Q, MIDPOINT, STATE_ACTION = 12, 13, 14, 15, 16
DIRECT_RHO, DIRECT_ALPHA, VALUE_MOVE = 17, 20, 21
N_PARAMS = 22

# Prediction paths (`predict_mode`).
PREDICT_PLAIN, PREDICT_EXACT, PREDICT_SEARCH = 0, 1, 2


def param_vector(p: FieldParams) -> np.ndarray:
    """The parameters the kernels read, as one float64 vector (offsets above)."""
    v = np.zeros(N_PARAMS)
    v[ALPHA : ALPHA + 3] = p.alpha
    v[GAMMA : GAMMA + 3] = p.gamma
    v[RHO : RHO + 3] = p.rho
    v[RHO_PREDICT : RHO_PREDICT + 3] = p.rho_predict
    v[PSI], v[BETA], v[INITIAL_Q] = p.psi, p.beta, p.initial_q
    v[MIDPOINT] = p.readout == "midpoint"
    v[STATE_ACTION] = p.overwrite == "state_action"
    v[DIRECT_RHO : DIRECT_RHO + 3] = p.direct_rho
    v[DIRECT_ALPHA] = p.direct_alpha
    v[VALUE_MOVE] = p.value_learning == "move"
    return v


def predict_mode(p: FieldParams) -> int:
    """Which prediction path the parameters take: no vigilance, state vigilance 1, or a full search."""
    if not any(p.rho_predict):
        return PREDICT_PLAIN
    return PREDICT_EXACT if p.rho_predict[0] >= 1.0 else PREDICT_SEARCH


# ---------------------------------------------------------------------------------------------------- helpers


@njit(cache=True)
def _rows(s: int, a: int) -> tuple[int, int, int, int, int, int]:
    """Row offsets (w_A, w_R, norms, inv_s, act, q) of the buffer; w_S starts at row 0."""
    return s, s + a, s + a + 2, s + a + 5, s + a + 6, s + 2 * a + 6


class Layout:
    """Row offsets of the field buffer for a state of `s` and `a` actions (those of `_rows`)."""

    def __init__(self, s: int, a: int) -> None:
        ra, rr, rn, ri, rc, rq = _rows.py_func(s, a)
        self.ws, self.wa, self.wr, self.norm = slice(0, ra), slice(ra, rr), slice(rr, rn), slice(rn, ri)
        self.inv_s, self.act, self.q, self.rows = ri, slice(rc, rq), rq, rq + 1


@njit(cache=True)
def in_unit(x: np.ndarray) -> bool:
    """Whether every entry of x lies in [0, 1] (NaN does not)."""
    for v in x:
        if not (v >= 0.0 and v <= 1.0):
            return False
    return True


@njit(cache=True, inline="always")
def _is_state(w: np.ndarray, xs: np.ndarray, a: int) -> bool:
    """Whether xs is a state of the field whose buffer is w, with a actions: state_dim entries (the length
    that gives w its rows) in [0, 1]."""
    return _rows(xs.shape[0], a)[5] + 1 == w.shape[0] and in_unit(xs)


@njit(cache=True)
def _block_sum(w: np.ndarray, first: int, count: int, col: int) -> float:
    """numpy's sum of at most 128 contiguous entries: sequential below 8, else eight interleaved partial sums."""
    if count < 8:
        res = 0.0
        for i in range(count):
            res += w[first + i, col]
        return res
    r = np.empty(8)
    for i in range(8):
        r[i] = w[first + i, col]
    i = 8
    stop = count - count % 8
    while i < stop:
        for t in range(8):
            r[t] += w[first + i + t, col]
        i += 8
    res = ((r[0] + r[1]) + (r[2] + r[3])) + ((r[4] + r[5]) + (r[6] + r[7]))
    while i < count:
        res += w[first + i, col]
        i += 1
    return res


@njit(cache=True)
def pairwise_sum(w: np.ndarray, first: int, count: int, col: int) -> float:
    """numpy's pairwise sum of w[first : first + count, col], bit for bit (what np.sum gives on a contiguous
    row): blocks of at most 128 entries, halves (cut at a multiple of 8) added recursively. The recursion runs
    on an explicit stack (numba's cache does not hold recursive functions)."""
    if count <= 128:
        return _block_sum(w, first, count, col)
    firsts = np.empty(64, np.int64)
    counts = np.empty(64, np.int64)
    stages = np.empty(64, np.int64)
    values = np.empty(64)
    top, held = 0, 0
    firsts[0], counts[0], stages[0] = first, count, 0
    while top >= 0:
        f, c = firsts[top], counts[top]
        if c <= 128:
            values[held] = _block_sum(w, f, c, col)
            held += 1
            top -= 1
            continue
        half = c // 2
        half -= half % 8
        if stages[top] == 2:
            values[held - 2] = values[held - 2] + values[held - 1]
            held -= 1
            top -= 1
            continue
        stages[top] += 1
        sub_first = f if stages[top] == 1 else f + half
        sub_count = half if stages[top] == 1 else c - half
        top += 1
        firsts[top], counts[top], stages[top] = sub_first, sub_count, 0
    return values[0]


@njit(cache=True)
def refresh(w: np.ndarray, sup: np.ndarray, s: int, a: int, j: int, pv: np.ndarray) -> None:
    """Recompute node j's norms, choice denominator, action terms, value and support from its templates."""
    ra, rr, rn, ri, rc, rq = _rows(s, a)
    n0 = pairwise_sum(w, 0, s, j)
    n1 = pairwise_sum(w, ra, a, j)
    n2 = pairwise_sum(w, rr, 2, j)
    w[rn, j], w[rn + 1, j], w[rn + 2, j] = n0, n1, n2
    w[ri, j] = pv[GAMMA] / (pv[ALPHA] + n0)
    for k in range(a):
        w[rc + k, j] = pv[GAMMA + 1] * w[ra + k, j] / (pv[ALPHA + 1] + n1)
    w[rq, j] = w[rr, j] if pv[MIDPOINT] == 0.0 else (w[rr, j] + 1.0 - w[rr + 1, j]) / 2.0
    for word in range(sup.shape[0]):
        bits = np.uint64(0)
        for k in range(64 * word, min(64 * word + 64, s)):
            if w[k, j] > 0.0:
                bits |= np.uint64(1) << np.uint64(k - 64 * word)
        sup[word, j] = bits


@njit(cache=True)
def refresh_all(w: np.ndarray, sup: np.ndarray, s: int, a: int, n: int, pv: np.ndarray) -> None:
    """refresh() for nodes 0..n-1."""
    for j in range(n):
        refresh(w, sup, s, a, j, pv)


@njit(cache=True)
def write_nodes(
    w: np.ndarray, sup: np.ndarray, s: int, a: int, n: int, nodes: np.ndarray, rows: np.ndarray, pv: np.ndarray
) -> int:
    """Give node nodes[i] the templates rows[i] (w_S, w_A, w_R: s + a + 2 values), in order, and refresh() it; an
    index equal to the committed count at its turn commits the node and makes the next column the uncommitted
    one (reset). Returns the new committed count, or -1, with nothing written, when an index is negative or
    beyond the count at its turn. The buffer must have room for n + len(nodes) + 1 columns (a replica's delta)."""
    m = n
    for i in range(nodes.shape[0]):
        j = nodes[i]
        if j < 0 or j > m:
            return -1
        if j == m:
            m += 1
    for i in range(nodes.shape[0]):
        j = nodes[i]
        for k in range(s + a + 2):
            w[k, j] = rows[i, k]
        refresh(w, sup, s, a, j, pv)
        if j == n:
            n += 1
            reset(w, sup, s, a, n, pv)
    return n


@njit(cache=True)
def reset(w: np.ndarray, sup: np.ndarray, s: int, a: int, j: int, pv: np.ndarray) -> None:
    """Make column j the uncommitted node: all weights 1, value initial_q."""
    for k in range(s + a + 2):
        w[k, j] = 1.0
    refresh(w, sup, s, a, j, pv)
    w[_rows(s, a)[5], j] = pv[INITIAL_Q]


@njit(cache=True)
def _covering(w: np.ndarray, sup: np.ndarray, x: np.ndarray, n: int) -> np.ndarray:
    """Ascending indices (the uncommitted node n last) of the nodes whose w_S is > 0 wherever x is: the only
    ones that can have state match 1."""
    words = sup.shape[0]
    need = np.zeros(words, np.uint64)
    for k in range(x.shape[0]):
        if x[k] > 0.0:
            need[k // 64] |= np.uint64(1) << np.uint64(k % 64)
    cols = np.empty(n + 1, np.int64)
    c = 0
    for j in range(n + 1):
        ok = True
        for word in range(words):
            if sup[word, j] & need[word] != need[word]:
                ok = False
                break
        if ok:
            cols[c] = j
            c += 1
    return cols[:c]


@njit(cache=True)
def _with_uncommitted(cand: np.ndarray, n: int) -> np.ndarray:
    """The committed candidates `cand` (ascending) followed by the uncommitted node n."""
    cols = np.empty(cand.shape[0] + 1, np.int64)
    cols[: cand.shape[0]] = cand
    cols[cand.shape[0]] = n
    return cols


@njit(cache=True)
def _state_overlap_all(w: np.ndarray, x: np.ndarray, m: int) -> np.ndarray:
    """|x ^ w_S| of nodes 0..m-1 (`_overlap_into`), as a new array."""
    num = np.empty(m)
    _overlap_into(w, x, m, num)
    return num


@njit(cache=True, inline="always")
def _overlap_into(w: np.ndarray, x: np.ndarray, m: int, num: np.ndarray) -> None:
    """num[j] = |x ^ w_S| of node j, for j < m, summed over the state entries in order. Four rows per pass over
    the nodes (the same additions in the same order), so the partial sums are loaded and stored a quarter as
    often. A zero entry of x adds min(w, 0) = 0, which leaves every sum as it is (the sums are >= +0), so its
    row is not read: a one-hot part of the state costs one row, not one per position. Allocates nothing."""
    s = x.shape[0]
    for j in range(m):
        num[j] = 0.0
    k0 = _next_nonzero(x, 0)
    while True:  # the next four rows with x > 0 (an index >= s: no such row)
        k1 = _next_nonzero(x, k0 + 1)
        k2 = _next_nonzero(x, k1 + 1)
        k3 = _next_nonzero(x, k2 + 1)
        if k3 >= s:
            break
        x0, x1, x2, x3 = x[k0], x[k1], x[k2], x[k3]
        r0, r1, r2, r3 = w[k0], w[k1], w[k2], w[k3]
        for j in range(m):
            v0, v1, v2, v3 = r0[j], r1[j], r2[j], r3[j]
            t = num[j] + (v0 if v0 < x0 else x0)
            t += v1 if v1 < x1 else x1
            t += v2 if v2 < x2 else x2
            num[j] = t + (v3 if v3 < x3 else x3)
        k0 = _next_nonzero(x, k3 + 1)
    for kk in (k0, k1, k2):  # fewer than four rows left
        if kk < s:
            xk = x[kk]
            row = w[kk]
            for j in range(m):
                v = row[j]
                num[j] += v if v < xk else xk


@njit(cache=True, inline="always")
def _next_nonzero(x: np.ndarray, k: int) -> int:
    """The first index >= k where x is not 0, or an index >= len(x) when there is none."""
    while k < x.shape[0] and x[k] == 0.0:
        k += 1
    return k


@njit(cache=True)
def _state_overlap_cols(w: np.ndarray, x: np.ndarray, cols: np.ndarray) -> np.ndarray:
    """|x ^ w_S| of the nodes `cols`, each summed over the state entries in order."""
    num = np.zeros(cols.shape[0])
    for k in range(x.shape[0]):
        xk = x[k]
        row = w[k]
        for i in range(cols.shape[0]):
            v = row[cols[i]]
            num[i] += v if v < xk else xk
    return num


@njit(cache=True)
def _sequential_sum(x: np.ndarray) -> float:
    total = 0.0
    for v in x:
        total += v
    return total


BLOCK = 8
"""Width of the blocks of the argmax passes: the maximum of a block is a chain of selects the compiler turns
into vector instructions; only the block holding the maximum is then searched for its first index."""


@njit(cache=True)
def _first_max(v: np.ndarray, m: int) -> int:
    """The first index of the maximum of v[0 .. m-1] (m >= 1), found block by block."""
    best_c = -np.inf
    best_block = 0
    j0 = 0
    while j0 + BLOCK <= m:
        mx = v[j0]
        for t in range(1, BLOCK):
            c = v[j0 + t]
            mx = c if c > mx else mx
        if mx > best_c:
            best_c, best_block = mx, j0
        j0 += BLOCK
    best = -1
    for j in range(best_block, min(best_block + BLOCK, j0)):
        if v[j] == best_c:
            best = j
            break
    for j in range(j0, m):
        if v[j] > best_c:
            best_c, best = v[j], j
    return best


@njit(cache=True, inline="always")
def _first_max_sum(row: np.ndarray, term: np.ndarray, m: int) -> int:
    """The first index of the maximum of row[j] + term[j] over j < m (m >= 1): `_first_max` of the sums,
    without storing them. Branch-free but for the loops: which block, and which entry of it, holds the maximum
    depends on the state, so branches on them would be mispredicted."""
    best_c = -np.inf
    best_block = 0
    j0 = 0
    while j0 + BLOCK <= m:
        mx = row[j0] + term[j0]
        for t in range(1, BLOCK):
            c = row[j0 + t] + term[j0 + t]
            mx = c if c > mx else mx
        better = mx > best_c
        best_block = j0 if better else best_block
        best_c = mx if better else best_c
        j0 += BLOCK
    best = -1
    if j0 > 0:  # the first entry of the winning block that holds its maximum: scan it from the end
        for t in range(BLOCK - 1, -1, -1):
            j = best_block + t
            best = j if row[j] + term[j] == best_c else best
    for j in range(j0, m):
        c = row[j] + term[j]
        if c > best_c:
            best_c, best = c, j
    return best


@njit(cache=True)
def _walk(
    choice: np.ndarray, match_s: np.ndarray, fails: np.ndarray, perfect: np.ndarray, rho_s: float, psi: float
) -> tuple[int, bool]:
    """Visit the candidates in choice order (first index on ties) from one event to the next: a resonance ends
    the walk, a failure with a perfect match stops it, any other failure with state match above the vigilance
    raises the vigilance (match tracking). Returns (position of the last visit, whether it was a stop).

    Each event is the first maximum of the choice over the candidates not yet passed in choice order that
    can end the walk or raise the vigilance (the others count as -1; choice values are >= 0)."""
    c = choice.shape[0]
    last_c = np.inf
    last_k = c
    events = np.empty(c)
    while True:
        for i in range(c):
            ci = choice[i]
            ms = match_s[i]
            passed = ci > last_c or (ci == last_c and i <= last_k)
            can_end = ms >= rho_s and (not fails[i] or perfect[i] or ms > rho_s)
            events[i] = ci if can_end and not passed else -1.0
        best = _first_max(events, c)
        if events[best] < 0.0:
            raise RuntimeError("resonance search ran out of candidates")
        if not fails[best]:
            return best, False
        if perfect[best]:
            return best, True
        rho_s = min(match_s[best] + psi, 1.0)
        last_c, last_k = choice[best], best


# ---------------------------------------------------------------------------------------------------- search


@njit(cache=True)
def _gather(row: np.ndarray, cols: np.ndarray) -> np.ndarray:
    """row[cols] as a new contiguous array."""
    out = np.empty(cols.shape[0])
    for i in range(cols.shape[0]):
        out[i] = row[cols[i]]
    return out


@njit(cache=True)
def _action_overlap(w: np.ndarray, ra: int, a: int, cols: np.ndarray) -> np.ndarray:
    """|xa ^ w_A| for xa all ones (the sum of w_A, in order of the actions) of the nodes `cols`."""
    num_a = np.zeros(cols.shape[0])
    for k in range(a):
        row = w[ra + k]
        for i in range(cols.shape[0]):
            v = row[cols[i]]
            num_a[i] += v if v < 1.0 else 1.0
    return num_a


@njit(cache=True)
def search(
    w: np.ndarray,
    sup: np.ndarray,
    n: int,
    xs: np.ndarray,
    a: int,
    action: int,
    xr0: float,
    xr1: float,
    alpha: np.ndarray,
    gamma: np.ndarray,
    rho: np.ndarray,
    psi: float,
    state_action: bool,
    cand: np.ndarray,
    indexed: bool,
) -> tuple[int, bool]:
    """Resonance search with match tracking on the state channel for input (xs, xa, (xr0, xr1)); xa is one-hot
    on `action`, or all ones when action < 0. Returns (winner, perfect_mismatch). With state vigilance 1 only the
    nodes whose support covers the state's are candidates (match tracking cannot raise a vigilance of 1), and
    when `indexed` they are `cand`, the exact-state index's nodes with state match 1 (docs/kernels.md)."""
    s = xs.shape[0]
    ra, rr, rn, _, _, _ = _rows(s, a)
    if rho[0] >= 1.0:
        cols = _with_uncommitted(cand, n) if indexed else _covering(w, sup, xs, n)
        if cols.shape[0] == 1:
            return n, False
        num_s = _state_overlap_cols(w, xs, cols)
        norm_s, norm_a, norm_r = _gather(w[rn], cols), _gather(w[rn + 1], cols), _gather(w[rn + 2], cols)
        wr0, wr1 = _gather(w[rr], cols), _gather(w[rr + 1], cols)
        wa = _gather(w[ra + max(action, 0)], cols)
        num_a = wa if action >= 0 else _action_overlap(w, ra, a, cols)
    else:  # every node is a candidate: the rows themselves, read in place
        c = n + 1
        cols = np.empty(0, np.int64)
        num_s = _state_overlap_all(w, xs, c)
        norm_s, norm_a, norm_r = w[rn][:c], w[rn + 1][:c], w[rn + 2][:c]
        wr0, wr1 = w[rr][:c], w[rr + 1][:c]
        num_a = w[ra + action][:c] if action >= 0 else _action_overlap(w, ra, a, np.arange(c))
    c = num_s.shape[0]
    sum_s = _sequential_sum(xs)
    sum_r = xr0 + xr1
    sum_a = 1.0 if action >= 0 else float(a)  # one-hot xa: |xa ^ w_A| is w_A[action]; all ones: |w_A| in order
    g0, g1, g2 = gamma[0], gamma[1], gamma[2]
    a0, a1, a2 = alpha[0], alpha[1], alpha[2]
    rho_a, rho_r = rho[1], rho[2]
    choice = np.empty(c)
    for i in range(c):
        choice[i] = g0 * num_s[i] / (a0 + norm_s[i]) + g1 * num_a[i] / (a1 + norm_a[i])
    match_s = np.empty(c)
    for i in range(c):
        match_s[i] = num_s[i] / sum_s if sum_s > 0 else 1.0
    fails = np.empty(c, np.bool_)
    perfect = np.empty(c, np.bool_)
    divide_a = sum_a != 1.0  # x / 1 is x: skip the division
    for i in range(c):
        w0, w1 = wr0[i], wr1[i]
        num_r = (w0 if w0 < xr0 else xr0) + (w1 if w1 < xr1 else xr1)
        if g2 != 0.0:  # else the term is +0, which adds nothing
            choice[i] += g2 * num_r / (a2 + norm_r[i])
        match_a = num_a[i] / sum_a if divide_a else num_a[i]
        match_r = num_r / sum_r if sum_r > 0 else 1.0
        fails[i] = (match_a < rho_a) | (match_r < rho_r)
        perfect[i] = (num_s[i] >= sum_s) & (~state_action | (match_a >= 1.0))
    k, stop = _walk(choice, match_s, fails, perfect, rho[0], psi)
    return (cols[k] if cols.shape[0] > 0 else k), stop


@njit(cache=True)
def learn(
    w: np.ndarray,
    sup: np.ndarray,
    n: int,
    xs: np.ndarray,
    a: int,
    action: int,
    q: float,
    pv: np.ndarray,
    cand: np.ndarray,
    indexed: bool,
) -> int:
    """Present (xs, one-hot action, (q, 1 - q)) with the learning vigilances and learn. Returns the node that
    learned (n: a new node was committed, column n + 1 is the new uncommitted node; the caller provides the
    capacity), or -1 when xs is outside [0, 1] (nothing changes). `cand` and `indexed`: as for search()."""
    if not in_unit(xs):
        return -1
    s = xs.shape[0]
    ra, rr, _, _, _, _ = _rows(s, a)
    xr1 = 1.0 - q
    j, stop = search(
        w, sup, n, xs, a, action, q, xr1, pv[ALPHA : ALPHA + 3], pv[GAMMA : GAMMA + 3], pv[RHO : RHO + 3], pv[PSI],
        pv[STATE_ACTION] != 0.0, cand, indexed,
    )  # fmt: skip
    if stop or j == n:
        for k in range(s):
            w[k, j] = xs[k]
        for k in range(a):
            w[ra + k, j] = 1.0 if k == action else 0.0
        w[rr, j], w[rr + 1, j] = q, xr1
    else:
        b = pv[BETA]
        keep = 1 - b
        for k in range(s):
            v = w[k, j]
            w[k, j] = keep * v + b * (xs[k] if xs[k] < v else v)
        for k in range(a):
            v = w[ra + k, j]
            xa = 1.0 if k == action else 0.0
            w[ra + k, j] = keep * v + b * (xa if xa < v else v)
        v0, v1 = w[rr, j], w[rr + 1, j]
        if pv[VALUE_MOVE] != 0.0:  # the value moves to q (value_learning 'move')
            w[rr, j] = keep * v0 + b * q
            w[rr + 1, j] = keep * v1 + b * xr1
        else:  # the value box widens to cover q (fuzzy AND)
            w[rr, j] = keep * v0 + b * (q if q < v0 else v0)
            w[rr + 1, j] = keep * v1 + b * (xr1 if xr1 < v1 else v1)
    refresh(w, sup, s, a, j, pv)
    if j == n and not stop:
        reset(w, sup, s, a, n + 1, pv)
    return j


@njit(cache=True)
def direct_access(
    w: np.ndarray, sup: np.ndarray, n: int, xs: np.ndarray, a: int, pv: np.ndarray, cand: np.ndarray, indexed: bool
) -> int:
    """Direct code access: the search with A = all ones, R = (1, 0) and the direct vigilance and alpha. Returns
    the argmax of the winner's action template; -1 when the search ends on the uncommitted node or on a perfect
    state mismatch; -2 when xs is outside [0, 1]. `cand` and `indexed`: as for search()."""
    if not in_unit(xs):
        return -2
    alpha = np.full(3, pv[DIRECT_ALPHA])
    j, stop = search(
        w, sup, n, xs, a, -1, 1.0, 0.0, alpha, pv[GAMMA : GAMMA + 3], pv[DIRECT_RHO : DIRECT_RHO + 3], pv[PSI],
        pv[STATE_ACTION] != 0.0, cand, indexed,
    )  # fmt: skip
    if stop or j == n:
        return -1
    ra = xs.shape[0]
    best = 0
    for k in range(1, a):
        if w[ra + k, j] > w[ra + best, j]:
            best = k
    return best


# ---------------------------------------------------------------------------------------------------- predict


@njit(cache=True, inline="always")
def _predict_plain(w: np.ndarray, n: int, xs: np.ndarray, a: int, out: np.ndarray, term: np.ndarray) -> None:
    """No prediction vigilance: per action, the node of highest choice (first index on ties): the state term
    once for all nodes (into the scratch `term`, >= n + 1 entries), then one pass along each action's row of
    cached action terms. Allocates nothing."""
    s = xs.shape[0]
    _, _, _, ri, rc, rq = _rows(s, a)
    m = n + 1
    _overlap_into(w, xs, m, term)
    inv = w[ri]
    for j in range(m):
        term[j] *= inv[j]
    values = w[rq]
    for k in range(a):
        out[k] = values[_first_max_sum(w[rc + k], term, m)]


@njit(cache=True)
def _predict_exact(
    w: np.ndarray,
    sup: np.ndarray,
    n: int,
    xs: np.ndarray,
    a: int,
    pv: np.ndarray,
    out: np.ndarray,
    cand: np.ndarray,
    indexed: bool,
) -> None:
    """State prediction vigilance 1: per action, the best node in choice order with state match 1 that either
    resonates or stops the search as a perfect mismatch ('state' overwrite: any such node; 'state_action': one
    whose action match is also 1); the uncommitted node always qualifies. The candidates are the nodes whose
    support covers the state's, or `cand` when `indexed` (as for search())."""
    s = xs.shape[0]
    ra, _, rn, ri, rc, rq = _rows(s, a)
    cols = _with_uncommitted(cand, n) if indexed else _covering(w, sup, xs, n)
    if cols.shape[0] == 1:
        for k in range(a):
            out[k] = w[rq, n]
        return
    num_s = _state_overlap_cols(w, xs, cols)
    sum_s = num_s[cols.shape[0] - 1]
    state_action = pv[STATE_ACTION] != 0.0
    rho_a, rho_r = pv[RHO_PREDICT + 1], pv[RHO_PREDICT + 2]
    for k in range(a):
        best = -1
        best_c = -1.0
        for i in range(cols.shape[0]):
            if num_s[i] < sum_s:
                continue
            j = cols[i]
            if state_action:
                wa = w[ra + k, j]
                if not (wa >= 1.0 or (wa >= rho_a and w[rn + 2, j] / 2.0 >= rho_r)):
                    continue
            cj = w[rc + k, j] + num_s[i] * w[ri, j]
            if cj > best_c:
                best, best_c = j, cj
        out[k] = w[rq, best]


@njit(cache=True)
def _predict_search(w: np.ndarray, n: int, xs: np.ndarray, a: int, pv: np.ndarray, out: np.ndarray) -> None:
    """Per action, the prediction search: A = one-hot a, R = (1, 1), gamma_R = 0 and the prediction vigilances.
    |x ^ w_S| is shared by all actions; only nodes whose state match reaches rho_S are candidates (vigilance
    only rises during a search)."""
    s = xs.shape[0]
    ra, _, rn, _, _, rq = _rows(s, a)
    m = n + 1
    num_all = _state_overlap_all(w, xs, m)
    sum_s = num_all[n]
    rho_s = pv[RHO_PREDICT]
    keep = np.empty(m, np.int64)
    match_s = np.empty(m)
    c = 0
    for j in range(m):
        ms = num_all[j] / sum_s if sum_s > 0 else 1.0
        if ms >= rho_s:
            keep[c] = j
            match_s[c] = ms
            c += 1
    keep = keep[:c]
    match_s = match_s[:c]
    state_choice = np.empty(c)
    reward_fails = np.empty(c, np.bool_)
    exact = np.empty(c, np.bool_)
    for i in range(c):
        j = keep[i]
        state_choice[i] = pv[GAMMA] * num_all[j] / (pv[ALPHA] + w[rn, j])
        reward_fails[i] = w[rn + 2, j] / 2.0 < pv[RHO_PREDICT + 2]
        exact[i] = num_all[j] >= sum_s
    state_action = pv[STATE_ACTION] != 0.0
    choice = np.empty(c)
    fails = np.empty(c, np.bool_)
    perfect = np.empty(c, np.bool_)
    for k in range(a):
        for i in range(c):
            j = keep[i]
            wa = w[ra + k, j]
            choice[i] = state_choice[i] + pv[GAMMA + 1] * wa / (pv[ALPHA + 1] + w[rn + 1, j])
            fails[i] = wa < pv[RHO_PREDICT + 1] or reward_fails[i]
            perfect[i] = exact[i] and (not state_action or wa >= 1.0)
        best, _ = _walk(choice, match_s, fails, perfect, rho_s, pv[PSI])
        out[k] = w[rq, keep[best]]


@njit(cache=True)
def predict(
    w: np.ndarray,
    sup: np.ndarray,
    n: int,
    xs: np.ndarray,
    pv: np.ndarray,
    mode: int,
    out: np.ndarray,
    cand: np.ndarray,
    indexed: bool,
) -> bool:
    """Write Q(xs, a) for every action a < len(out) into out, by the prediction path `mode`; False (and nothing
    written) when xs is not a state of the field (`_is_state`). xs may be strided. `cand` and `indexed`: the
    exact path's candidates, as for search()."""
    a = out.shape[0]
    if not _is_state(w, xs, a):
        return False
    _predict_into(w, sup, n, xs, a, pv, mode, out, cand, indexed)
    return True


@njit(cache=True, _nrt=False)
def predict_plain(w: np.ndarray, n: int, xs: np.ndarray, out: np.ndarray, scratch: np.ndarray) -> bool:
    """predict() on the no-vigilance path, the entry point with the least call overhead: few arguments, and
    compiled without numba's reference counting (`_nrt=False`), so it takes its arrays without a reference-
    counted wrapper each (about 0.1 us less per call) and must not allocate: `scratch` (>= n + 1 entries) holds
    the state term."""
    a = out.shape[0]
    if not _is_state(w, xs, a):
        return False
    _predict_plain(w, n, xs, a, out, scratch)
    return True


@njit(cache=True)
def _predict_into(
    w: np.ndarray,
    sup: np.ndarray,
    n: int,
    xs: np.ndarray,
    a: int,
    pv: np.ndarray,
    mode: int,
    out: np.ndarray,
    cand: np.ndarray,
    indexed: bool,
) -> None:
    if mode == PREDICT_PLAIN:
        _predict_plain(w, n, xs, a, out, np.empty(n + 1))
    elif mode == PREDICT_EXACT:
        _predict_exact(w, sup, n, xs, a, pv, out, cand, indexed)
    else:
        _predict_search(w, n, xs, a, pv, out)


@njit(cache=True)
def predict_many(
    w: np.ndarray, sup: np.ndarray, n: int, xs: np.ndarray, a: int, pv: np.ndarray, mode: int, out: np.ndarray
) -> None:
    """predict() for every row of xs (K, state_dim) into out (K, a), scanning the field for each. The caller
    has checked the rows."""
    no_cand = np.empty(0, np.int64)
    for r in range(xs.shape[0]):
        _predict_into(w, sup, n, xs[r], a, pv, mode, out[r], no_cand, False)


@njit(cache=True)
def read_all(w: np.ndarray, s: int, a: int, n: int) -> float:
    """The sum of every template weight of nodes 0..n, read once each in the field's own order (one row of the
    buffer after the other, one running sum per node): the benchmark's lower bound for an operation that must
    look at the whole field. Only the benchmark compiles it, with numba from `read_all.py_func` (in either mode)."""
    acc = np.zeros(n + 1)
    for k in range(s + a + 2):
        row = w[k]
        for j in range(n + 1):
            acc[j] += row[j]
    total = 0.0
    for j in range(n + 1):
        total += acc[j]
    return total


# ---------------------------------------------------------------------------------------------------- entry points

_F2, _U2, _F1, _I1 = "float64[:, ::1]", "uint64[:, ::1]", "float64[::1]", "int64[::1]"
_FA = "float64[:]"  # any stride: the state of predict, whose caller checks only type, dtype and ndim
SIGNATURES = {
    "in_unit": f"boolean({_F1})",
    "predict": f"boolean({_F2}, {_U2}, int64, {_FA}, {_F1}, int64, {_F1}, {_I1}, boolean)",
    "predict_plain": f"boolean({_F2}, int64, {_FA}, {_F1}, {_F1})",
    "predict_many": f"void({_F2}, {_U2}, int64, {_F2}, int64, {_F1}, int64, {_F2})",
    "learn": f"int64({_F2}, {_U2}, int64, {_F1}, int64, int64, float64, {_F1}, {_I1}, boolean)",
    "direct_access": f"int64({_F2}, {_U2}, int64, {_F1}, int64, {_F1}, {_I1}, boolean)",
    "refresh_all": f"void({_F2}, {_U2}, int64, int64, int64, {_F1})",
    "reset": f"void({_F2}, {_U2}, int64, int64, int64, {_F1})",
    "write_nodes": f"int64({_F2}, {_U2}, int64, int64, int64, {_I1}, {_F2}, {_F1})",
}
"""The entry points Python calls (`Kernels`), with the one signature each is compiled
for; the ahead-of-time module exports exactly these (policy_store/aot.py)."""
READ_ALL_SIGNATURE = f"float64({_F2}, int64, int64, int64)"


class Kernels:
    """The compiled entry points of the kernels, one per function of SIGNATURES.

    Calling an entry point skips numba's per-call type dispatch, so the caller must pass exactly the types of
    the signature: C-contiguous float64 (or uint64 support) arrays and Python ints. CognitiveField does.
    """

    in_unit: Callable[[np.ndarray], bool]
    predict: Callable[..., bool]
    predict_plain: Callable[..., bool]
    predict_many: Callable[..., None]
    learn: Callable[..., int]
    direct_access: Callable[..., int]
    refresh_all: Callable[..., None]
    reset: Callable[..., None]
    write_nodes: Callable[..., int]

    def __init__(self) -> None:
        for name, signature in SIGNATURES.items():
            setattr(self, name, entry_point(globals()[name], signature))


_compiled: Kernels | None = None


def compiled() -> Kernels:
    """The entry points, resolved on the first call in a process: the ahead-of-time module's functions, or
    numba's (compiled, or loaded from its on-disk cache)."""
    global _compiled
    if _compiled is None:
        _compiled = Kernels()
    return _compiled
