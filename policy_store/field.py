"""CognitiveField: the fusion-ART field of TD-FALCON over channel-major arrays, run by compiled kernels.

Three input channels (state S, action A, reward R) meet one field of cognitive nodes. Nodes 0..n-1 are
committed; node n is the single uncommitted node (all weights 1). The field keeps its weights in one float64
buffer, one column per node, and runs prediction, resonance search and learning as compiled loops over it
(policy_store/kernels.py); no Zenoh, no randomness, so the in-process runner and the policy-store service
compute exactly the same thing. docs/model.md gives the equations, docs/kernels.md the loops.

Inputs are already coded by the domain: a state is a vector in [0, 1] whose analog features arrive
complement-coded and whose bearings arrive one-hot; the field only checks shape and range.
"""

from __future__ import annotations

import hashlib
from typing import Any, NoReturn

import msgpack
import numpy as np
from numpy.typing import ArrayLike

from policy_store import kernels
from policy_store.exact_index import ExactStateIndex
from policy_store.params import FieldParams

SNAPSHOT_FORMAT = "falconet.cognitive_field"
SNAPSHOT_VERSION = 1
_DTYPE = np.float64
_DTYPE_OBJ = np.dtype(_DTYPE)
_F64_SCALAR = np.float64
_NDARRAY, _EMPTY = np.ndarray, np.empty  # one global look-up each in predict instead of two
_NO_CANDIDATES = np.empty(0, np.int64)


class SnapshotError(ValueError):
    """A field snapshot is corrupt, truncated, foreign, or of an unsupported version."""


