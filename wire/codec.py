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

Limits. A payload larger than its kind's MAX_PAYLOAD is rejected before it is unpacked (act 1 KiB; obs,
learn, q, info, error 64 KiB; control 256 KiB; predict, stats, trial 1 MiB). Each is above the largest
message the limits below allow (an obs at MAX_STATE_DIM and MAX_ACTIONS is ~37 KiB, an act under 100
bytes), except that a predict with large states holds fewer than MAX_LEARNS learns (an agent node sends one
per predict). Trial, step and agent index numbers are at most MAX_NUMBER (2^31 - 1), seeds at most
MAX_SEED (2^63 - 1), state_dim at most MAX_STATE_DIM and n_actions at most MAX_ACTIONS (4096 each), a
predict carries at most MAX_LEARNS (1024) learns. Every state (Obs, PredictRequest, Learn) lies in [0, 1]
(the complement coding of the fields needs it); an observation that is not done allows at least one action
(the learner has nothing to choose from otherwise); a done ack carries no action and every other Act one;
info and stats requests carry no payload (check_no_payload). A problem's text shows at most SHOW_MAX
characters of the offending value, so neither a log line nor an ErrorReply grows with the payload.

InvalidMessages counts the invalid messages one process received and logs them, rate-limited.
"""

from __future__ import annotations

import logging
import math
import threading
from dataclasses import dataclass, field
from typing import Any, ClassVar

import msgpack
import numpy as np

PROTOCOL_VERSION = 2

KIB, MIB = 1024, 1024 * 1024
MAX_PAYLOAD: dict[str, int] = {
    "obs": 64 * KIB,
    "act": 1 * KIB,
    "predict": 1 * MIB,
    "q": 64 * KIB,
    "learn": 64 * KIB,
    "info": 64 * KIB,
    "stats": 1 * MIB,
    "error": 64 * KIB,
    "trial": 1 * MIB,
    "control": 256 * KIB,
}
_MAX_ANY = max(MAX_PAYLOAD.values())  # before the kind is known (peek_kind)
MAX_NUMBER = 2**31 - 1  # trial, step, agent index
MAX_SEED = 2**63 - 1
MAX_STATE_DIM = 4096
MAX_ACTIONS = 4096
MAX_LEARNS = 1024  # learns inside one predict
SHOW_MAX = 80  # characters of an offending value shown in a problem's text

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
    body["v"], body["kind"] = PROTOCOL_VERSION, kind  # callers pass a fresh dict
    return msgpack.packb(body, use_bin_type=True)


def _show(value: Any) -> str:
    """A value for a problem's text: its repr, at most SHOW_MAX characters (bytes: only their length)."""
    if isinstance(value, (bytes, bytearray)):
        return f"{len(value)} bytes"
    text = repr(value)
    return text if len(text) <= SHOW_MAX else f"{text[: SHOW_MAX - 3]}..."


def _fast_map(payload: Any, kind: str) -> dict | None:
    """The decoded map when the envelope is right (within the size limit, a map of this version and kind);
    None: take the checked path, which names the problem."""
    raw = payload if type(payload) is bytes else payload_bytes(payload)
    if len(raw) > MAX_PAYLOAD[kind]:
        return None
    try:
        data = msgpack.unpackb(raw, raw=False, strict_map_key=True)
    except Exception:
        return None
    if type(data) is dict and type(data.get("v")) is int and data["v"] == PROTOCOL_VERSION and data.get("kind") == kind:
        return data
    return None


def _fast_f64(v: Any, length: int, unit: bool = False) -> np.ndarray | None:
    """A writable float64 copy of `length` finite values (with `unit`: each in [0, 1]), or None (the checked
    path names the problem)."""
    if type(v) is not bytes or len(v) != 8 * length:
        return None
    arr = np.frombuffer(v, _F64)
    values = arr.tolist()
    try:  # a finite exact sum means every value is finite; else (or on overflow) the exact, slower check
        finite = math.isfinite(math.fsum(values))
    except (OverflowError, ValueError):  # huge values; inf + -inf
        finite = False
    if not finite and not np.isfinite(arr).all():
        return None
    if unit and not (0.0 <= min(values) and max(values) <= 1.0):  # all finite: min and max are exact
        return None
    return arr.copy()


def _fast_mask(v: Any, length: int, need_one: bool) -> np.ndarray | None:
    """`length` 0/1 bytes as bools (with `need_one`: at least one 1), or None."""
    if type(v) is not bytes or len(v) != length or v.translate(None, b"\x00\x01") or (need_one and b"\x01" not in v):
        return None
    return np.frombuffer(v, np.bool_).copy()


