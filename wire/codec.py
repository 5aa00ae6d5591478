"""Message codecs: one msgspec Struct per message kind, sent as a msgpack map with a protocol version and kind.

msgspec decodes and validates each payload against its class's declaration and names the failing field; the
size limit per kind, the envelope, the vectors (raw bytes with a separate length field) and rules across fields
are checked by hand. Every failure is a WireError naming the key and the problem (docs/codec.md)."""

from __future__ import annotations

import math
import sys
from typing import TYPE_CHECKING, Annotated, Any, Literal, TypeVar, cast, get_args

import msgspec
import numpy as np
from msgspec import UNSET, Meta, UnsetType

PROTOCOL_VERSION = 2

KIB, MIB = 1024, 1024 * 1024
MAX_PAYLOAD = dict.fromkeys(("obs", "learn", "q", "info", "error"), 64 * KIB) | {"act": KIB, "control": 256 * KIB}
MAX_PAYLOAD |= dict.fromkeys(("predict", "stats", "trial", "learns"), MIB) | {"delta": 4 * MIB, "snapshot": 64 * MIB}
_MAX_ANY = max(MAX_PAYLOAD.values())  # before the kind is known (peek_kind)
MAX_NUMBER = 2**31 - 1  # trial, step, agent index
MAX_SEED = 2**63 - 1
MAX_STATE_DIM = 4096
MAX_ACTIONS = 4096
MAX_LEARNS = 1024  # learns inside one predict or one learn batch
MAX_DELTA_NODES = 1024  # node changes in one delta
DELTA_WEIGHT_BYTES = 2 * MIB  # at most this many bytes of weights in one delta (the store splits larger ones)
MAX_SOURCES = 4096  # learn sources named in one delta or snapshot
SHOW_MAX = 80  # characters of an offending value shown in a problem's text

_F64, _U32, _BOOL = np.dtype("<f8"), np.dtype("<u4"), np.dtype(np.bool_)
# The bits of 1.0: a float64 whose bits, read as a uint64, are at most these is in [0, 1] (NaN, negative values and
# those above 1 read higher; so does -0.0, which the float comparison after it accepts). One reduction instead of two.
_U64, _ONE_BITS = np.dtype("<u8"), np.float64(1.0).view(np.uint64)
_Sized = tuple[np.ndarray, int]  # a vector and its length
if TYPE_CHECKING:
    Vector = np.ndarray  # what a vector field holds
else:
    Vector = bytes  # what msgspec reads it as; the class's __post_init__ checks it and makes the array
_NO_VALUES = cast(Vector, b"")  # an empty vector field from the wire (a delta that changes no node)
_FLOAT_MAX = sys.float_info.max

Trial = Annotated[int, Meta(ge=1, le=MAX_NUMBER)]
Number = Annotated[int, Meta(ge=0, le=MAX_NUMBER)]
Seed = Annotated[int, Meta(ge=0, le=MAX_SEED)]
Count = Annotated[int, Meta(ge=0)]
StateDim = Annotated[int, Meta(ge=1, le=MAX_STATE_DIM)]
NActions = Annotated[int, Meta(ge=1, le=MAX_ACTIONS)]
Action = Annotated[int, Meta(ge=0, le=MAX_ACTIONS - 1)]
Unit = Annotated[float, Meta(ge=0.0, le=1.0)]
Finite = Annotated[float, Meta(ge=-_FLOAT_MAX, le=_FLOAT_MAX)]
Json0 = None | bool | int | Finite | str
Json1 = Json0 | list[Json0] | dict[str, Json0]
Json2 = Json0 | list[Json1] | dict[str, Json1]
Json3 = Json0 | list[Json2] | dict[str, Json2]  # JSON-like, at most 4 levels deep: a control summary
Command = Literal["done", "abort"]
CONTROL_COMMANDS: tuple[str, ...] = get_args(Command)


class WireError(ValueError):
    """A payload that cannot be accepted: names the key it came on and what is wrong."""

    def __init__(self, key: str, problem: str) -> None:
        super().__init__(f"bad payload on {key}: {problem}")
        self.key, self.problem = str(key), problem


def payload_bytes(payload: Any) -> bytes:
    """bytes of a zenoh ZBytes, bytes-like object, or b'' for None."""
    if payload is None or isinstance(payload, bytes):
        return payload or b""
    to_bytes = getattr(payload, "to_bytes", None)
    return to_bytes() if callable(to_bytes) else bytes(payload)


