"""The numpy implementation of the cognitive field, kept as the reference the compiled kernels are tested against.

`NumpyField` is a CognitiveField (same buffer, snapshots and validation) whose prediction, search and learning
run as whole-array numpy operations: masked argmaxes that jump from one search event to the next instead of
loops over nodes. tests/test_field.py checks that both give the same winners, node counts and values, and
`falconet bench engine --reference` times both in one run (docs/kernels.md).
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from policy_store.field import _DTYPE, CognitiveField, _check_unit
from policy_store.params import FieldParams


class NumpyField(CognitiveField):
    """A CognitiveField computed with numpy instead of the compiled kernels (the reference implementation)."""

    def __init__(self, state_dim: int, n_actions: int, params: FieldParams | None = None, capacity: int = 64) -> None:
        self._bit = np.uint64(1) << np.arange(64, dtype=np.uint64)
        super().__init__(state_dim, n_actions, params, capacity)
        self._eye = np.eye(self.n_actions, dtype=_DTYPE)

    def predict(self, state: ArrayLike) -> np.ndarray:
        """Q(state, a) for every action a, shape (n_actions,), values in [0, 1].

        With zero prediction vigilance (the default) this is one pass over the field: the state term of the
        choice is shared by all actions, so the winners of all actions come from one (N, n_actions) argmax.
        A state prediction vigilance of 1 is also one pass (`_vigilant_winners`); other nonzero prediction
        vigilances run one resonance search per action (`_predict_search`), sharing the state term.
        """
        xs = self._check_state(state)
        p = self.params
        if not any(p.rho_predict):
            m = self._n + 1
            state_term = np.minimum(self._ws[:, :m], xs[:, None]).sum(axis=0)
            state_term *= self._inv_s[:m]
            return self._q[(self._act[:, :m] + state_term).argmax(axis=1)]
        if p.rho_predict[0] >= 1.0:
            return self.predict_many(xs[None, :])[0]
        return self._q[self._predict_search(xs)]

    def predict_many(self, states: ArrayLike) -> np.ndarray:
        """predict() for a batch of states (K, state_dim) in one pass over the field; returns (K, n_actions).

        With a nonzero prediction vigilance below 1 on the state channel the states are predicted one by one.
        """
        xs = np.asarray(states, dtype=_DTYPE)
        if xs.ndim != 2:
            raise ValueError(f"states must have shape (K, {self.state_dim}), got {xs.shape}")
        for row in xs:
            self._check_state(row)
        rho = self.params.rho_predict
        if any(rho) and rho[0] < 1.0:
            return np.stack([self.predict(x) for x in xs]) if len(xs) else np.empty((0, self.n_actions))
        if any(rho):
            return (
                np.stack([self._q[self._vigilant_winners(x)] for x in xs]) if len(xs) else np.empty((0, self.n_actions))
            )
        m = self._n + 1
        num_s = np.minimum(self._ws[None, :, :m], xs[:, :, None]).sum(axis=1)  # (K, m)
        choice = self._act[None, :, :m] + (num_s * self._inv_s[:m])[:, None, :]  # (K, A, m)
        return self._q[choice.argmax(axis=2)]

    def _vigilant_winners(self, xs: np.ndarray) -> np.ndarray:
        """The node where a prediction search with state vigilance 1 ends, per action: (A,) node indices.

        With rho_S = 1 match tracking cannot raise the vigilance further, so the search ends on the
        best node in choice order whose state match is 1 and that either resonates (action match >= rho_A and
        reward match >= rho_R for R = (1, 1)) or stops the search as a perfect mismatch ('state' overwrite: any
        such node; 'state_action': one whose action match is also 1). The uncommitted node always qualifies.
        Only the nodes whose support covers the state's are scored (`_covering`).
        """
        p = self.params
        cols = self._covering(xs)
        if len(cols) == 1:  # only the uncommitted node
            return np.full(self.n_actions, self._n, np.intp)
        num_s = np.minimum(self._ws[:, cols], xs[:, None]).sum(axis=0)
        exact = num_s >= num_s[-1]  # state match 1; the last is uncommitted
        cand, num_s = cols[exact], num_s[exact]
        wa = self._wa[:, cand]  # (A, c)
        choice = self._act[:, cand] + num_s * self._inv_s[cand]
        if p.overwrite == "state_action":
            resonates = (wa >= p.rho_predict[1]) & (self._norm[2, cand] / 2.0 >= p.rho_predict[2])
            choice = np.where(resonates | (wa >= 1.0), choice, -1.0)
        return cand[choice.argmax(axis=1)]

    def learn(self, state: ArrayLike, action: int, q: float) -> int:
        """Present (state, one-hot action, (q, 1-q)) with the learning vigilances and learn.

        Returns the index of the node that learned: a committed node that resonated, a node overwritten on a
        perfect state match, or the newly committed node (then n_nodes grows by one).
        """
        xs = self._check_state(state)
        a = self._check_action(action)
        q = _check_unit("q", q)
        p = self.params
        xa = self._eye[a]
        xr = np.array([q, 1.0 - q], _DTYPE)
        j, perfect_mismatch = self._search(xs, xa, xr, p.alpha, p.gamma, p.rho, action=a)
        if perfect_mismatch:
            self._set_row(j, xs, xa, xr)
        elif j == self._n:
            self._commit(xs, xa, xr)
        else:
            b = p.beta
            ws, wa, wr = self._ws[:, j], self._wa[:, j], self._wr[:, j]
            self._set_row(
                j,
                (1 - b) * ws + b * np.minimum(xs, ws),
                (1 - b) * wa + b * np.minimum(xa, wa),
                (1 - b) * wr + b * (xr if p.value_learning == "move" else np.minimum(xr, wr)),
            )
        return j

    def direct_access(self, state: ArrayLike) -> int | None:
        """Direct code access: one search with A = all ones and R = (1, 0).

        Returns the argmax of the winner's action template, or None when the search ends on the uncommitted
        node or on a perfect state mismatch ("no idea": the caller acts at random).
        """
        xs = self._check_state(state)
        p = self.params
        alpha = (p.direct_alpha,) * 3
        j, perfect_mismatch = self._search(
            xs, np.ones(self.n_actions, _DTYPE), np.array([1.0, 0.0]), alpha, p.gamma, p.direct_rho
        )
        if perfect_mismatch or j == self._n:
            return None
        return int(np.argmax(self._wa[:, j]))

    def _search(
        self,
        xs: np.ndarray,
        xa: np.ndarray,
        xr: np.ndarray,
        alpha: tuple[float, float, float],
        gamma: tuple[float, float, float],
        rho: tuple[float, float, float],
        action: int | None = None,
    ) -> tuple[int, bool]:
        """Resonance search with match tracking on the state channel (docs/model.md, field dynamics).

        Candidates are visited in choice order (first index on ties). Only events matter (a resonance, a
        perfect-state-match stop, a vigilance raise), so the walk jumps from one event to the next with one
        masked argmax each: no sort and no Python loop over nodes.
        Returns (winner, perfect_mismatch). The uncommitted node always resonates, so the walk ends.
        `action` says that xa is one-hot on that action: then |xa ^ w_A| is row w_A[action], read, not reduced.
        With state vigilance 1 only nodes whose support covers the input's can match (`_covering`), so only
        they are scored; match tracking cannot raise a vigilance of 1, so the walk is the same.
        """
        cols: np.ndarray | slice
        if rho[0] >= 1.0:
            cols = self._covering(xs)
            if len(cols) == 1:
                return self._n, False  # only the uncommitted node: it resonates
        else:
            cols = slice(0, self._n + 1)
        ws, wa, wr, norm = self._ws[:, cols], self._wa[:, cols], self._wr[:, cols], self._norm[:, cols]
        m = ws.shape[1]
        num_s = np.minimum(ws, xs[:, None]).sum(axis=0)
        num_a = wa[action] if action is not None else np.minimum(wa, xa[:, None]).sum(axis=0)
        num_r = np.minimum(wr, xr[:, None]).sum(axis=0)
        choice = (
            gamma[0] * num_s / (alpha[0] + norm[0])
            + gamma[1] * num_a / (alpha[1] + norm[1])
            + gamma[2] * num_r / (alpha[2] + norm[2])
        )
        # |x| per channel from the uncommitted node's column (all ones: |x ^ 1| = |x|), reduced exactly like the
        # other columns, so a node with w >= x matches exactly 1, the uncommitted node included.
        sum_s, sum_a, sum_r = num_s[-1], num_a[-1], num_r[-1]
        match_s = num_s / sum_s if sum_s > 0 else np.ones(m)
        match_a = num_a / sum_a if sum_a > 0 else np.ones(m)
        fails_other = (match_a < rho[1]) | ((num_r / sum_r if sum_r > 0 else 1.0) < rho[2])
        perfect = num_s >= sum_s
        if self.params.overwrite == "state_action":
            perfect &= match_a >= 1.0
        k, perfect_mismatch = self._walk(choice, match_s, fails_other, perfect, rho[0])
        return (int(cols[k]) if isinstance(cols, np.ndarray) else k), perfect_mismatch

    def _covering(self, xs: np.ndarray) -> np.ndarray:
        """Indices (ascending, the uncommitted node last) of the nodes whose w_S is > 0 wherever xs is: the only
        ones that can have state match 1 (w_S >= xs)."""
        need = self._support_of(xs[:, None])  # (words, 1)
        have = self._support[:, : self._n + 1]
        return np.flatnonzero(((have & need) == need).all(axis=0))

    def _support_of(self, w: np.ndarray) -> np.ndarray:
        """Bit words of the entries > 0 of each column of w (state_dim, r): (words, r) uint64."""
        out = np.zeros((self._words, w.shape[1]), np.uint64)
        for k in range(self._words):
            bits = w[64 * k : 64 * (k + 1)] > 0
            out[k] = (bits * self._bit[: len(bits), None]).sum(axis=0, dtype=np.uint64)
        return out

    def _predict_search(self, xs: np.ndarray) -> np.ndarray:
        """Per action, the node where the prediction search ends: A = one-hot a, R = (1, 1), gamma_R = 0 and the
        prediction vigilances. |x ^ w_S| is computed once for all actions, and the walks
        visit only the nodes whose state match reaches rho_S (vigilance only rises during a search, so no other
        node can be an event). (A,) node indices."""
        p = self.params
        m = self._n + 1
        num_s = np.minimum(self._ws[:, :m], xs[:, None]).sum(axis=0)
        sum_s = num_s[-1]
        match_s = num_s / sum_s if sum_s > 0 else np.ones(m)
        keep = np.flatnonzero(match_s >= p.rho_predict[0])  # ascending; the uncommitted node last
        num_s, match_s, norm = num_s[keep], match_s[keep], self._norm[:, keep]
        state_choice = p.gamma[0] * num_s / (p.alpha[0] + norm[0])
        reward_fails = norm[2] / 2.0 < p.rho_predict[2]  # R = (1, 1): |x ^ w_R| = |w_R|, |x| = 2
        wa = self._wa[:, keep]  # (A, c); one-hot A: |x ^ w_A| = w_A[a], |x| = 1
        choice = state_choice[None, :] + p.gamma[1] * wa / (p.alpha[1] + norm[1])
        fails_other = (wa < p.rho_predict[1]) | reward_fails[None, :]
        perfect = np.broadcast_to(num_s >= sum_s, wa.shape)
        if p.overwrite == "state_action":
            perfect = perfect & (wa >= 1.0)
        return keep[self._walk_all(choice, match_s, fails_other, perfect, p.rho_predict[0])]

    def _walk_all(
        self, choice: np.ndarray, match_s: np.ndarray, fails_other: np.ndarray, perfect: np.ndarray, rho_s: float
    ) -> np.ndarray:
        """`_walk` for every action at once: choice, fails_other and perfect are (A, c), match_s is (c,); each
        row walks on its own vigilance until it resonates or stops. Returns the (A,) winners."""
        n_rows, c = choice.shape
        stops = ~fails_other | perfect
        rho = np.full(n_rows, rho_s)
        unvisited = np.ones((n_rows, c), bool)
        winners = np.full(n_rows, -1, np.intp)
        rows = np.arange(n_rows)
        index = np.arange(c)
        while rows.size:
            r = rho[rows, None]
            events = (match_s >= r) & (stops[rows] | (match_s > r)) & unvisited[rows]
            ch = choice[rows]
            k = np.argmax(np.where(events, ch, -1.0), axis=1)
            ends = ~fails_other[rows, k] | perfect[rows, k]
            winners[rows[ends]] = k[ends]
            go, k = rows[~ends], k[~ends]  # match tracking for the others
            rho[go] = np.minimum(match_s[k] + self.params.psi, 1.0)
            ck = choice[go, k][:, None]
            unvisited[go] &= (choice[go] < ck) | ((choice[go] == ck) & (index > k[:, None]))
            rows = go
        return winners

    def _walk(
        self, choice: np.ndarray, match_s: np.ndarray, fails_other: np.ndarray, perfect: np.ndarray, rho_s: float
    ) -> tuple[int, bool]:
        """The visit in choice order of `_search`, given per node its choice, state match, whether it fails
        another channel's vigilance, and whether a failure stops the search (perfect match)."""
        m = len(choice)
        stops = ~fails_other | perfect  # reaching one of these ends the search (if its state match passes)
        unvisited = None
        while True:
            # The next event in choice order (first index on ties) is the best candidate that either ends the
            # search or raises the vigilance; candidates in between fail silently and need no visit.
            events = (match_s >= rho_s) & (stops | (match_s > rho_s))
            if unvisited is not None:
                events &= unvisited
            k = int(np.argmax(np.where(events, choice, -1.0)))
            if not fails_other[k]:
                return k, False  # resonance
            if perfect[k]:
                return k, True  # fails with state match exactly 1: stop, overwrite
            rho_s = min(match_s[k] + self.params.psi, 1.0)  # match tracking
            after = (choice < choice[k]) | ((choice == choice[k]) & (np.arange(m) > k))
            unvisited = after if unvisited is None else unvisited & after

    def _commit(self, xs: np.ndarray, xa: np.ndarray, xr: np.ndarray) -> None:
        if self._n + 2 > self._cap:
            self._grow(2 * self._cap)
        self._set_row(self._n, xs, xa, xr)
        self._n += 1
        self._reset_row(self._n)

    def _set_row(self, j: int, ws: np.ndarray, wa: np.ndarray, wr: np.ndarray) -> None:
        self._ws[:, j], self._wa[:, j], self._wr[:, j] = ws, wa, wr
        self._refresh_rows(slice(j, j + 1))

    def _reset_row(self, j: int) -> None:
        """Make row j the uncommitted node: all weights 1, value initial_q."""
        self._ws[:, j], self._wa[:, j], self._wr[:, j] = 1.0, 1.0, 1.0
        self._refresh_rows(slice(j, j + 1))
        self._q[j] = self.params.initial_q

    def _refresh_rows(self, rows: slice) -> None:
        """Recompute the cached norms, choice denominators, action terms and readouts of some rows."""
        p = self.params
        # Each node's sums are taken over a contiguous row, so they do not depend on how many rows are refreshed
        # together: a field rebuilt by from_bytes holds bit for bit the sums that learn computed one by one.
        self._norm[0, rows] = np.ascontiguousarray(self._ws[:, rows].T).sum(axis=1)
        self._norm[1, rows] = np.ascontiguousarray(self._wa[:, rows].T).sum(axis=1)
        self._norm[2, rows] = np.ascontiguousarray(self._wr[:, rows].T).sum(axis=1)
        self._inv_s[rows] = p.gamma[0] / (p.alpha[0] + self._norm[0, rows])
        self._act[:, rows] = p.gamma[1] * self._wa[:, rows] / (p.alpha[1] + self._norm[1, rows])
        wr = self._wr[:, rows]
        self._q[rows] = wr[0] if p.readout == "lower" else (wr[0] + 1.0 - wr[1]) / 2.0
        self._support[:, rows] = self._support_of(self._ws[:, rows])

    def _check_state(self, state: Any) -> np.ndarray:
        x = np.asarray(state, dtype=_DTYPE)
        if x.shape != (self.state_dim,):
            raise ValueError(f"state must have shape ({self.state_dim},), got {x.shape}")
        lo, hi = x.min(), x.max()
        if not (lo >= 0.0 and hi <= 1.0):
            if np.isnan(x).any():
                raise ValueError(f"state contains NaN at index {int(np.flatnonzero(np.isnan(x))[0])}")
            bad = int(np.flatnonzero((x < 0) | (x > 1))[0])
            raise ValueError(f"state values must lie in [0, 1]; index {bad} is {float(x[bad])}")
        return x

    def _check_action(self, action: Any) -> int:
        if isinstance(action, bool) or not isinstance(action, (int, np.integer)):
            raise ValueError(f"action must be an int, got {type(action).__name__} {action!r}")
        if not 0 <= action < self.n_actions:
            raise ValueError(f"action {action} out of range [0, {self.n_actions})")
        return int(action)