def _is_int(v: Any, lo: int, hi: int | None = None) -> bool:
    return type(v) is int and v >= lo and (hi is None or v <= hi)


def _is_unit(v: Any) -> bool:
    return type(v) is float and 0.0 <= v <= 1.0


def _json_like(v: Any, depth: int = 0) -> bool:
    """None, bool, int, str, finite float, or lists and string-keyed maps of them, at most 4 levels deep."""
    if v is None or type(v) in (bool, int, str):
        return True
    if type(v) is float:
        return math.isfinite(v)
    if depth >= 4:
        return False
    if type(v) is list:
        return all(_json_like(x, depth + 1) for x in v)
    return type(v) is dict and all(type(k) is str and _json_like(x, depth + 1) for k, x in v.items())


def check_no_payload(payload: Any, key: str, what: str) -> None:
    """A request that carries nothing (a get on store/info/<agent> or store/stats): any payload is a WireError."""
    raw = payload_bytes(payload)
    if raw:
        raise WireError(key, f"{what} request carries no payload, got {len(raw)} bytes")


def peek_kind(payload: Any, key: str) -> str:
    """The kind of a falconet payload (after the envelope checks), for receivers that accept several kinds."""
    return _Reader.open(payload, key, None).kind


class _Reader:
    """Typed access to the fields of one decoded map; every failure is a WireError naming the field."""

    def __init__(self, data: dict, key: str, kind: str) -> None:
        self.data, self.key, self.kind = data, key, kind

    @classmethod
    def open(cls, payload: Any, key: str, kind: str | None) -> _Reader:
        key = str(key)
        raw = payload_bytes(payload)
        if not raw:
            raise WireError(key, "empty payload")
        _check_size(raw, key, kind)
        try:
            data = msgpack.unpackb(raw, raw=False, strict_map_key=True)
        except Exception as exc:  # msgpack raises several unrelated types on garbage
            raise WireError(key, f"not valid msgpack ({type(exc).__name__}: {str(exc)[:SHOW_MAX]})") from None
        if not isinstance(data, dict):
            raise WireError(key, f"foreign payload: a msgpack {type(data).__name__}, not a falconet message map")
        if "v" not in data:
            raise WireError(key, "foreign payload: no protocol version field 'v'")
        if type(data["v"]) is not int or data["v"] != PROTOCOL_VERSION:
            raise WireError(key, f"protocol version {_show(data['v'])}; this build speaks version {PROTOCOL_VERSION}")
        got = data.get("kind")
        if not isinstance(got, str):
            raise WireError(key, "no message kind field 'kind'")
        if kind is not None and got != kind:
            raise WireError(key, f"expected kind {kind!r}, got {_show(got)}")
        if kind is None:
            _check_size(raw, key, got)
        return cls(data, key, got)

    def _get(self, name: str, optional: bool) -> Any:
        if name not in self.data or (self.data[name] is None and not optional):
            if optional:
                return None
            raise WireError(self.key, f"{self.kind}: missing field {name!r}")
        return self.data[name]

    def _bad(self, name: str, rule: str, value: Any) -> WireError:
        return WireError(self.key, f"{self.kind}: field {name!r} must be {rule}, got {_show(value)}")

    def int(self, name: str, lo: int | None = None, optional: bool = False, hi: int | None = None) -> int | None:
        v = self._get(name, optional)
        if v is None:
            return None
        if isinstance(v, bool) or not isinstance(v, int) or (lo is not None and v < lo) or (hi is not None and v > hi):
            rule = f" in [{lo}, {hi}]" if lo is not None and hi is not None else f" >= {lo}" if lo is not None else ""
            raise self._bad(name, "an int" + rule, v)
        return v

    def float(
        self, name: str, lo: float | None = None, hi: float | None = None, optional: bool = False
    ) -> float | None:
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

    def f64(self, name: str, length: int, unit: bool = False) -> np.ndarray:
        """`length` finite float64 values; with `unit` each in [0, 1]."""
        v = self._get(name, False)
        if not isinstance(v, bytes) or len(v) != 8 * length:
            raise self._bad(name, f"{length} float64 values ({8 * length} bytes)", v)
        arr = np.frombuffer(v, _F64)
        if not np.all(np.isfinite(arr)):
            raise WireError(self.key, f"{self.kind}: field {name!r} holds a non-finite value")
        if unit and not np.all((arr >= 0.0) & (arr <= 1.0)):
            bad = int(np.flatnonzero((arr < 0.0) | (arr > 1.0))[0])
            raise WireError(self.key, f"{self.kind}: {name} values must lie in [0, 1]; index {bad} is {arr[bad]}")
        return arr.astype(np.float64)  # a writable, native-order copy

    def mask(self, name: str, length: int, need_one: bool = False) -> np.ndarray:
        """`length` bytes of 0/1 as bools; with `need_one` at least one 1."""
        v = self._get(name, False)
        if not isinstance(v, bytes) or len(v) != length:
            raise self._bad(name, f"{length} bytes of 0/1", v)
        arr = np.frombuffer(v, np.uint8)
        if np.any(arr > 1):
            raise WireError(self.key, f"{self.kind}: field {name!r} holds a byte other than 0 or 1")
        if need_one and not arr.any():
            raise WireError(self.key, f"{self.kind}: field {name!r} allows no action")
        return arr.astype(bool)

    def counts(self, name: str, optional: bool = False) -> dict[str, int]:
        """A map of names to counts >= 0 ({} when optional and absent)."""
        v = self.dict(name, optional) or {}
        for k, n in v.items():
            if not isinstance(k, str) or isinstance(n, bool) or not isinstance(n, int) or n < 0:
                raise WireError(
                    self.key, f"{self.kind}: field {name!r} must map names to counts >= 0, got {_show(k)}: {_show(n)}"
                )
        return v