def _clip(text: str) -> str:
    """A problem's text (a value's repr, a msgspec error) with at most SHOW_MAX characters before its path."""
    head, at, path = text.partition(" - at `")
    return text if len(head) <= SHOW_MAX else f"{head[: SHOW_MAX - 3]}...{at}{path}"


def _raw(payload: Any, key: str, kind: str | None) -> bytes:
    """The bytes of a payload that is not empty and within the size limit of `kind` (None: of any kind)."""
    raw = payload_bytes(payload)
    if not raw:
        raise WireError(key, "empty payload")
    limit = MAX_PAYLOAD.get(kind, _MAX_ANY) if kind is not None else _MAX_ANY
    if len(raw) > limit:
        what = f"of kind {kind!r}" if kind in MAX_PAYLOAD else "of any kind"
        raise WireError(key, f"payload of {len(raw)} bytes exceeds the {limit}-byte limit of a message {what}")
    return raw


def _envelope(raw: bytes, key: str, kind: str | None) -> str:
    """The kind of a msgpack map of this protocol version (and of `kind` unless None), else a WireError naming
    the problem, which comes before any field's: another version or kind brings other fields."""
    try:
        data = msgspec.msgpack.decode(raw)
    except Exception as exc:  # malformed, truncated, or a map key that cannot be a dict key
        raise WireError(key, f"not valid msgpack ({type(exc).__name__}: {_clip(str(exc))})") from None
    if not isinstance(data, dict):
        raise WireError(key, f"foreign payload: a msgpack {type(data).__name__}, not a falconet message map")
    if "v" not in data:
        raise WireError(key, "foreign payload: no protocol version field 'v'")
    if type(data["v"]) is not int or data["v"] != PROTOCOL_VERSION:
        raise WireError(key, f"protocol version {_clip(repr(data['v']))}; this build speaks version {PROTOCOL_VERSION}")
    got = data.get("kind")
    if not isinstance(got, str):
        raise WireError(key, "no message kind field 'kind'")
    if kind is not None and got != kind:
        raise WireError(key, f"expected kind {kind!r}, got {_clip(repr(got))}")
    return got


def peek_kind(payload: Any, key: str) -> str:
    """The kind of a falconet payload (after the envelope checks), for receivers that accept several kinds."""
    kind = _envelope(_raw(payload, str(key), None), str(key), None)
    _raw(payload, str(key), kind)
    return kind


def check_no_payload(payload: Any, key: str, what: str) -> None:
    """A request that carries nothing (a get on store/info/<agent> or store/stats): any payload is a WireError."""
    raw = payload_bytes(payload)
    if raw:
        raise WireError(key, f"{what} request carries no payload, got {len(raw)} bytes")


def _vector(
    value: Any, length: int, name: str, dtype: np.dtype = _F64, unit: bool = False, one: bool = False
) -> _Sized:
    """A vector and its length. From the wire: `length` values of `dtype`, float64 ones finite (with `unit` in
    [0, 1]), bool ones bytes of 0/1 (with `one` at least one 1), as a writable copy; from a caller: converted."""
    if type(value) is not bytes:
        arr = np.asarray(value, dtype)
        return arr, len(arr)
    if not length:
        raise ValueError(f"missing field {'state_dim' if name == 'state' else 'n_actions'!r}")
    if len(value) != length * dtype.itemsize:
        raise ValueError(
            f"field {name!r} must be {length} {dtype.name} values ({length * dtype.itemsize} bytes), got {len(value)} bytes"
        )
    if dtype is _BOOL:
        if value.translate(None, b"\x00\x01"):
            raise ValueError(f"field {name!r} holds a byte other than 0 or 1")
        if one and b"\x01" not in value:
            raise ValueError(f"field {name!r} allows no action")
        return np.frombuffer(value, np.bool_).copy(), length
    arr = np.frombuffer(value, _F64)
    few = arr.tolist() if length <= 64 else []  # Python is faster than numpy on a few values
    if few and math.isfinite(sum(few)):  # a finite sum: every value is finite
        lo, hi = (min(few), max(few)) if unit else (0.0, 1.0)
    else:
        lo, hi = float(arr.min()), float(arr.max())
    if not (math.isfinite(lo) and math.isfinite(hi)):  # numpy's min and max propagate NaN
        raise ValueError(f"field {name!r} holds a non-finite value")
    if unit and not (0.0 <= lo and hi <= 1.0):
        bad = int(np.flatnonzero((arr < 0.0) | (arr > 1.0))[0])
        raise ValueError(f"{name} values must lie in [0, 1]; index {bad} is {arr[bad]}")
    return arr.copy(), length


