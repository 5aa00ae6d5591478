"""Message codecs: msgpack maps with a protocol version, a kind, and validated fields.

Every payload is a msgpack map ``{"v": PROTOCOL_VERSION, "kind": KIND, ...fields}``. Vectors travel as raw
little-endian bytes: float64 for states and Q vectors, uint8 (0/1) for action masks, each with its length in a
separate field so a truncated vector is caught. Unknown extra fields are ignored (a later minor addition
stays readable); a missing or mistyped field, another kind, another protocol version, or a payload that is not
msgpack raises WireError naming the key and the problem. Receivers log it and drop the message.

Speed. The messages of a step (Obs, Act, PredictRequest, PredictReply, Learn) decode on a fast path: one
msgpack unpack, then plain type and range checks of the values; only a payload that fails one of them takes
the checked path (_Reader), which names the problem. Both paths accept exactly the same payloads.

Protocol version 2: a PredictRequest may carry the agent's learns since its last request ("learns"), which
the store applies, in order, before it predicts (version 1 had no such field, and a version-1 store would
silently drop them, hence the new version).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, ClassVar

import msgpack
import numpy as np

PROTOCOL_VERSION = 2

_F64 = np.dtype("<f8")


class WireError(ValueError):
    """A payload that cannot be accepted: names the key it came on and what is wrong."""

    def __init__(self, key: str, problem: str) -> None:
        super().__init__(f"bad payload on {key}: {problem}")
        self.key = str(key)
        self.problem = problem


def payload_bytes(payload: Any) -> bytes:
    """bytes of a zenoh ZBytes, bytes-like object, or b'' for None."""
    if payload is None:
        return b""
    if isinstance(payload, bytes):
        return payload
    to_bytes = getattr(payload, "to_bytes", None)
    return to_bytes() if callable(to_bytes) else bytes(payload)


def _pack(kind: str, body: dict[str, Any]) -> bytes:
    body["v"], body["kind"] = PROTOCOL_VERSION, kind   # callers pass a fresh dict
    return msgpack.packb(body, use_bin_type=True)


def _fast_map(payload: Any, kind: str) -> dict | None:
    """The decoded map when the envelope is right (a map of this version and kind); None: take the checked
    path, which names the problem."""
    raw = payload if type(payload) is bytes else payload_bytes(payload)
    try:
        data = msgpack.unpackb(raw, raw=False, strict_map_key=True)
    except Exception:
        return None
    if type(data) is dict and data.get("v") == PROTOCOL_VERSION and data.get("kind") == kind:
        return data
    return None


def _fast_f64(v: Any, length: int) -> np.ndarray | None:
    """A writable float64 copy of `length` finite values, or None (the checked path names the problem)."""
    if type(v) is not bytes or len(v) != 8 * length:
        return None
    arr = np.frombuffer(v, _F64)
    try:   # a finite exact sum means every value is finite; else (or on overflow) the exact, slower check
        finite = math.isfinite(math.fsum(arr.tolist()))
    except (OverflowError, ValueError):   # huge values; inf + -inf
        finite = False
    if not finite and not np.isfinite(arr).all():
        return None
    return arr.copy()


def _fast_mask(v: Any, length: int) -> np.ndarray | None:
    if type(v) is not bytes or len(v) != length or v.translate(None, b"\x00\x01"):
        return None
    return np.frombuffer(v, np.bool_).copy()


def _is_int(v: Any, lo: int) -> bool:
    return type(v) is int and v >= lo


def _is_unit(v: Any) -> bool:
    return type(v) is float and 0.0 <= v <= 1.0


def peek_kind(payload: Any, key: str) -> str:
    """The kind of a falconet payload (after the envelope checks), for receivers that accept several kinds."""
    return _Reader.open(payload, key, None).kind


class _Reader:
    """Typed access to the fields of one decoded map; every failure is a WireError naming the field."""

    def __init__(self, data: dict, key: str, kind: str) -> None:
        self.data, self.key, self.kind = data, key, kind

    @classmethod
    def open(cls, payload: Any, key: str, kind: str | None) -> "_Reader":
        key = str(key)
        raw = payload_bytes(payload)
        if not raw:
            raise WireError(key, "empty payload")
        try:
            data = msgpack.unpackb(raw, raw=False, strict_map_key=True)
        except Exception as exc:  # msgpack raises several unrelated types on garbage
            raise WireError(key, f"not valid msgpack ({type(exc).__name__}: {exc})") from None
        if not isinstance(data, dict):
            raise WireError(key, f"foreign payload: a msgpack {type(data).__name__}, not a falconet message map")
        if "v" not in data:
            raise WireError(key, "foreign payload: no protocol version field 'v'")
        if data["v"] != PROTOCOL_VERSION:
            raise WireError(key, f"protocol version {data['v']!r}; this build speaks version {PROTOCOL_VERSION}")
        got = data.get("kind")
        if not isinstance(got, str):
            raise WireError(key, "no message kind field 'kind'")
        if kind is not None and got != kind:
            raise WireError(key, f"expected kind {kind!r}, got {got!r}")
        return cls(data, key, got)

    def _get(self, name: str, optional: bool) -> Any:
        if name not in self.data or (self.data[name] is None and not optional):
            if optional:
                return None
            raise WireError(self.key, f"{self.kind}: missing field {name!r}")
        return self.data[name]

    def _bad(self, name: str, rule: str, value: Any) -> WireError:
        shown = repr(value) if not isinstance(value, (bytes, bytearray)) else f"{len(value)} bytes"
        return WireError(self.key, f"{self.kind}: field {name!r} must be {rule}, got {shown}")

    def int(self, name: str, lo: int | None = None, optional: bool = False) -> int | None:
        v = self._get(name, optional)
        if v is None:
            return None
        if isinstance(v, bool) or not isinstance(v, int) or (lo is not None and v < lo):
            raise self._bad(name, "an int" + (f" >= {lo}" if lo is not None else ""), v)
        return v

    def float(self, name: str, lo: float | None = None, hi: float | None = None,
              optional: bool = False) -> float | None:
        v = self._get(name, optional)
        if v is None:
            return None
        ok = not isinstance(v, bool) and isinstance(v, (int, float)) and math.isfinite(v)
        ok = ok and (lo is None or v >= lo) and (hi is None or v <= hi)
        if not ok:
            rule = "a finite number" + (f" in [{lo}, {hi}]" if lo is not None and hi is not None else "")
            raise self._bad(name, rule, v)
        return float(v)

    def bool(self, name: str, optional: bool = False) -> bool | None:
        v = self._get(name, optional)
        if v is None:
            return None
        if not isinstance(v, bool):
            raise self._bad(name, "a bool", v)
        return v

    def str(self, name: str, optional: bool = False) -> str | None:
        v = self._get(name, optional)
        if v is None:
            return None
        if not isinstance(v, str):
            raise self._bad(name, "a string", v)
        return v

    def dict(self, name: str, optional: bool = False) -> dict | None:
        v = self._get(name, optional)
        if v is None:
            return None
        if not isinstance(v, dict):
            raise self._bad(name, "a map", v)
        return v

    def f64(self, name: str, length: int) -> np.ndarray:
        v = self._get(name, False)
        if not isinstance(v, bytes) or len(v) != 8 * length:
            raise self._bad(name, f"{length} float64 values ({8 * length} bytes)", v)
        arr = np.frombuffer(v, _F64)
        if not np.all(np.isfinite(arr)):
            raise WireError(self.key, f"{self.kind}: field {name!r} holds a non-finite value")
        return arr.astype(np.float64)  # a writable, native-order copy

    def mask(self, name: str, length: int) -> np.ndarray:
        v = self._get(name, False)
        if not isinstance(v, bytes) or len(v) != length:
            raise self._bad(name, f"{length} bytes of 0/1", v)
        arr = np.frombuffer(v, np.uint8)
        if np.any(arr > 1):
            raise WireError(self.key, f"{self.kind}: field {name!r} holds a byte other than 0 or 1")
        return arr.astype(bool)


def _f64_bytes(x: Any) -> bytes:
    return np.ascontiguousarray(x, _F64).tobytes()


def _mask_bytes(m: Any) -> bytes:
    return np.ascontiguousarray(np.asarray(m).astype(bool), np.uint8).tobytes()


# ---------------------------------------------------------------------------------------------- world <-> agent


@dataclass
class Obs:
    """World -> agent, on obs/<agent>: the agent's observation at (trial, step).

    step 0 is the first observation of a trial (reward None). When `done` is true the agent's trial has
    ended: `terminal` is the TD terminal value (the final reward: 1 on success, 0 on failure), `success` the
    outcome, and the agent answers with an Act whose action is None (the done ack, carrying its epsilon after
    the end-of-trial decay). `seed` and `index` (the agent's place in possible_agents) seed the learner.
    """

    KIND: ClassVar[str] = "obs"
    trial: int
    step: int
    seed: int
    index: int
    state: np.ndarray
    mask: np.ndarray
    reward: float | None = None
    done: bool = False
    terminal: float | None = None
    success: bool | None = None

    @property
    def state_dim(self) -> int:
        return int(len(self.state))

    @property
    def n_actions(self) -> int:
        return int(len(self.mask))

    def encode(self) -> bytes:
        return _pack(self.KIND, {
            "trial": int(self.trial), "step": int(self.step), "seed": int(self.seed), "index": int(self.index),
            "state": _f64_bytes(self.state), "state_dim": self.state_dim,
            "mask": _mask_bytes(self.mask), "n_actions": self.n_actions,
            "reward": None if self.reward is None else float(self.reward), "done": bool(self.done),
            "terminal": None if self.terminal is None else float(self.terminal),
            "success": None if self.success is None else bool(self.success)})

    @classmethod
    def decode(cls, payload: Any, key: str) -> "Obs":
        d = _fast_map(payload, cls.KIND)
        if d is not None:
            g = d.get
            trial, step, seed, index, sd, na = g("trial"), g("step"), g("seed"), g("index"), g("state_dim"), g(
                "n_actions")
            reward, done, terminal, success = g("reward"), g("done"), g("terminal"), g("success")
            if (_is_int(trial, 1) and _is_int(step, 0) and _is_int(seed, 0) and _is_int(index, 0)
                    and _is_int(sd, 1) and _is_int(na, 1) and type(done) is bool
                    and (reward is None or (type(reward) is float and math.isfinite(reward)))
                    and (terminal is None or _is_unit(terminal)) and (success is None or type(success) is bool)
                    and not (done and (terminal is None or step == 0))):
                state, mask = _fast_f64(g("state"), sd), _fast_mask(g("mask"), na)
                if state is not None and mask is not None:
                    return cls(trial, step, seed, index, state, mask, reward, done, terminal, success)
        return cls._decode_checked(payload, key)

    @classmethod
    def _decode_checked(cls, payload: Any, key: str) -> "Obs":
        r = _Reader.open(payload, key, cls.KIND)
        state_dim, n_actions = r.int("state_dim", 1), r.int("n_actions", 1)
        obs = cls(trial=r.int("trial", 1), step=r.int("step", 0), seed=r.int("seed", 0), index=r.int("index", 0),
                  state=r.f64("state", state_dim), mask=r.mask("mask", n_actions),
                  reward=r.float("reward", optional=True), done=r.bool("done"),
                  terminal=r.float("terminal", 0.0, 1.0, optional=True), success=r.bool("success", optional=True))
        if obs.done and obs.terminal is None:
            raise WireError(key, "obs: a done observation needs field 'terminal'")
        if obs.step == 0 and obs.done:
            raise WireError(key, "obs: step 0 cannot be done")
        return obs


@dataclass
class Act:
    """Agent -> world, on act/<agent>: the action chosen for the observation (trial, step).

    action None with done True is the ack of a done observation. epsilon is the agent's exploration rate
    (after the end-of-trial decay in the ack).
    """

    KIND: ClassVar[str] = "act"
    trial: int
    step: int
    action: int | None
    epsilon: float
    done: bool = False

    def encode(self) -> bytes:
        return _pack(self.KIND, {"trial": int(self.trial), "step": int(self.step),
                                 "action": None if self.action is None else int(self.action),
                                 "epsilon": float(self.epsilon), "done": bool(self.done)})

    @classmethod
    def decode(cls, payload: Any, key: str) -> "Act":
        d = _fast_map(payload, cls.KIND)
        if d is not None:
            g = d.get
            trial, step, action, epsilon, done = g("trial"), g("step"), g("action"), g("epsilon"), g("done")
            if (_is_int(trial, 1) and _is_int(step, 0) and _is_unit(epsilon) and type(done) is bool
                    and (_is_int(action, 0) or (action is None and done))):
                return cls(trial, step, action, epsilon, done)
        r = _Reader.open(payload, key, cls.KIND)
        act = cls(trial=r.int("trial", 1), step=r.int("step", 0), action=r.int("action", 0, optional=True),
                  epsilon=r.float("epsilon", 0.0, 1.0), done=r.bool("done"))
        if act.action is None and not act.done:
            raise WireError(key, "act: field 'action' is missing and the message is not a done ack")
        return act


# ---------------------------------------------------------------------------------------------- agent <-> store


@dataclass
class PredictRequest:
    """Agent -> store, the payload of a get on store/predict/<agent>. The dims create the field lazily.

    `learns`: the agent's learns since its previous request, oldest first (each with this request's state_dim
    and n_actions); the store applies them, in order, before it predicts. On the wire: a list of
    [state bytes, action, q] triples, left out when empty.
    """

    KIND: ClassVar[str] = "predict"
    state: np.ndarray
    n_actions: int
    learns: list["Learn"] = field(default_factory=list)

    @property
    def state_dim(self) -> int:
        return int(len(self.state))

    def encode(self) -> bytes:
        body = {"state": _f64_bytes(self.state), "state_dim": self.state_dim, "n_actions": int(self.n_actions)}
        if self.learns:
            dim = self.state_dim
            for m in self.learns:
                if m.state_dim != dim or int(m.n_actions) != int(self.n_actions):
                    raise ValueError(f"a piggybacked learn has state_dim {m.state_dim} and n_actions {m.n_actions}; "
                                     f"the request has {dim} and {self.n_actions}")
            body["learns"] = [[_f64_bytes(m.state), int(m.action), float(m.q)] for m in self.learns]
        return _pack(self.KIND, body)

    @classmethod
    def decode(cls, payload: Any, key: str) -> "PredictRequest":
        d = _fast_map(payload, cls.KIND)
        if d is not None:
            sd, na, raw_learns = d.get("state_dim"), d.get("n_actions"), d.get("learns")
            if _is_int(sd, 1) and _is_int(na, 1):
                state = _fast_f64(d.get("state"), sd)
                learns = [] if raw_learns is None else _fast_learns(raw_learns, sd, na)
                if state is not None and learns is not None:
                    return cls(state, na, learns)
        r = _Reader.open(payload, key, cls.KIND)
        state_dim, n_actions = r.int("state_dim", 1), r.int("n_actions", 1)
        state = r.f64("state", state_dim)
        raw_learns = r.data.get("learns")
        if raw_learns is None:
            return cls(state, n_actions)
        if type(raw_learns) is not list:
            raise r._bad("learns", "a list of [state, action, q] triples", raw_learns)
        learns = []
        for i, item in enumerate(raw_learns):
            name = f"learns[{i}]"
            if type(item) is not list or len(item) != 3:
                raise r._bad(name, "a [state, action, q] triple", item)
            sub = _Reader({"state": item[0], "action": item[1], "q": item[2]}, key, f"predict: {name}")
            msg = Learn(sub.f64("state", state_dim), n_actions, sub.int("action", 0), sub.float("q", 0.0, 1.0))
            if msg.action >= n_actions:
                raise WireError(key, f"predict: {name}: action {msg.action} out of range [0, {n_actions})")
            learns.append(msg)
        return cls(state, n_actions, learns)


def _fast_learns(raw: Any, state_dim: int, n_actions: int) -> list | None:
    if type(raw) is not list:
        return None
    out = []
    for item in raw:
        if type(item) is not list or len(item) != 3:
            return None
        state, action, q = item
        state = _fast_f64(state, state_dim)
        if state is None or not (_is_int(action, 0) and action < n_actions and _is_unit(q)):
            return None
        out.append(Learn(state, n_actions, action, q))
    return out


@dataclass
class PredictReply:
    """Store -> agent: Q of every action, the field that answered and its committed node count."""

    KIND: ClassVar[str] = "q"
    q: np.ndarray
    field: str
    n_nodes: int

    def encode(self) -> bytes:
        return _pack(self.KIND, {"q": _f64_bytes(self.q), "n_actions": int(len(self.q)), "field": self.field,
                                 "n_nodes": int(self.n_nodes)})

    @classmethod
    def decode(cls, payload: Any, key: str) -> "PredictReply":
        d = _fast_map(payload, cls.KIND)
        if d is not None:
            na, name, n = d.get("n_actions"), d.get("field"), d.get("n_nodes")
            if _is_int(na, 1) and type(name) is str and _is_int(n, 0):
                q = _fast_f64(d.get("q"), na)
                if q is not None:
                    return cls(q, name, n)
        r = _Reader.open(payload, key, cls.KIND)
        return cls(q=r.f64("q", r.int("n_actions", 1)), field=r.str("field"), n_nodes=r.int("n_nodes", 0))


@dataclass
class Learn:
    """Agent -> store, put on store/learn/<agent> (reliable, BLOCK): present (state, action, q) and learn."""

    KIND: ClassVar[str] = "learn"
    state: np.ndarray
    n_actions: int
    action: int
    q: float

    @property
    def state_dim(self) -> int:
        return int(len(self.state))

    def encode(self) -> bytes:
        return _pack(self.KIND, {"state": _f64_bytes(self.state), "state_dim": self.state_dim,
                                 "n_actions": int(self.n_actions), "action": int(self.action), "q": float(self.q)})

    @classmethod
    def decode(cls, payload: Any, key: str) -> "Learn":
        d = _fast_map(payload, cls.KIND)
        if d is not None:
            sd, na, action, q = d.get("state_dim"), d.get("n_actions"), d.get("action"), d.get("q")
            if _is_int(sd, 1) and _is_int(na, 1) and _is_int(action, 0) and action < na and _is_unit(q):
                state = _fast_f64(d.get("state"), sd)
                if state is not None:
                    return cls(state, na, action, q)
        r = _Reader.open(payload, key, cls.KIND)
        state_dim, n_actions = r.int("state_dim", 1), r.int("n_actions", 1)
        msg = cls(state=r.f64("state", state_dim), n_actions=n_actions, action=r.int("action", 0),
                  q=r.float("q", 0.0, 1.0))
        if msg.action >= n_actions:
            raise WireError(key, f"learn: action {msg.action} out of range [0, {n_actions})")
        return msg


@dataclass
class Info:
    """Store -> any, reply to a get on store/info/<agent>: the agent's field and its FieldParams (to_dict)."""

    KIND: ClassVar[str] = "info"
    agent: str
    field: str
    params: dict

    def encode(self) -> bytes:
        return _pack(self.KIND, {"agent": self.agent, "field": self.field, "params": self.params})

    @classmethod
    def decode(cls, payload: Any, key: str) -> "Info":
        r = _Reader.open(payload, key, cls.KIND)
        return cls(agent=r.str("agent"), field=r.str("field"), params=r.dict("params"))