def _check_size(raw: bytes, key: str, kind: str | None) -> None:
    limit = MAX_PAYLOAD.get(kind, _MAX_ANY) if kind is not None else _MAX_ANY
    if len(raw) > limit:
        what = f"of kind {kind!r}" if kind in MAX_PAYLOAD else "of any kind"
        raise WireError(key, f"payload of {len(raw)} bytes exceeds the {limit}-byte limit of a message {what}")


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
        return _pack(
            self.KIND,
            {
                "trial": int(self.trial),
                "step": int(self.step),
                "seed": int(self.seed),
                "index": int(self.index),
                "state": _f64_bytes(self.state),
                "state_dim": self.state_dim,
                "mask": _mask_bytes(self.mask),
                "n_actions": self.n_actions,
                "reward": None if self.reward is None else float(self.reward),
                "done": bool(self.done),
                "terminal": None if self.terminal is None else float(self.terminal),
                "success": None if self.success is None else bool(self.success),
            },
        )

    @classmethod
    def decode(cls, payload: Any, key: str) -> Obs:
        d = _fast_map(payload, cls.KIND)
        if d is not None:
            g = d.get
            trial, step, seed, index, sd, na = (
                g("trial"),
                g("step"),
                g("seed"),
                g("index"),
                g("state_dim"),
                g("n_actions"),
            )
            reward, done, terminal, success = g("reward"), g("done"), g("terminal"), g("success")
            if (
                _is_int(trial, 1, MAX_NUMBER)
                and _is_int(step, 0, MAX_NUMBER)
                and _is_int(seed, 0, MAX_SEED)
                and _is_int(index, 0, MAX_NUMBER)
                and _is_int(sd, 1, MAX_STATE_DIM)
                and _is_int(na, 1, MAX_ACTIONS)
                and type(done) is bool
                and (reward is None or (type(reward) is float and math.isfinite(reward)))
                and (terminal is None or _is_unit(terminal))
                and (success is None or type(success) is bool)
                and not (done and (terminal is None or step == 0))
            ):
                state, mask = _fast_f64(g("state"), sd, unit=True), _fast_mask(g("mask"), na, need_one=not done)
                if state is not None and mask is not None:
                    return cls(trial, step, seed, index, state, mask, reward, done, terminal, success)
        return cls._decode_checked(payload, key)

    @classmethod
    def _decode_checked(cls, payload: Any, key: str) -> Obs:
        r = _Reader.open(payload, key, cls.KIND)
        state_dim, n_actions = r.int("state_dim", 1, hi=MAX_STATE_DIM), r.int("n_actions", 1, hi=MAX_ACTIONS)
        done = r.bool("done")
        obs = cls(
            trial=r.int("trial", 1, hi=MAX_NUMBER),
            step=r.int("step", 0, hi=MAX_NUMBER),
            seed=r.int("seed", 0, hi=MAX_SEED),
            index=r.int("index", 0, hi=MAX_NUMBER),
            state=r.f64("state", state_dim, unit=True),
            mask=r.mask("mask", n_actions, need_one=not done),
            reward=r.float("reward", optional=True),
            done=done,
            terminal=r.float("terminal", 0.0, 1.0, optional=True),
            success=r.bool("success", optional=True),
        )
        if obs.done and obs.terminal is None:
            raise WireError(key, "obs: a done observation needs field 'terminal'")
        if obs.step == 0 and obs.done:
            raise WireError(key, "obs: step 0 cannot be done")
        return obs