def _enc_hook(obj: Any) -> Any:
    """Vectors (float64 or bool arrays) as their bytes; numpy scalars and the default version as numbers."""
    if isinstance(obj, np.ndarray):
        return obj.tobytes()
    return obj.item() if isinstance(obj, np.generic) else int(obj)


class _DefaultVersion(int):
    """The default of `v`: PROTOCOL_VERSION as its own object, so decode can refuse a payload without 'v'."""


_VERSION = _DefaultVersion(PROTOCOL_VERSION)
M = TypeVar("M", bound="Message")


class Message(msgspec.Struct, tag_field="kind", kw_only=True):
    """A falconet message: encoded as a msgpack map with its kind (the class's tag) and protocol version."""

    v: int = _VERSION

    def encode(self) -> bytes:
        return _ENCODER.encode(self)

    @classmethod
    def decode(cls: type[M], payload: Any, key: str) -> M:
        """The message in `payload` (received on `key`); WireError naming the problem if it is not one."""
        key, kind = str(key), str(cls.__struct_config__.tag)
        raw = _raw(payload, key, kind)
        try:
            msg = _DECODER.decode(raw)
        except msgspec.ValidationError as exc:
            _envelope(raw, key, kind)
            raise WireError(key, f"{kind}: {_clip(str(exc))}") from None
        except msgspec.DecodeError as exc:
            raise WireError(key, f"not valid msgpack ({_clip(str(exc))})") from None
        if isinstance(msg, cls) and msg.v is not _VERSION and msg.v == PROTOCOL_VERSION:
            return msg
        _envelope(raw, key, kind)  # another kind, or no or another version: named there
        raise WireError(key, f"not a {kind!r} message of protocol version {PROTOCOL_VERSION}")


class Obs(Message, tag="obs"):
    """World -> agent, on obs/<agent>: the observation at (trial, step); step 0 has no reward; a done one (with
    the TD `terminal` value and `success`) ends the agent's trial. `seed` and `index` seed the learner."""

    trial: Trial
    step: Number
    seed: Seed
    index: Number
    state: Vector
    mask: Vector
    reward: Finite | None = None
    done: bool = False
    terminal: Unit | None = None
    success: bool | None = None
    state_dim: StateDim = 0
    n_actions: NActions = 0

    def __post_init__(self) -> None:
        self.state, self.state_dim = _vector(self.state, self.state_dim, "state", unit=True)
        self.mask, self.n_actions = _vector(self.mask, self.n_actions, "mask", _BOOL, one=not self.done)
        if self.done and (self.terminal is None or self.step == 0):
            raise ValueError("a done observation needs field 'terminal' and a step > 0")


class Act(Message, tag="act"):
    """Agent -> world, on act/<agent>: the action for the observation (trial, step), or (action None, done) the
    ack of a done one, with the agent's epsilon and (acks) the count of invalid messages it has received."""

    trial: Trial
    step: Number
    action: Action | None
    epsilon: Unit
    done: bool = False
    invalid: Count | None = None

    def __post_init__(self) -> None:
        if (self.action is None) != bool(self.done):
            raise ValueError(
                f"a done ack has action null, any other act an action: got action {self.action}, done {self.done}"
            )


class Learned(msgspec.Struct, array_like=True, forbid_unknown_fields=True):
    """One learn inside a PredictRequest, of the request's dims: on the wire the triple [state, action, q]."""

    state: Vector
    action: Action
    q: Unit


class PredictRequest(Message, tag="predict"):
    """Agent -> store, the payload of a get on store/predict/<agent> (the dims create the field lazily), with
    the agent's learns since its previous request, oldest first, which the store applies first (UNSET: none)."""

    state: Vector
    n_actions: NActions
    learns: Annotated[list[Learned], Meta(max_length=MAX_LEARNS)] | UnsetType = UNSET
    state_dim: StateDim = 0

    def __post_init__(self) -> None:
        self.state, self.state_dim = _vector(self.state, self.state_dim, "state", unit=True)
        self.learns = [self._learned(i, m) for i, m in enumerate(self.learns or [])] or UNSET

    def _learned(self, i: int, m: Learned) -> Learned:
        return _learned(i, m, self.state_dim, self.n_actions, "request")