@dataclass
class Stats:
    """Store -> any, reply to a get on store/stats: committed nodes per field, and the counters of the store."""

    KIND: ClassVar[str] = "stats"
    fields: dict[str, int]
    learns: int = 0
    predicts: int = 0

    def encode(self) -> bytes:
        return _pack(self.KIND, {"fields": {str(k): int(v) for k, v in self.fields.items()},
                                 "learns": int(self.learns), "predicts": int(self.predicts)})

    @classmethod
    def decode(cls, payload: Any, key: str) -> "Stats":
        r = _Reader.open(payload, key, cls.KIND)
        fields_ = r.dict("fields")
        for name, n in fields_.items():
            if not isinstance(name, str) or isinstance(n, bool) or not isinstance(n, int) or n < 0:
                raise WireError(key, f"stats: field 'fields' must map names to counts >= 0, got {name!r}: {n!r}")
        return cls(fields=fields_, learns=r.int("learns", 0), predicts=r.int("predicts", 0))


@dataclass
class ErrorReply:
    """Store -> requester, the payload of reply_err: what was wrong with the request."""

    KIND: ClassVar[str] = "error"
    message: str

    def encode(self) -> bytes:
        return _pack(self.KIND, {"message": self.message})

    @classmethod
    def decode(cls, payload: Any, key: str) -> "ErrorReply":
        return cls(message=_Reader.open(payload, key, cls.KIND).str("message"))