class CognitiveField:
    """A TD-FALCON cognitive field with state, action and reward channels.

    Args:
        state_dim: length of the (already coded) state vector, >= 1.
        n_actions: number of actions, >= 1; actions are presented one-hot.
        params: FieldParams; the defaults when None.
        capacity: initial node capacity of the weight buffer (grows by doubling).

    The parameters are read once, at construction (the kernels get them as a vector, and the cached per-node
    rows depend on them): a field keeps the params it was built with.
    """

    def __init__(self, state_dim: int, n_actions: int, params: FieldParams | None = None, capacity: int = 64) -> None:
        for name, value in (("state_dim", state_dim), ("n_actions", n_actions), ("capacity", capacity)):
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
                raise ValueError(f"{name} must be a positive int, got {value!r}")
        self.state_dim = int(state_dim)
        self._shape = (self.state_dim,)
        self.n_actions = int(n_actions)
        self.params = params if params is not None else FieldParams()
        if not isinstance(self.params, FieldParams):
            raise ValueError(f"params must be a FieldParams, got {type(self.params).__name__}")
        self._pv = kernels.param_vector(self.params)
        self._mode = kernels.predict_mode(self.params)
        self._plain = self._mode == kernels.PREDICT_PLAIN
        self._bind_kernels()
        self._layout = kernels.Layout(self.state_dim, self.n_actions)
        self._n = 0
        self._cap = 0
        # One buffer (rows, capacity), one column per node: the templates w_S, w_A, w_R, then per node the norms
        # |w_S|, |w_A|, |w_R|, gamma_S / (alpha_S + |w_S|), the action terms gamma_A w_A / (alpha_A + |w_A|)
        # and the value readout. Reductions over a channel then add a few long rows instead of many short ones.
        self._w = np.empty((self._layout.rows, 0), _DTYPE)
        # Support of w_S (which entries are > 0) as bit words, one column per node: w_S >= x needs
        # support(x) within support(w_S), so searches with state vigilance 1 score only those nodes.
        self._words = (self.state_dim + 63) // 64
        self._support = np.empty((self._words, 0), np.uint64)
        # Searches with state vigilance 1 take their candidates from an exact-state index (docs/kernels.md,
        # "The exact-state index"): which of predict, learn and direct access do, and the index if any does.
        p = self.params
        self._indexed_predict = self._mode == kernels.PREDICT_EXACT
        self._indexed_learn = p.rho[0] >= 1.0
        self._indexed_direct = p.direct_rho[0] >= 1.0
        uses_index = self._indexed_predict or self._indexed_learn or self._indexed_direct
        self._index = ExactStateIndex(self.state_dim) if uses_index else None
        self._grow(int(capacity))
        self._reset_row(0)

    # ------------------------------------------------------------------ public API

    @property
    def n_nodes(self) -> int:
        """Number of committed cognitive nodes."""
        return self._n

    def predict(self, state: ArrayLike) -> np.ndarray:
        """Q(state, a) for every action a, shape (n_actions,), values in [0, 1].

        With zero prediction vigilance (the default) this is one pass over the field: the state term of the
        choice is shared by all actions, and each action takes its node of highest choice. A state prediction
        vigilance of 1 scores only the nodes whose support covers the state's. Other nonzero prediction
        vigilances run one resonance search per action, sharing the state term.
        """
        # The usual case, a float64 vector, goes straight to the kernels, which check its length and range
        # (and take any stride); anything else is converted and checked first. A float64 dtype need not be numpy's
        # own instance (arrays made by numba kernels, the worlds' observations, carry an equal copy): `is`, then ==.
        if (
            type(state) is not _NDARRAY
            or state.ndim != 1
            or (state.dtype is not _DTYPE_OBJ and state.dtype != _DTYPE_OBJ)
        ):
            state = self._state(state)
        out = _EMPTY(self.n_actions)
        if self._plain:
            ok = self._predict_plain(self._w, self._n, state, out, self._scratch)
        else:
            cand = self._index.candidates(state.tobytes()) if self._indexed_predict else None  # type: ignore[union-attr]
            indexed = cand is not None
            ok = self._predict(
                self._w, self._support, self._n, state, self._pv, self._mode, out,
                cand if indexed else _NO_CANDIDATES, indexed,
            )  # fmt: skip
        if ok:
            return out
        _raise_bad_state(self._state(state))

    def predict_many(self, states: ArrayLike) -> np.ndarray:
        """predict() for a batch of states (K, state_dim); returns (K, n_actions)."""
        xs = np.asarray(states, dtype=_DTYPE)
        if xs.ndim != 2:
            raise ValueError(f"states must have shape (K, {self.state_dim}), got {xs.shape}")
        if len(xs) == 0:
            return np.empty((0, self.n_actions))
        xs = np.ascontiguousarray(xs)
        if xs.shape[1] != self.state_dim or not self._k.in_unit(xs.ravel()):
            for row in xs:
                _check_state(row, self.state_dim)
        out = np.empty((len(xs), self.n_actions))
        self._k.predict_many(self._w, self._support, self._n, xs, self.n_actions, self._pv, self._mode, out)
        return out

    def learn(self, state: ArrayLike, action: int, q: float) -> int:
        """Present (state, one-hot action, (q, 1-q)) with the learning vigilances and learn.

        Returns the index of the node that learned: a committed node that resonated, a node overwritten on a
        perfect state match, or the newly committed node (then n_nodes grows by one).
        """
        # The usual case (a C-contiguous float64 vector of the right length, an int action in range and a float
        # or numpy float64 q in [0, 1]) skips the converting checks; anything else takes them (the kernel checks
        # the state's range).
        if (
            type(state) is _NDARRAY
            and (state.dtype is _DTYPE_OBJ or state.dtype == _DTYPE_OBJ)  # see predict
            and state.shape == self._shape
            and state.flags.c_contiguous
            and type(action) is int
            and 0 <= action < self.n_actions
            and (type(q) is float or type(q) is _F64_SCALAR)
            and 0.0 <= q <= 1.0
        ):
            xs, a, value = state, action, q
        else:
            xs = self._state(state)
            try:
                a = _check_action(action, self.n_actions)
                value = _check_unit("q", q)
            except ValueError:
                _check_state(xs, self.state_dim)  # a bad state is reported first
                raise
        if self._n + 2 > self._cap:
            self._grow(2 * self._cap)
        index = self._index
        cand = index.candidates(xs.tobytes()) if self._indexed_learn else None  # type: ignore[union-attr]
        indexed = cand is not None
        j = self._learn(
            self._w, self._support, self._n, xs, self.n_actions, a, value, self._pv,
            cand if indexed else _NO_CANDIDATES, indexed,
        )  # fmt: skip
        if j < 0:
            _raise_bad_state(xs)
        if j == self._n:
            self._n += 1
            if index is not None:
                index.add(j, xs)  # the new node's w_S is xs, bit for bit
        elif index is not None:
            index.move(j, self._ws[:, j])
        return int(j)

    def direct_access(self, state: ArrayLike) -> int | None:
        """Direct code access: one search with A = all ones and R = (1, 0).

        Returns the argmax of the winner's action template, or None when the search ends on the uncommitted
        node or on a perfect state mismatch ("no idea": the caller acts at random).
        """
        xs = self._state(state)
        cand = self._candidates(xs) if self._indexed_direct else None
        indexed = cand is not None
        best = self._k.direct_access(
            self._w, self._support, self._n, xs, self.n_actions, self._pv,
            cand if indexed else _NO_CANDIDATES, indexed,
        )  # fmt: skip
        if best == -2:
            _raise_bad_state(xs)
        return None if best < 0 else int(best)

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
        field._k.refresh_all(field._w, field._support, s, a, n, field._pv)
        field._reset_row(n)
        if field._index is not None:
            for j in range(n):
                field._index.add(j, field._ws[:, j])
        return field

    # ------------------------------------------------------------------ internals

    def _state(self, state: Any) -> np.ndarray:
        """The state as a C-contiguous float64 vector of the right shape (the range is checked by the kernels,
        which report a bad one by their return value)."""
        if type(state) is np.ndarray and _is_f64(state.dtype) and state.shape == self._shape:
            if state.flags.c_contiguous:
                return state  # the usual case, without asarray's argument handling
        x = np.asarray(state, dtype=_DTYPE)
        if x.shape != (self.state_dim,):
            raise ValueError(f"state must have shape ({self.state_dim},), got {x.shape}")
        return x if x.flags.c_contiguous else np.ascontiguousarray(x)

    def _candidates(self, xs: np.ndarray) -> np.ndarray | None:
        """The exact-state index's committed candidates for state xs, or None (the kernels then scan)."""
        assert self._index is not None
        return self._index.candidates(xs.tobytes())

    def _reset_row(self, j: int) -> None:
        """Make column j the uncommitted node: all weights 1, value initial_q."""
        self._k.reset(self._w, self._support, self.state_dim, self.n_actions, j, self._pv)

    def _grow(self, capacity: int) -> None:
        """Give the buffers room for `capacity` nodes and point the channel views at the new buffer."""
        w = np.ones((self._layout.rows, capacity), _DTYPE)
        w[:, : self._cap] = self._w
        support = np.zeros((self._words, capacity), np.uint64)
        support[:, : self._cap] = self._support
        self._w, self._support, self._cap = w, support, capacity
        self._scratch = np.empty(capacity)  # the kernels' per-node working row (predict_plain)
        self._bind_views()

    def _bind_kernels(self) -> None:
        """The process's compiled kernels, and the two entry points of every step bound once."""
        self._k = kernels.compiled()
        self._predict_plain, self._predict, self._learn = self._k.predict_plain, self._k.predict, self._k.learn

    def _bind_views(self) -> None:
        """Point the per-channel views at the buffer."""
        lay, w = self._layout, self._w
        self._ws, self._wa, self._wr, self._norm = w[lay.ws], w[lay.wa], w[lay.wr], w[lay.norm]
        self._inv_s, self._act, self._q = w[lay.inv_s], w[lay.act], w[lay.q]

    _VIEWS = ("_ws", "_wa", "_wr", "_norm", "_inv_s", "_act", "_q")
    _KERNELS = ("_k", "_predict_plain", "_predict", "_learn")

    def __getstate__(self) -> dict[str, Any]:
        """Pickle and deepcopy state: the buffers, without the views into them and the compiled entry points."""
        return {k: v for k, v in self.__dict__.items() if k not in self._KERNELS and k not in self._VIEWS}

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)
        self._bind_kernels()
        self._bind_views()

    # ------------------------------------------------------------------ one node's row (replicas)

    def node_weights(self, j: int) -> np.ndarray:
        """A copy of node j's templates w_S, w_A, w_R as one vector (state_dim + n_actions + 2), j <= n_nodes."""
        if not 0 <= j <= self._n:
            raise ValueError(f"node {j} out of range [0, {self._n}]")
        return self._w[: self.state_dim + self.n_actions + 2, j].copy()

    def set_node(self, j: int, weights: np.ndarray) -> None:
        """Give node j (j <= n_nodes) the templates `weights` (as node_weights returns them) and recompute its
        cached rows; j == n_nodes commits it as a new node, as learn() does (docs/distributed.md, "Replicas")."""
        self.set_nodes([j], [weights])

    def set_nodes(self, nodes: ArrayLike, weights: ArrayLike) -> None:
        """set_node for each (node, weights) pair in order (a replica's delta: K indices and K rows of weights),
        as one compiled call after one range check of all the weights; a ValueError leaves the field unchanged."""
        width = self.state_dim + self.n_actions + 2
        idx = np.ascontiguousarray(nodes, np.int64).reshape(-1)
        w = np.ascontiguousarray(weights, _DTYPE) if len(idx) else np.empty((0, width))
        if w.shape != (len(idx), width) or not self._k.in_unit(w.ravel()):  # NaN fails too
            raise ValueError(f"node weights must be {width} values in [0, 1] each, got shape {w.shape}")
        if self._n + len(idx) + 1 > self._cap:
            self._grow(max(2 * self._cap, self._n + len(idx) + 1))
        n = self._k.write_nodes(self._w, self._support, self.state_dim, self.n_actions, self._n, idx, w, self._pv)
        if n < 0:
            n = self._n
            for j in idx.tolist():
                if not 0 <= j <= n:
                    raise ValueError(f"node {j} out of range [0, {n}]")
                n += j == n
        if self._index is not None:
            self._index.write(idx, w[:, : self.state_dim])
        self._n = n