@dataclass
class Act:
    """Agent -> world, on act/<agent>: the action chosen for the observation (trial, step).

    action None with done True is the ack of a done observation (and only it has no action). epsilon is the
    agent's exploration rate (after the end-of-trial decay in the ack). `invalid` (done acks; None: not
    reported) is the number of invalid messages the agent has received so far, for the run's stats.
    """

    KIND: ClassVar[str] = "act"
    trial: int
    step: int
    action: int | None
    epsilon: float
    done: bool = False
    invalid: int | None = None

    def encode(self) -> bytes:
        body = {
            "trial": int(self.trial),
            "step": int(self.step),
            "action": None if self.action is None else int(self.action),
            "epsilon": float(self.epsilon),
            "done": bool(self.done),
        }
        if self.invalid is not None:
            body["invalid"] = int(self.invalid)
        return _pack(self.KIND, body)

    @classmethod
    def decode(cls, payload: Any, key: str) -> Act:
        d = _fast_map(payload, cls.KIND)
        if d is not None:
            g = d.get
            trial, step, action, epsilon, done = g("trial"), g("step"), g("action"), g("epsilon"), g("done")
            invalid = g("invalid")
            if (
                _is_int(trial, 1, MAX_NUMBER)
                and _is_int(step, 0, MAX_NUMBER)
                and _is_unit(epsilon)
                and type(done) is bool
                and (invalid is None or _is_int(invalid, 0))
                and ((action is None and done) or (not done and _is_int(action, 0, MAX_ACTIONS - 1)))
            ):
                return cls(trial, step, action, epsilon, done, invalid)
        r = _Reader.open(payload, key, cls.KIND)
        act = cls(
            trial=r.int("trial", 1, hi=MAX_NUMBER),
            step=r.int("step", 0, hi=MAX_NUMBER),
            action=r.int("action", 0, optional=True, hi=MAX_ACTIONS - 1),
            epsilon=r.float("epsilon", 0.0, 1.0),
            done=r.bool("done"),
            invalid=r.int("invalid", 0, optional=True),
        )
        if act.action is None and not act.done:
            raise WireError(key, "act: field 'action' is missing and the message is not a done ack")
        if act.action is not None and act.done:
            raise WireError(key, f"act: a done ack carries no action, got action {act.action}")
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
    learns: list[Learn] = field(default_factory=list)

    @property
    def state_dim(self) -> int:
        return int(len(self.state))

    def encode(self) -> bytes:
        body = {"state": _f64_bytes(self.state), "state_dim": self.state_dim, "n_actions": int(self.n_actions)}
        if self.learns:
            dim = self.state_dim
            for m in self.learns:
                if m.state_dim != dim or int(m.n_actions) != int(self.n_actions):
                    raise ValueError(
                        f"a piggybacked learn has state_dim {m.state_dim} and n_actions {m.n_actions}; "
                        f"the request has {dim} and {self.n_actions}"
                    )
            body["learns"] = [[_f64_bytes(m.state), int(m.action), float(m.q)] for m in self.learns]
        return _pack(self.KIND, body)

    @classmethod
    def decode(cls, payload: Any, key: str) -> PredictRequest:
        d = _fast_map(payload, cls.KIND)
        if d is not None:
            sd, na, raw_learns = d.get("state_dim"), d.get("n_actions"), d.get("learns")
            if _is_int(sd, 1, MAX_STATE_DIM) and _is_int(na, 1, MAX_ACTIONS):
                state = _fast_f64(d.get("state"), sd, unit=True)
                learns = [] if raw_learns is None else _fast_learns(raw_learns, sd, na)
                if state is not None and learns is not None:
                    return cls(state, na, learns)
        r = _Reader.open(payload, key, cls.KIND)
        state_dim, n_actions = r.int("state_dim", 1, hi=MAX_STATE_DIM), r.int("n_actions", 1, hi=MAX_ACTIONS)
        state = r.f64("state", state_dim, unit=True)
        raw_learns = r.data.get("learns")
        if raw_learns is None:
            return cls(state, n_actions)
        if type(raw_learns) is not list:
            raise r._bad("learns", "a list of [state, action, q] triples", raw_learns)
        if len(raw_learns) > MAX_LEARNS:
            raise WireError(key, f"predict: {len(raw_learns)} learns, at most {MAX_LEARNS} allowed")
        learns = []
        for i, item in enumerate(raw_learns):
            name = f"learns[{i}]"
            if type(item) is not list or len(item) != 3:
                raise r._bad(name, "a [state, action, q] triple", item)
            sub = _Reader({"state": item[0], "action": item[1], "q": item[2]}, key, f"predict: {name}")
            msg = Learn(
                sub.f64("state", state_dim, unit=True), n_actions, sub.int("action", 0), sub.float("q", 0.0, 1.0)
            )
            if msg.action >= n_actions:
                raise WireError(key, f"predict: {name}: action {msg.action} out of range [0, {n_actions})")
            learns.append(msg)
        return cls(state, n_actions, learns)