# ---------------------------------------------------------------------------------------------- world -> launcher


@dataclass
class TrialRecord:
    """World -> launcher, on world/trials: one finished trial (the TrialRow columns plus counters).

    success: fraction of the team's agents that succeeded; steps: env steps; nodes: total committed nodes of
    all fields after the trial (from the store's stats); epsilon: mean of the agents' epsilons after the trial;
    wall_s: seconds since the seed's first trial began; decisions: actions received from agents; missing:
    actions that did not come in time and were replaced by the domain's default action; field_nodes: per field.
    """

    KIND: ClassVar[str] = "trial"
    seed: int
    trial: int
    success: float
    steps: int
    nodes: int
    epsilon: float
    wall_s: float
    decisions: int = 0
    missing: int = 0
    field_nodes: dict[str, int] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return {"seed": self.seed, "trial": self.trial, "success": self.success, "steps": self.steps,
                "nodes": self.nodes, "epsilon": self.epsilon, "wall_s": self.wall_s, "decisions": self.decisions,
                "missing": self.missing, "field_nodes": dict(self.field_nodes)}

    def encode(self) -> bytes:
        return _pack(self.KIND, self.to_dict())

    @classmethod
    def from_dict(cls, data: dict, key: str = "trial record") -> "TrialRecord":
        r = _Reader(data, key, cls.KIND)
        fn = r.dict("field_nodes", optional=True) or {}
        return cls(seed=r.int("seed", 0), trial=r.int("trial", 1), success=r.float("success", 0.0, 1.0),
                   steps=r.int("steps", 0), nodes=r.int("nodes", 0), epsilon=r.float("epsilon", 0.0, 1.0),
                   wall_s=r.float("wall_s", 0.0), decisions=r.int("decisions", 0), missing=r.int("missing", 0),
                   field_nodes={str(k): int(v) for k, v in fn.items()})

    @classmethod
    def decode(cls, payload: Any, key: str) -> "TrialRecord":
        r = _Reader.open(payload, key, cls.KIND)
        return cls.from_dict(r.data, key)