def _is_f64(dtype: np.dtype) -> bool:
    """Whether `dtype` is native float64: numpy's own instance (the usual case, one identity test) or an equal one."""
    return dtype is _DTYPE_OBJ or dtype == _DTYPE_OBJ


def _check_state(x: np.ndarray, state_dim: int) -> np.ndarray:
    if x.shape != (state_dim,):
        raise ValueError(f"state must have shape ({state_dim},), got {x.shape}")
    lo, hi = x.min(), x.max()
    if not (lo >= 0.0 and hi <= 1.0):
        _raise_bad_state(x)
    return x


def _raise_bad_state(x: np.ndarray) -> NoReturn:
    """Raise the error naming the first entry of x that is NaN or outside [0, 1]."""
    if np.isnan(x).any():
        raise ValueError(f"state contains NaN at index {int(np.flatnonzero(np.isnan(x))[0])}")
    bad = int(np.flatnonzero((x < 0) | (x > 1))[0])
    raise ValueError(f"state values must lie in [0, 1]; index {bad} is {float(x[bad])}")


def _check_action(action: Any, n_actions: int) -> int:
    if isinstance(action, bool) or not isinstance(action, (int, np.integer)):
        raise ValueError(f"action must be an int, got {type(action).__name__} {action!r}")
    if not 0 <= action < n_actions:
        raise ValueError(f"action {action} out of range [0, {n_actions})")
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