def _fast_learns(raw: Any, state_dim: int, n_actions: int) -> list | None:
    if type(raw) is not list or len(raw) > MAX_LEARNS:
        return None
    out = []
    for item in raw:
        if type(item) is not list or len(item) != 3:
            return None
        state, action, q = item
        state = _fast_f64(state, state_dim, unit=True)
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
        return _pack(
            self.KIND,
            {"q": _f64_bytes(self.q), "n_actions": int(len(self.q)), "field": self.field, "n_nodes": int(self.n_nodes)},
        )

    @classmethod
    def decode(cls, payload: Any, key: str) -> PredictReply:
        d = _fast_map(payload, cls.KIND)
        if d is not None:
            na, name, n = d.get("n_actions"), d.get("field"), d.get("n_nodes")
            if _is_int(na, 1, MAX_ACTIONS) and type(name) is str and _is_int(n, 0):
                q = _fast_f64(d.get("q"), na)
                if q is not None:
                    return cls(q, name, n)
        r = _Reader.open(payload, key, cls.KIND)
        return cls(
            q=r.f64("q", r.int("n_actions", 1, hi=MAX_ACTIONS)), field=r.str("field"), n_nodes=r.int("n_nodes", 0)
        )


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
        return _pack(
            self.KIND,
            {
                "state": _f64_bytes(self.state),
                "state_dim": self.state_dim,
                "n_actions": int(self.n_actions),
                "action": int(self.action),
                "q": float(self.q),
            },
        )

    @classmethod
    def decode(cls, payload: Any, key: str) -> Learn:
        d = _fast_map(payload, cls.KIND)
        if d is not None:
            sd, na, action, q = d.get("state_dim"), d.get("n_actions"), d.get("action"), d.get("q")
            if (
                _is_int(sd, 1, MAX_STATE_DIM)
                and _is_int(na, 1, MAX_ACTIONS)
                and _is_int(action, 0)
                and action < na
                and _is_unit(q)
            ):
                state = _fast_f64(d.get("state"), sd, unit=True)
                if state is not None:
                    return cls(state, na, action, q)
        r = _Reader.open(payload, key, cls.KIND)
        state_dim, n_actions = r.int("state_dim", 1, hi=MAX_STATE_DIM), r.int("n_actions", 1, hi=MAX_ACTIONS)
        msg = cls(
            state=r.f64("state", state_dim, unit=True),
            n_actions=n_actions,
            action=r.int("action", 0),
            q=r.float("q", 0.0, 1.0),
        )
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
    def decode(cls, payload: Any, key: str) -> Info:
        r = _Reader.open(payload, key, cls.KIND)
        return cls(agent=r.str("agent"), field=r.str("field"), params=r.dict("params"))


@dataclass
class Stats:
    """Store -> any, reply to a get on store/stats: committed nodes per field, and the counters of the store
    (learns and predicts applied, invalid requests and learns rejected)."""

    KIND: ClassVar[str] = "stats"
    fields: dict[str, int]
    learns: int = 0
    predicts: int = 0
    invalid: int = 0

    def encode(self) -> bytes:
        return _pack(
            self.KIND,
            {
                "fields": {str(k): int(v) for k, v in self.fields.items()},
                "learns": int(self.learns),
                "predicts": int(self.predicts),
                "invalid": int(self.invalid),
            },
        )

    @classmethod
    def decode(cls, payload: Any, key: str) -> Stats:
        r = _Reader.open(payload, key, cls.KIND)
        return cls(
            fields=r.counts("fields"),
            learns=r.int("learns", 0),
            predicts=r.int("predicts", 0),
            invalid=r.int("invalid", 0, optional=True) or 0,
        )