CONTROL_COMMANDS = ("done", "abort")


@dataclass
class Control:
    """World -> everyone, on control: the run is over ('done') or was abandoned ('abort', with a reason).

    summary carries the world's run totals: env_steps, decisions, missing, trials, wall_s and the step latency
    percentiles step_p50_ms / step_p99_ms.
    """

    KIND: ClassVar[str] = "control"
    command: str
    reason: str = ""
    summary: dict = field(default_factory=dict)

    def encode(self) -> bytes:
        return _pack(self.KIND, {"command": self.command, "reason": self.reason, "summary": self.summary})

    @classmethod
    def decode(cls, payload: Any, key: str) -> "Control":
        r = _Reader.open(payload, key, cls.KIND)
        msg = cls(command=r.str("command"), reason=r.str("reason", optional=True) or "",
                  summary=r.dict("summary", optional=True) or {})
        if msg.command not in CONTROL_COMMANDS:
            raise WireError(key, f"control: unknown command {msg.command!r}; known: {', '.join(CONTROL_COMMANDS)}")
        return msg


__all__ = ["PROTOCOL_VERSION", "WireError", "payload_bytes", "peek_kind", "Obs", "Act", "PredictRequest",
           "PredictReply", "Learn", "Info", "Stats", "ErrorReply", "TrialRecord", "Control", "CONTROL_COMMANDS"]
