"""CognitiveField: the fusion-ART field of TD-FALCON (SPEC §1), in numpy over arrays.

Three input channels (state S, action A, reward R) meet one field of cognitive nodes. Nodes 0..n-1 are
committed; node n is the single uncommitted node (all weights 1). Everything here is pure numpy: no Zenoh,
no randomness, so the in-process runner and the policy-store service compute exactly the same thing.

Inputs are already coded by the domain: a state is a vector in [0, 1] whose analog features arrive
complement-coded and whose bearings arrive one-hot; the field only checks shape and range.
"""

from __future__ import annotations

import hashlib
from typing import Any

import msgpack
import numpy as np

from policy_store.params import FieldParams

SNAPSHOT_FORMAT = "falconet.cognitive_field"
SNAPSHOT_VERSION = 1
_DTYPE = np.float64


class SnapshotError(ValueError):
    """A field snapshot is corrupt, truncated, foreign, or of an unsupported version."""


class CognitiveField:
    """A TD-FALCON cognitive field with state, action and reward channels.

    Args:
        state_dim: length of the (already coded) state vector, >= 1.
        n_actions: number of actions, >= 1; actions are presented one-hot.
        params: FieldParams; the SPEC defaults when None.
        capacity: initial row capacity of the weight arrays (grows by doubling).
    """

    def __init__(self, state_dim: int, n_actions: int, params: FieldParams | None = None, capacity: int = 64) -> None:
        for name, value in (("state_dim", state_dim), ("n_actions", n_actions), ("capacity", capacity)):
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
                raise ValueError(f"{name} must be a positive int, got {value!r}")
        self.state_dim = int(state_dim)
        self.n_actions = int(n_actions)
        self.params = params if params is not None else FieldParams()
        if not isinstance(self.params, FieldParams):
            raise ValueError(f"params must be a FieldParams, got {type(self.params).__name__}")
        self._n = 0
        self._cap = 0
        # Templates are stored channel-major, one column per node: (dim, capacity). Reductions over a channel
        # then add a few long rows (fast) instead of many short ones.
        self._ws = np.empty((self.state_dim, 0), _DTYPE)
        self._wa = np.empty((self.n_actions, 0), _DTYPE)
        self._wr = np.empty((2, 0), _DTYPE)
        self._norm = np.empty((3, 0), _DTYPE)  # |w_S|, |w_A|, |w_R| per node
        self._inv_s = np.empty(0, _DTYPE)  # gamma_S / (alpha_S + |w_S|)
        self._act = np.empty((self.n_actions, 0), _DTYPE)  # gamma_A * w_A / (alpha_A + |w_A|)
        self._q = np.empty(0, _DTYPE)  # value readout per node
        # Support of w_S (which entries are > 0) as bit words, one column per node: w_S >= x needs
        # support(x) within support(w_S), so searches with state vigilance 1 score only those nodes.
        self._words = (self.state_dim + 63) // 64
        self._support = np.empty((self._words, 0), np.uint64)
        self._bit = np.uint64(1) << np.arange(64, dtype=np.uint64)
        self._grow(int(capacity))
        self._reset_row(0)
        self._eye = np.eye(self.n_actions, dtype=_DTYPE)

    # ------------------------------------------------------------------ public API

    @property
    def n_nodes(self) -> int:
        """Number of committed cognitive nodes."""
        return self._n

    def predict(self, state: np.ndarray) -> np.ndarray:
        """Q(state, a) for every action a, shape (n_actions,), values in [0, 1] (SPEC §1 step 1).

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

    def predict_many(self, states: np.ndarray) -> np.ndarray:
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

        With rho_S = 1 match tracking cannot raise the vigilance further, so the search (SPEC §1) ends on the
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

    def learn(self, state: np.ndarray, action: int, q: float) -> int:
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
                (1 - b) * wr + b * np.minimum(xr, wr),
            )
        return j

    def direct_access(self, state: np.ndarray) -> int | None:
        """Direct code access (SPEC §1): one search with A = all ones and R = (1, 0).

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

    def templates(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Copies of the committed nodes' templates: (w_S (n, state_dim), w_A (n, n_actions), w_R (n, 2))."""
        n = self._n
        return self._ws[:, :n].T.copy(), self._wa[:, :n].T.copy(), self._wr[:, :n].T.copy()

    def node_values(self) -> np.ndarray:
        """Value readout of every committed node, shape (n_nodes,)."""
        return self._q[: self._n].copy()

    # ------------------------------------------------------------------ snapshot

    def to_bytes(self) -> bytes:
        """A msgpack snapshot with format name, version and a SHA-256 checksum of the payload."""
        n = self._n
        return seal(
            SNAPSHOT_FORMAT,
            SNAPSHOT_VERSION,
            {
                "state_dim": self.state_dim,
                "n_actions": self.n_actions,
                "n_nodes": n,
                "params": self.params.to_dict(),
                "dtype": "<f8",
                "w_state": np.ascontiguousarray(self._ws[:, :n].T, "<f8").tobytes(),
                "w_action": np.ascontiguousarray(self._wa[:, :n].T, "<f8").tobytes(),
                "w_reward": np.ascontiguousarray(self._wr[:, :n].T, "<f8").tobytes(),
            },
        )

    @classmethod
    def from_bytes(cls, blob: bytes) -> CognitiveField:
        """Rebuild a field from to_bytes(); raises SnapshotError naming what is wrong."""
        if not isinstance(blob, (bytes, bytearray, memoryview)):
            raise SnapshotError(f"snapshot must be bytes, got {type(blob).__name__}")
        body = unseal(bytes(blob), SNAPSHOT_FORMAT, SNAPSHOT_VERSION, "snapshot", "falconet field snapshot")
        try:
            s, a, n = int(body["state_dim"]), int(body["n_actions"]), int(body["n_nodes"])
            if s < 1 or a < 1 or n < 0:
                raise ValueError(f"impossible sizes state_dim={s}, n_actions={a}, n_nodes={n}")
            params = FieldParams.from_dict(body["params"])
            ws = np.frombuffer(body["w_state"], "<f8").reshape(n, s)
            wa = np.frombuffer(body["w_action"], "<f8").reshape(n, a)
            wr = np.frombuffer(body["w_reward"], "<f8").reshape(n, 2)
        except (KeyError, TypeError, ValueError) as exc:
            raise SnapshotError(f"snapshot payload is malformed: {exc}") from exc
        for name, w in (("w_state", ws), ("w_action", wa), ("w_reward", wr)):
            if not (np.all(np.isfinite(w)) and np.all((w >= 0) & (w <= 1))):
                raise SnapshotError(f"snapshot {name} holds values outside [0, 1]")
        field = cls(s, a, params, capacity=max(64, 2 * (n + 1)))
        field._ws[:, :n], field._wa[:, :n], field._wr[:, :n] = ws.T, wa.T, wr.T
        field._n = n
        field._refresh_rows(slice(0, n))
        field._reset_row(n)
        return field

    # ------------------------------------------------------------------ internals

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
        """Resonance search with match tracking on the state channel (SPEC §1, field dynamics).

        Candidates are visited in choice order (first index on ties). Only events matter (a resonance, a
        perfect-state-match stop, a vigilance raise), so the walk jumps from one event to the next with one
        masked argmax each: no sort and no Python loop over nodes.
        Returns (winner, perfect_mismatch). The uncommitted node always resonates, so the walk ends.
        `action` says that xa is one-hot on that action: then |xa ^ w_A| is row w_A[action], read, not reduced.
        With state vigilance 1 only nodes whose support covers the input's can match (`_covering`), so only
        they are scored; match tracking cannot raise a vigilance of 1, so the walk is the same.
        """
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
        prediction vigilances (SPEC §1 cycle step 1). |x ^ w_S| is computed once for all actions, and the walks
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

    def _grow(self, capacity: int) -> None:
        def grown(a: np.ndarray) -> np.ndarray:
            out = np.ones(a.shape[:-1] + (capacity,), _DTYPE)
            out[..., : a.shape[-1]] = a
            return out

        self._ws, self._wa, self._wr = grown(self._ws), grown(self._wa), grown(self._wr)
        self._norm, self._inv_s, self._act, self._q = (
            grown(self._norm),
            grown(self._inv_s),
            grown(self._act),
            grown(self._q),
        )
        support = np.zeros((self._words, capacity), np.uint64)
        support[:, : self._support.shape[1]] = self._support
        self._support = support
        self._cap = capacity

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


def _check_unit(name: str, value: Any) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a number in [0, 1], got {value!r}") from None
    if not 0.0 <= v <= 1.0:  # also rejects NaN
        raise ValueError(f"{name} must be a number in [0, 1], got {value!r}")
    return v


def seal(fmt: str, version: int, body: dict[str, Any]) -> bytes:
    """A msgpack envelope {format, version, sha256, payload} around msgpack(body): the file format of field
    snapshots and of run checkpoints."""
    payload = msgpack.packb(body, use_bin_type=True)
    return msgpack.packb(
        {"format": fmt, "version": version, "sha256": hashlib.sha256(payload).hexdigest(), "payload": payload},
        use_bin_type=True,
    )


def unseal(blob: bytes, fmt: str, version: int, what: str, kind: str) -> Any:
    """The body of a seal() envelope of format `fmt` and version `version`; raises SnapshotError naming what is
    wrong (`what`: the noun in messages, e.g. "snapshot"; `kind`: what a foreign file is not)."""
    envelope = _unpack(blob, f"{what} envelope")
    if not isinstance(envelope, dict) or envelope.get("format") != fmt:
        raise SnapshotError(f"not a {kind} (expected format {fmt!r})")
    if envelope.get("version") != version:
        raise SnapshotError(
            f"unsupported {what} version {envelope.get('version')!r} (this build reads version {version})"
        )
    payload = envelope.get("payload")
    if not isinstance(payload, bytes) or hashlib.sha256(payload).hexdigest() != envelope.get("sha256"):
        raise SnapshotError("checksum mismatch, the file is corrupt or truncated")
    return _unpack(payload, f"{what} payload")


def _unpack(blob: bytes, what: str) -> Any:
    try:
        return msgpack.unpackb(blob, raw=False)
    except Exception as exc:  # msgpack raises several unrelated types on garbage
        raise SnapshotError(f"{what} is corrupt or truncated: not valid msgpack ({type(exc).__name__}: {exc})") from exc