@dataclass
class ErrorReply:
    """Store -> requester, the payload of reply_err: what was wrong with the request."""

    KIND: ClassVar[str] = "error"
    message: str

    def encode(self) -> bytes:
        return _pack(self.KIND, {"message": self.message})

    @classmethod
    def decode(cls, payload: Any, key: str) -> ErrorReply:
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
        return {
            "seed": self.seed,
            "trial": self.trial,
            "success": self.success,
            "steps": self.steps,
            "nodes": self.nodes,
            "epsilon": self.epsilon,
            "wall_s": self.wall_s,
            "decisions": self.decisions,
            "missing": self.missing,
            "field_nodes": dict(self.field_nodes),
        }

    def encode(self) -> bytes:
        return _pack(self.KIND, self.to_dict())

    @classmethod
    def from_dict(cls, data: dict, key: str = "trial record") -> TrialRecord:
        r = _Reader(data, key, cls.KIND)
        return cls(
            seed=r.int("seed", 0, hi=MAX_SEED),
            trial=r.int("trial", 1, hi=MAX_NUMBER),
            success=r.float("success", 0.0, 1.0),
            steps=r.int("steps", 0, hi=MAX_NUMBER),
            nodes=r.int("nodes", 0),
            epsilon=r.float("epsilon", 0.0, 1.0),
            wall_s=r.float("wall_s", 0.0),
            decisions=r.int("decisions", 0),
            missing=r.int("missing", 0),
            field_nodes=r.counts("field_nodes", optional=True),
        )

    @classmethod
    def decode(cls, payload: Any, key: str) -> TrialRecord:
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
    def decode(cls, payload: Any, key: str) -> Control:
        r = _Reader.open(payload, key, cls.KIND)
        msg = cls(
            command=r.str("command"),
            reason=r.str("reason", optional=True) or "",
            summary=r.dict("summary", optional=True) or {},
        )
        if msg.command not in CONTROL_COMMANDS:
            raise WireError(key, f"control: unknown command {_show(msg.command)}; known: {', '.join(CONTROL_COMMANDS)}")
        if not _json_like(msg.summary):
            raise WireError(
                key,
                "control: field 'summary' must hold only strings, finite numbers, bools, null, "
                "lists and string-keyed maps (at most 4 levels deep)",
            )
        return msg


# ---------------------------------------------------------------------------------------------- invalid messages

LOG_FIRST = 10  # invalid messages a process logs in full
LOG_EVERY = 1000  # after those, one in LOG_EVERY


class InvalidMessages:
    """The invalid messages one process received: counted (`count`, thread-safe) and logged at WARNING with
    their key, rate-limited so that a flood cannot stall the process on its log: the first `first` in full,
    then one in `every` (each line carries the running count).
    """

    def __init__(self, logger: logging.Logger, first: int = LOG_FIRST, every: int = LOG_EVERY) -> None:
        self.log, self.first, self.every = logger, int(first), int(every)
        self.count = 0
        self._lock = threading.Lock()

    def record(self, what: str, key: str, exc: Exception) -> None:
        """Count one invalid `what` (e.g. "observation") received on `key`, rejected with `exc`; an exception
        other than a ValueError (a bug, not a bad message) is logged with its traceback."""
        with self._lock:
            self.count += 1
            n = self.count
        if n > self.first and n % self.every:
            return
        text = (
            str(exc)
            if isinstance(exc, WireError)
            else f"{key}: {exc}"
            if isinstance(exc, ValueError)
            else f"{key}: {type(exc).__name__}: {exc}"
        )
        note = f"invalid message {n}" + (f"; from now on one in {self.every} is logged" if n == self.first else "")
        self.log.warning("%s dropped: %s (%s)", what, text, note, exc_info=None if isinstance(exc, ValueError) else exc)


__all__ = [
    "PROTOCOL_VERSION",
    "WireError",
    "payload_bytes",
    "peek_kind",
    "check_no_payload",
    "Obs",
    "Act",
    "PredictRequest",
    "PredictReply",
    "Learn",
    "Info",
    "Stats",
    "ErrorReply",
    "TrialRecord",
    "Control",
    "CONTROL_COMMANDS",
    "InvalidMessages",
    "MAX_PAYLOAD",
    "MAX_NUMBER",
    "MAX_SEED",
    "MAX_STATE_DIM",
    "MAX_ACTIONS",
    "MAX_LEARNS",
]