def _learned(i: int, m: Any, state_dim: int, n_actions: int, what: str) -> Learned:
    """The i-th learn of a message (`what`) of these dims (a Learned, or anything with state, action and q),
    checked (from the wire) or converted."""
    try:
        state, dim = _vector(m.state, state_dim, "state", unit=True)
        if dim != state_dim:
            raise ValueError(f"state has {dim} values, the {what}'s state_dim is {state_dim}")
        if m.action >= n_actions:
            raise ValueError(f"action {m.action} out of range [0, {n_actions})")
    except ValueError as exc:
        raise ValueError(f"learns[{i}]: {exc}") from None
    return Learned(state, m.action, m.q)


class PredictReply(Message, tag="q"):
    """Store -> agent: Q of every action, the field that answered and its committed node count."""

    q: Vector
    field: str
    n_nodes: Count
    n_actions: NActions = 0

    def __post_init__(self) -> None:
        self.q, self.n_actions = _vector(self.q, self.n_actions, "q")


class Learn(Message, tag="learn"):
    """Agent -> store, put on store/learn/<agent> (reliable, BLOCK): present (state, action, q) and learn."""

    state: Vector
    n_actions: NActions
    action: Action
    q: Unit
    state_dim: StateDim = 0

    def __post_init__(self) -> None:
        self.state, self.state_dim = _vector(self.state, self.state_dim, "state", unit=True)
        if self.action >= self.n_actions:
            raise ValueError(f"action {self.action} out of range [0, {self.n_actions})")


Source = Annotated[str, Meta(min_length=1, max_length=200)]
SourceCounts = Annotated[dict[Source, Count], Meta(max_length=MAX_SOURCES)]


class LearnBatch(Message, tag="learns"):
    """Agent -> store in replica mode, put on store/learns/<agent> (reliable, BLOCK): the learns of one step,
    oldest first. `source` names the agent process (one per incarnation) and `first` numbers its first learn
    (from 1, consecutive), so the store skips a learn it already applied and the deltas can say which it has.
    `trial` and `step` are those of the observation whose decision made the learns (0, 0: not given; the store
    coalesces a team's learns of one step into one delta); `urgent`: the agent waits for these learns' delta,
    so the store publishes it without waiting long for the rest of the step; `last`: the last learns of the
    source's trial (a done observation's), so the store's later steps of that trial do not wait for it."""

    source: Source
    first: Annotated[int, Meta(ge=1)]
    state_dim: StateDim
    n_actions: NActions
    learns: Annotated[list[Learned], Meta(min_length=1, max_length=MAX_LEARNS)]
    trial: Number = 0
    step: Number = 0
    urgent: bool = False
    last: bool = False

    def __post_init__(self) -> None:
        self.learns = [_learned(i, m, self.state_dim, self.n_actions, "batch") for i, m in enumerate(self.learns)]


