"""Message codecs: msgpack maps with a protocol version, a kind, and validated fields.

Every payload is a msgpack map ``{"v": PROTOCOL_VERSION, "kind": KIND, ...fields}``. Vectors travel as raw
little-endian bytes: float64 for states and Q vectors, uint8 (0/1) for action masks, each with its length in a
separate field so a truncated vector is caught. Unknown extra fields are ignored (a later minor addition
stays readable); a missing or mistyped field, another kind, another protocol version, or a payload that is not
msgpack raises WireError naming the key and the problem. Receivers log it and drop the message.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, ClassVar

import msgpack
import numpy as np

PROTOCOL_VERSION = 1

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
    return msgpack.packb({"v": PROTOCOL_VERSION, "kind": kind, **body}, use_bin_type=True)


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
        r = _Reader.open(payload, key, cls.KIND)
        act = cls(trial=r.int("trial", 1), step=r.int("step", 0), action=r.int("action", 0, optional=True),
                  epsilon=r.float("epsilon", 0.0, 1.0), done=r.bool("done"))
        if act.action is None and not act.done:
            raise WireError(key, "act: field 'action' is missing and the message is not a done ack")
        return act


# ---------------------------------------------------------------------------------------------- agent <-> store


@dataclass
class PredictRequest:
    """Agent -> store, the payload of a get on store/predict/<agent>. The dims create the field lazily."""

    KIND: ClassVar[str] = "predict"
    state: np.ndarray
    n_actions: int

    @property
    def state_dim(self) -> int:
        return int(len(self.state))

    def encode(self) -> bytes:
        return _pack(self.KIND, {"state": _f64_bytes(self.state), "state_dim": self.state_dim,
                                 "n_actions": int(self.n_actions)})

    @classmethod
    def decode(cls, payload: Any, key: str) -> "PredictRequest":
        r = _Reader.open(payload, key, cls.KIND)
        state_dim = r.int("state_dim", 1)
        return cls(state=r.f64("state", state_dim), n_actions=r.int("n_actions", 1))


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