class Delta(Message, tag="delta"):
    """Store -> replicas, put on store/delta/<field>: what the learns the store applied since the field's
    previous delta changed. `seq` counts the field's deltas from 1 within one store incarnation (`incarnation`,
    random per store start); `n_nodes` is the committed count after it; `nodes` holds the K indices of the
    nodes it changes, in order (uint32; an index equal to the committed count at its turn commits a new node),
    `weights` their templates w_S, w_A, w_R as K rows of state_dim + n_actions + 2 float64 values; `applied`
    holds, for every source whose learns are in it, the number of that source's last learn applied."""

    field: str
    incarnation: Seed
    seq: Annotated[int, Meta(ge=1)]
    state_dim: StateDim
    n_actions: NActions
    n_nodes: Count
    nodes: Annotated[Vector, Meta(max_length=_U32.itemsize * MAX_DELTA_NODES)] = _NO_VALUES
    weights: Annotated[Vector, Meta(max_length=DELTA_WEIGHT_BYTES)] = _NO_VALUES
    applied: SourceCounts = {}

    def __post_init__(self) -> None:
        """From the wire: the byte counts, the weights in [0, 1] (one check of all) and every index at most
        n_nodes, then the nodes as an array and the weights as a writable (K, width) copy; from a caller: the
        arrays converted, their shapes and indices checked."""
        width = self.state_dim + self.n_actions + 2
        if type(self.nodes) is not bytes:
            nodes = np.asarray(self.nodes, _U32).reshape(-1)
        elif len(self.nodes) % _U32.itemsize:
            raise ValueError(f"field 'nodes' must be uint32 values (4 bytes each), got {len(self.nodes)} bytes")
        else:
            nodes = np.frombuffer(self.nodes, _U32)
        wire = type(self.weights) is bytes
        got = len(self.weights) if wire else np.asarray(self.weights, _F64).size * 8
        if got != len(nodes) * width * 8:
            raise ValueError(
                f"field 'weights' must be {len(nodes)} nodes x {width} float64 values "
                f"({len(nodes) * width * 8} bytes), got {got} bytes"
            )
        rows = (np.frombuffer(self.weights, _F64) if wire else np.asarray(self.weights, _F64)).reshape(-1, width)
        if wire and len(nodes) and rows.view(_U64).max() > _ONE_BITS and not (rows.min() >= 0.0 and rows.max() <= 1.0):
            bad = int(np.flatnonzero(~((rows >= 0.0) & (rows <= 1.0)))[0])
            raise ValueError(f"nodes[{bad // width}]: weight {bad % width} is {rows.flat[bad]}, not in [0, 1]")
        if len(nodes) and int(nodes.max()) > self.n_nodes:
            i = int(np.argmax(nodes > self.n_nodes))
            raise ValueError(f"nodes[{i}]: node {nodes[i]} beyond the {self.n_nodes} committed nodes")
        self.nodes, self.weights = nodes, rows.copy() if wire else rows


class Snapshot(Message, tag="snapshot"):
    """Store -> agent, reply to a get on store/snapshot/<agent> (no payload): the agent's field as
    CognitiveField.to_bytes() (empty while the field does not exist), the last delta `seq` it reflects within
    store incarnation `incarnation`, and `applied` (as in Delta) of the asking agent's sources."""

    field: str
    incarnation: Seed
    seq: Count
    blob: bytes
    applied: SourceCounts = {}


class Info(Message, tag="info"):
    """Store -> any, reply to a get on store/info/<agent>: the agent's field and its FieldParams (to_dict)."""

    agent: str
    field: str
    params: dict[str, Any]


class Stats(Message, tag="stats"):
    """Store -> any, reply to a get on store/stats: committed nodes per field; learns, predicts, invalid ones."""

    fields: dict[str, Count]
    learns: Count = 0
    predicts: Count = 0
    invalid: Count = 0


class ErrorReply(Message, tag="error"):
    """Store -> requester, the payload of reply_err: what was wrong with the request."""

    message: str


class TrialRecord(Message, tag="trial"):
    """World -> launcher, on world/trials: one finished trial, the launcher's TrialsCsvRow columns and counters
    (decisions: actions received; missing: actions replaced by the default one; nodes per field)."""

    seed: Seed
    trial: Trial
    success: Unit
    steps: Number
    nodes: Count
    epsilon: Unit
    wall_s: Annotated[float, Meta(ge=0.0, le=_FLOAT_MAX)]
    decisions: Count = 0
    missing: Count = 0
    field_nodes: dict[str, Count] = {}

    def to_dict(self) -> dict[str, Any]:
        """The fields (no kind or version), e.g. for a JSON rows file."""
        return {name: getattr(self, name) for name in self.__struct_fields__ if name != "v"}

    @classmethod
    def from_dict(cls, data: dict, key: str = "trial record") -> TrialRecord:
        """The record of a to_dict() map (other keys are ignored); WireError naming the problem."""
        try:
            return msgspec.convert(data, cls)
        except msgspec.ValidationError as exc:
            raise WireError(key, f"trial: {_clip(str(exc))}") from None


class Control(Message, tag="control"):
    """World -> everyone, on control: the run is over ('done') or was abandoned ('abort', with a reason);
    summary: the world's run totals (env_steps, decisions, missing, trials, wall_s, step latency percentiles)."""

    command: Command
    reason: str = ""
    summary: dict[str, Json3] = {}


_ENCODER = msgspec.msgpack.Encoder(enc_hook=_enc_hook)
_DECODER = msgspec.msgpack.Decoder(
    Obs
    | Act
    | PredictRequest
    | PredictReply
    | Learn
    | LearnBatch
    | Delta
    | Snapshot
    | Info
    | Stats
    | ErrorReply
    | TrialRecord
    | Control,
)
