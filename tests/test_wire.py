"""wire: key expressions and message codecs (round trips; malformed payloads raise WireError naming the problem)."""

from __future__ import annotations

import os
import re

import msgpack
import numpy as np
import pytest

from wire import (
    PROTOCOL_VERSION,
    Act,
    Control,
    Delta,
    ErrorReply,
    Info,
    Keys,
    Learn,
    LearnBatch,
    Learned,
    Obs,
    PredictReply,
    PredictRequest,
    Snapshot,
    Stats,
    TrialRecord,
    WireError,
    check_name,
    make_config,
    peek_kind,
)
from wire.codec import MAX_ACTIONS, MAX_LEARNS, MAX_PAYLOAD, MAX_STATE_DIM, check_no_payload
from wire.invalid import InvalidMessages
from wire.liveliness import _common_prefix

KEY = "falconet/r/obs/a"


def _obs(**changes) -> Obs:
    base = dict(
        trial=3, step=2, seed=7, index=1, state=np.array([0.0, 0.25, 1.0]), mask=np.array([1, 0, 1, 1]), reward=0.5
    )
    base.update(changes)
    return Obs(**base)


def _raw(**fields) -> bytes:
    return msgpack.packb(fields, use_bin_type=True)


# ---------------------------------------------------------------------------------------------- keys


def test_keys_are_built_from_the_run_name():
    k = Keys("exp-1")
    assert k.obs("vehicle") == "falconet/exp-1/obs/vehicle"
    assert k.act("A") == "falconet/exp-1/act/A" and k.act_all == "falconet/exp-1/act/*"
    assert k.predict("A") == "falconet/exp-1/store/predict/A"
    assert k.learn("A") == "falconet/exp-1/store/learn/A"
    assert k.info("A") == "falconet/exp-1/store/info/A"
    assert k.stats == "falconet/exp-1/store/stats"
    assert k.trials == "falconet/exp-1/world/trials" and k.control == "falconet/exp-1/control"
    assert k.alive_agent("shepherd-0") == "falconet/exp-1/alive/agent/shepherd-0"
    assert k.alive_store == "falconet/exp-1/alive/store" and k.alive_world == "falconet/exp-1/alive/world"
    assert k.agent_of("falconet/exp-1/store/predict/A", "store/predict") == "A"


@pytest.mark.parametrize("bad", ["", "a/b", "*", "**", "a*", "$x", "-lead", "a b", "é"])
def test_bad_names_are_rejected(bad):
    with pytest.raises(ValueError, match="letters, digits"):
        check_name("agent id", bad)
    with pytest.raises(ValueError):
        Keys(bad)


def test_agent_of_rejects_foreign_keys():
    k = Keys("r")
    with pytest.raises(ValueError, match="is not under"):
        k.agent_of("falconet/other/act/a", "act")
    with pytest.raises(ValueError, match="agent id"):
        k.agent_of("falconet/r/act/*", "act")


def test_common_prefix_of_token_keys():
    assert _common_prefix({"f/r/alive/agent/a", "f/r/alive/agent/b"}) == "f/r/alive/agent/"
    assert _common_prefix({"f/r/alive/store", "f/r/alive/agent/x"}) == "f/r/alive/"
    assert _common_prefix({"a/b", "a/b/c"}) == "a/"


# ---------------------------------------------------------------------------------------------- round trips


def test_obs_round_trip():
    obs = _obs()
    back = Obs.decode(obs.encode(), KEY)
    assert back.trial == 3 and back.step == 2 and back.seed == 7 and back.index == 1
    assert np.array_equal(back.state, obs.state) and back.state.dtype == np.float64 and back.state.flags.writeable
    assert back.mask.tolist() == [True, False, True, True] and back.n_actions == 4 and back.state_dim == 3
    assert back.reward == 0.5 and back.done is False and back.terminal is None
    done = Obs.decode(_obs(done=True, terminal=1.0, success=True).encode(), KEY)
    assert done.done and done.terminal == 1.0 and done.success is True
    first = Obs.decode(_obs(step=0, reward=None).encode(), KEY)
    assert first.reward is None


def test_other_round_trips():
    act = Act.decode(Act(4, 9, 2, 0.25).encode(), "k")
    assert (act.trial, act.step, act.action, act.epsilon, act.done) == (4, 9, 2, 0.25, False)
    ack = Act.decode(Act(4, 10, None, 0.2495, done=True).encode(), "k")
    assert ack.action is None and ack.done
    req = PredictRequest.decode(PredictRequest(np.linspace(0, 1, 18), 5).encode(), "k")
    assert req.state_dim == 18 and req.n_actions == 5
    rep = PredictReply.decode(PredictReply(np.array([0.5, 0.1]), "shared", 12).encode(), "k")
    assert rep.q.tolist() == [0.5, 0.1] and rep.field == "shared" and rep.n_nodes == 12
    learn = Learn.decode(Learn(np.ones(4), 3, 2, 0.75).encode(), "k")
    assert learn.action == 2 and learn.q == 0.75 and learn.state_dim == 4
    info = Info.decode(Info("a", "shared", {"beta": 1.0}).encode(), "k")
    assert info.params == {"beta": 1.0}
    stats = Stats.decode(Stats({"a": 3, "b": 0}, 10, 11).encode(), "k")
    assert stats.fields == {"a": 3, "b": 0} and stats.learns == 10 and stats.predicts == 11
    assert ErrorReply.decode(ErrorReply("nope").encode(), "k").message == "nope"
    rec = TrialRecord(0, 1, 1.0, 12, 40, 0.4995, 0.01, 12, 0, {"shared": 40})
    assert TrialRecord.decode(rec.encode(), "k") == rec
    assert TrialRecord.from_dict(rec.to_dict()) == rec
    ctl = Control.decode(Control("done", summary={"env_steps": 5}).encode(), "k")
    assert ctl.command == "done" and ctl.summary == {"env_steps": 5}
    assert peek_kind(act.encode(), "k") == "act"


def test_unknown_extra_fields_are_ignored():
    payload = msgpack.unpackb(Act(1, 0, 1, 0.5).encode())
    payload["future_field"] = [1, 2]
    assert Act.decode(msgpack.packb(payload), "k").action == 1


# ---------------------------------------------------------------------------------------------- malformed


@pytest.mark.parametrize(
    "payload,problem",
    [
        (b"", "empty payload"),
        (None, "empty payload"),
        (b"\xc1\xc1garbage", "not valid msgpack"),
        (msgpack.packb([1, 2, 3]), "foreign payload: a msgpack list"),
        (_raw(kind="obs", trial=1), "no protocol version field 'v'"),
        (_raw(v=PROTOCOL_VERSION + 1, kind="obs"), f"protocol version {PROTOCOL_VERSION + 1}; this build speaks"),
        (_raw(v=PROTOCOL_VERSION), "no message kind"),
        (Act(1, 0, 1, 0.5).encode(), "expected kind 'obs', got 'act'"),
    ],
)
def test_envelope_problems_are_named(payload, problem):
    with pytest.raises(WireError) as info:
        Obs.decode(payload, KEY)
    assert problem in str(info.value)
    assert KEY in str(info.value) and info.value.key == KEY
    assert isinstance(info.value, ValueError)


def _obs_fields(**changes) -> bytes:
    d = msgpack.unpackb(_obs().encode())
    for k, v in changes.items():
        if v is ...:
            del d[k]
        else:
            d[k] = v
    return msgpack.packb(d, use_bin_type=True)


@pytest.mark.parametrize(
    "changes,problem",
    [
        ({"trial": ...}, "obs: Object missing required field `trial`"),
        ({"trial": "1"}, "obs: Expected `int`, got `str` - at `$.trial`"),
        ({"trial": 0}, "obs: Expected `int` >= 1 - at `$.trial`"),
        ({"trial": True}, "Expected `int`, got `bool` - at `$.trial`"),
        ({"state_dim": ...}, "obs: missing field 'state_dim'"),
        ({"state_dim": 4}, "field 'state' must be 4 float64 values (32 bytes), got 24 bytes"),
        ({"state": b"\x00" * 7}, "field 'state' must be 3 float64 values"),
        ({"state": np.array([0.0, np.nan, 1.0]).tobytes()}, "non-finite value"),
        ({"mask": b"\x01\x02\x00\x01"}, "a byte other than 0 or 1"),
        ({"mask": b"\x01"}, "field 'mask' must be 4 bool values (4 bytes), got 1 bytes"),
        ({"reward": "high"}, "Expected `float | null`, got `str` - at `$.reward`"),
        ({"reward": float("inf")}, "Expected `float` <= 1.7976931348623157e+308 - at `$.reward`"),
        ({"reward": float("nan")}, "Expected `float` >= -1.7976931348623157e+308 - at `$.reward`"),
        ({"done": 1}, "Expected `bool`, got `int` - at `$.done`"),
        ({"done": True}, "a done observation needs field 'terminal'"),
        ({"done": True, "terminal": 2.0}, "Expected `float` <= 1.0 - at `$.terminal`"),
    ],
)
def test_obs_field_problems_are_named(changes, problem):
    with pytest.raises(WireError) as info:
        Obs.decode(_obs_fields(**changes), KEY)
    assert problem in str(info.value), str(info.value)


def test_other_message_problems_are_named():
    with pytest.raises(
        WireError, match="a done ack has action null, any other act an action: got action None, done False"
    ):
        Act.decode(_raw(v=PROTOCOL_VERSION, kind="act", trial=1, step=0, action=None, epsilon=0.1, done=False), "k")
    with pytest.raises(WireError, match=r"act: Expected `float` <= 1.0 - at `\$.epsilon`"):
        Act.decode(_raw(v=PROTOCOL_VERSION, kind="act", trial=1, step=0, action=1, epsilon=1.5, done=False), "k")
    with pytest.raises(WireError, match=r"action 5 out of range \[0, 5\)"):
        Learn.decode(Learn(np.ones(3), 5, 4, 0.5).encode().replace(b"\xa6action\x04", b"\xa6action\x05"), "k")
    with pytest.raises(WireError, match=r"Expected `float` <= 1.0 - at `\$.q`"):
        Learn.decode(
            _raw(
                v=PROTOCOL_VERSION, kind="learn", state=np.ones(2).tobytes(), state_dim=2, n_actions=2, action=0, q=1.5
            ),
            "k",
        )
    with pytest.raises(WireError, match=r"stats: Expected `int` >= 0 - at `\$.fields\[...\]`"):
        Stats.decode(_raw(v=PROTOCOL_VERSION, kind="stats", fields={"a": -1}, learns=0, predicts=0), "k")
    with pytest.raises(WireError, match=r"control: Invalid enum value 'explode' - at `\$.command`"):
        Control.decode(_raw(v=PROTOCOL_VERSION, kind="control", command="explode"), "k")
    with pytest.raises(WireError, match=r"trial: Expected `float` <= 1.0 - at `\$.success`"):
        TrialRecord.from_dict({**TrialRecord(0, 1, 1.0, 1, 1, 0.1, 0.0).to_dict(), "success": 2.0})


# ---------------------------------------------------------------------------------------------- session config


def test_client_config_turns_scouting_off_and_sets_endpoints(tmp_path):
    import json

    conf = make_config("client", ["tcp/127.0.0.1:7999"], [], None, 2.5)
    assert json.loads(conf.get_json("mode")) == "client"
    assert json.loads(conf.get_json("connect/endpoints")) == ["tcp/127.0.0.1:7999"]
    assert json.loads(conf.get_json("scouting/multicast/enabled")) is False
    assert json.loads(conf.get_json("scouting/gossip/enabled")) is False
    assert json.loads(conf.get_json("connect/timeout_ms")) == 2500
    # a JSON5 file is the base: its other settings pass through
    path = tmp_path / "z.json5"
    path.write_text("{ // comment\n transport: { link: { tx: { lease: 4000 } } }, mode: 'peer' }\n")
    conf = make_config("router", [], ["tcp/127.0.0.1:7998"], str(path))
    assert json.loads(conf.get_json("mode")) == "router"
    assert json.loads(conf.get_json("transport/link/tx/lease")) == 4000
    assert json.loads(conf.get_json("listen/endpoints")) == ["tcp/127.0.0.1:7998"]
    with pytest.raises(ValueError, match="cannot read Zenoh config"):
        make_config("client", [], [], str(tmp_path / "missing.json5"))


# ---------------------------------------------------------------------------------------------- piggybacked learns


def test_predict_request_carries_learns_in_order():
    learns = [Learn(np.array([0.0, 0.5, 1.0]), 4, 3, 0.25), Learn(np.array([1.0, 1.0, 0.0]), 4, 0, 1.0)]
    payload = PredictRequest(np.array([0.1, 0.2, 0.3]), 4, learns).encode()
    back = PredictRequest.decode(payload, "k")
    assert back.state.tolist() == [0.1, 0.2, 0.3] and back.n_actions == 4 and len(back.learns) == 2
    for got, sent in zip(back.learns, learns):
        assert np.array_equal(got.state, sent.state) and (got.action, got.q) == (sent.action, sent.q)
    assert msgpack.unpackb(payload)["learns"][1][1:] == [0, 1.0]  # on the wire: [state, action, q] triples
    assert "learns" not in msgpack.unpackb(PredictRequest(np.ones(3), 4).encode())  # none: left out
    assert not PredictRequest.decode(PredictRequest(np.ones(3), 4).encode(), "k").learns
    with pytest.raises(ValueError, match="learns\\[0\\]: state has 2 values, the request's state_dim is 3"):
        PredictRequest(np.ones(3), 4, [Learn(np.ones(2), 4, 0, 0.5)])


def _predict_fields(**changes) -> bytes:
    d = msgpack.unpackb(PredictRequest(np.ones(2), 3, [Learn(np.zeros(2), 3, 1, 0.5)]).encode())
    d.update(changes)
    return msgpack.packb(d, use_bin_type=True)


@pytest.mark.parametrize(
    "learns,problem",
    [
        ({"a": 1}, "predict: Expected `array`, got `object` - at `$.learns`"),
        ([[np.zeros(2).tobytes(), 1]], "Expected `array` of at least length 3, got 2 - at `$.learns[0]`"),
        ([[np.zeros(2).tobytes(), 1, 0.5, 7]], "Expected `array` of at most length 3, got 4 - at `$.learns[0]`"),
        ([[np.zeros(3).tobytes(), 1, 0.5]], "learns[0]: field 'state' must be 2 float64 values"),
        ([[np.array([0.0, np.inf]).tobytes(), 1, 0.5]], "learns[0]: field 'state' holds a non-finite value"),
        ([[np.zeros(2).tobytes(), 0, 0.5], [np.zeros(2).tobytes(), 3, 0.5]], r"learns\[1\]: action 3 out of range"),
        ([[np.zeros(2).tobytes(), True, 0.5]], "Expected `int`, got `bool` - at `$.learns[0][1]`"),
        ([["x", 1, 0.5]], "Expected `bytes`, got `str` - at `$.learns[0][0]`"),
        ([[np.zeros(2).tobytes(), 1, 1.5]], "Expected `float` <= 1.0 - at `$.learns[0][2]`"),
    ],
)
def test_bad_piggybacked_learns_are_named(learns, problem):
    with pytest.raises(WireError) as info:
        PredictRequest.decode(_predict_fields(learns=learns), "falconet/r/store/predict/a")
    assert problem in str(info.value) or re.search(problem, str(info.value)), str(info.value)


def test_other_valid_encodings_are_accepted():
    """Ints where floats are expected, and the kind and version anywhere in the map (this build writes the kind
    first, earlier ones wrote it last), decode to the same values."""
    act = msgpack.unpackb(Act(2, 3, 1, 0.5).encode())
    act["epsilon"] = 1  # an int where a float is expected: valid
    assert Act.decode(msgpack.packb(act), "k").epsilon == 1.0
    obs = msgpack.unpackb(_obs().encode())
    obs["reward"] = 2
    assert Obs.decode(msgpack.packb(obs, use_bin_type=True), KEY).reward == 2.0
    for payload, cls in _valid_messages().values():
        d = msgpack.unpackb(payload)
        kind_last = {**{k: v for k, v in d.items() if k not in ("v", "kind")}, "v": d["v"], "kind": d["kind"]}
        assert list(kind_last)[-1] == "kind"
        assert repr(cls.decode(msgpack.packb(kind_last, use_bin_type=True), "k")) == repr(cls.decode(payload, "k"))


def test_runtime_choice(monkeypatch):
    from wire.session import RUNTIME_PROFILES, configure_runtime

    for var in ("ZENOH_RUNTIME", "FALCONET_ZENOH_RUNTIME", "FALCONET_ZENOH_RUNTIME_SET"):
        monkeypatch.delenv(var, raising=False)
    assert configure_runtime() == RUNTIME_PROFILES["single"] == os.environ["ZENOH_RUNTIME"]
    monkeypatch.setenv("FALCONET_ZENOH_RUNTIME", "router")  # links written by a thread of their own
    assert configure_runtime() == RUNTIME_PROFILES["router"] == os.environ["ZENOH_RUNTIME"]
    assert "tx: (worker_threads: 1)" in RUNTIME_PROFILES["router"]
    monkeypatch.setenv("FALCONET_ZENOH_RUNTIME", "zenoh")  # a child of a falconet process may still choose
    assert configure_runtime() is None and "ZENOH_RUNTIME" not in os.environ
    monkeypatch.setenv("ZENOH_RUNTIME", "(app: (worker_threads: 2))")  # the user's own: kept
    monkeypatch.setenv("FALCONET_ZENOH_RUNTIME", "single")
    assert configure_runtime() == "(app: (worker_threads: 2))"


def test_config_raises_the_tx_queue(tmp_path):
    import json

    from wire.session import TX_QUEUE_BATCHES

    conf = make_config("client", ["tcp/127.0.0.1:7999"])
    assert json.loads(conf.get_json("transport/link/tx/queue/size/data")) == TX_QUEUE_BATCHES
    path = tmp_path / "z.json5"
    path.write_text("{ transport: { link: { tx: { queue: { size: { data: 4, control: 3 } } } } } }")
    conf = make_config("client", ["tcp/127.0.0.1:7999"], [], str(path))
    assert json.loads(conf.get_json("transport/link/tx/queue/size/data")) == TX_QUEUE_BATCHES  # raised
    assert json.loads(conf.get_json("transport/link/tx/queue/size/control")) == 3  # the rest passes through


# ---------------------------------------------------------------------------------------------- limits


def _valid_messages() -> dict[str, tuple[bytes, type]]:
    """A valid payload of every kind, with its class."""
    return {
        "obs": (_obs().encode(), Obs),
        "act": (Act(1, 0, 1, 0.5).encode(), Act),
        "predict": (PredictRequest(np.ones(2), 3, [Learn(np.zeros(2), 3, 1, 0.5)]).encode(), PredictRequest),
        "q": (PredictReply(np.array([0.5, 0.1]), "f", 3).encode(), PredictReply),
        "learn": (Learn(np.ones(3), 2, 1, 0.5).encode(), Learn),
        "info": (Info("a", "f", {"beta": 1.0}).encode(), Info),
        "stats": (Stats({"f": 1}).encode(), Stats),
        "error": (ErrorReply("no").encode(), ErrorReply),
        "trial": (TrialRecord(0, 1, 1.0, 1, 1, 0.1, 0.0).encode(), TrialRecord),
        "control": (Control("done").encode(), Control),
        "learns": (LearnBatch("a.1", 1, 2, 3, [Learned(np.zeros(2), 1, 0.5)]).encode(), LearnBatch),
        "delta": (Delta("f", 7, 1, 2, 3, 1, [0], np.ones((1, 7)), {"a.1": 1}).encode(), Delta),
        "snapshot": (Snapshot("f", 7, 0, b"", {"a.1": 1}).encode(), Snapshot),
    }


def _padded(payload: bytes, size: int) -> bytes:
    """`payload` with an extra (ignored) field that makes it exactly `size` bytes long."""
    d = msgpack.unpackb(payload)
    d["pad"] = b""
    base = len(msgpack.packb(d, use_bin_type=True))
    for header in (2, 3, 5):  # bin8, bin16, bin32 length headers
        d["pad"] = bytes(max(0, size - base - header + 2))
        out = msgpack.packb(d, use_bin_type=True)
        if len(out) == size:
            return out
    raise AssertionError(f"cannot pad to {size} bytes")


@pytest.mark.parametrize("kind", sorted(MAX_PAYLOAD))
def test_payload_size_limit_of_every_kind(kind):
    """At the limit a message decodes (extra fields are ignored); one byte more is refused before unpacking."""
    payload, cls = _valid_messages()[kind]
    limit = MAX_PAYLOAD[kind]
    assert repr(cls.decode(_padded(payload, limit), "k")) == repr(cls.decode(payload, "k"))
    with pytest.raises(
        WireError, match=f"payload of {limit + 1} bytes exceeds the {limit}-byte limit of a message of kind '{kind}'"
    ):
        cls.decode(_padded(payload, limit + 1), "k")
    with pytest.raises(WireError, match="exceeds the"):
        peek_kind(_padded(payload, limit + 1), "k")


@pytest.mark.parametrize(
    "cls,changes,problem",
    [
        (Obs, {"trial": 2**31}, "obs: Expected `int` <= 2147483647 - at `$.trial`"),
        (Obs, {"step": 2**40}, "Expected `int` <= 2147483647 - at `$.step`"),
        (Obs, {"step": -1}, "Expected `int` >= 0 - at `$.step`"),
        (Obs, {"index": 2**31}, "Expected `int` <= 2147483647 - at `$.index`"),
        (Obs, {"seed": 2**63}, "Expected `int` <= 9223372036854775807 - at `$.seed`"),
        (Obs, {"state_dim": MAX_STATE_DIM + 1}, f"Expected `int` <= {MAX_STATE_DIM} - at `$.state_dim`"),
        (Obs, {"n_actions": MAX_ACTIONS + 1}, f"Expected `int` <= {MAX_ACTIONS} - at `$.n_actions`"),
        (Obs, {"n_actions": 0}, "Expected `int` >= 1 - at `$.n_actions`"),
        (Obs, {"state": np.array([0.0, 1.5, 1.0]).tobytes()}, "obs: state values must lie in [0, 1]; index 1 is 1.5"),
        (Obs, {"state": np.array([0.0, 0.5, -0.25]).tobytes()}, "state values must lie in [0, 1]; index 2 is -0.25"),
        (Obs, {"mask": bytes(4)}, "obs: field 'mask' allows no action"),
        (Obs, {"v": 2.0}, "protocol version 2.0; this build speaks version 2"),
        (Obs, {"v": True}, "protocol version True"),
        (Obs, {"kind": "x" * 500}, "expected kind 'obs', got 'xxxxxxxx"),
        (Act, {"trial": 2**31}, "act: Expected `int` <= 2147483647 - at `$.trial`"),
        (Act, {"action": MAX_ACTIONS}, f"Expected `int` <= {MAX_ACTIONS - 1} - at `$.action`"),
        (Act, {"done": True}, "act: a done ack has action null, any other act an action: got action 1, done True"),
        (Act, {"invalid": -1}, "Expected `int` >= 0 - at `$.invalid`"),
        (Act, {"invalid": "3"}, "Expected `int | null`, got `str` - at `$.invalid`"),
        (
            Learn,
            {"state": np.array([2.0, 0.0, 0.0]).tobytes()},
            "learn: state values must lie in [0, 1]; index 0 is 2.0",
        ),
        (Learn, {"n_actions": MAX_ACTIONS + 1}, f"learn: Expected `int` <= {MAX_ACTIONS} - at `$.n_actions`"),
        (
            PredictRequest,
            {"state": np.array([0.5, 7.0]).tobytes()},
            "predict: state values must lie in [0, 1]; index 1",
        ),
        (
            PredictRequest,
            {"learns": [[np.array([0.5, -1.0]).tobytes(), 0, 0.5]]},
            "predict: learns[0]: state values must lie in [0, 1]; index 1 is -1.0",
        ),
        (
            PredictRequest,
            {"learns": [[np.zeros(2).tobytes(), 0, 0.5]] * (MAX_LEARNS + 1)},
            f"predict: Expected `array` of length <= {MAX_LEARNS} - at `$.learns`",
        ),
        (PredictRequest, {"state_dim": MAX_STATE_DIM + 1}, f"Expected `int` <= {MAX_STATE_DIM} - at `$.state_dim`"),
        (
            Control,
            {"summary": {"a": b"\x00"}},
            "control: Expected `bool | int | float | str | object | array | null`, got `bytes` - at `$.summary[...]`",
        ),
        (
            Control,
            {"summary": {"a": float("nan")}},
            "Expected `float` >= -1.7976931348623157e+308 - at `$.summary[...]`",
        ),
        (Control, {"summary": {"a": [[[[1]]]]}}, "got `array` - at `$.summary[...][0][0][0]`"),  # 4 levels at most
        (Control, {"summary": {"a": {"b": {1: 2}}}}, "Expected `str`, got `int` - at `key` in `$.summary[...][...]`"),
        (Control, {"command": "x" * 1000}, "control: Invalid enum value 'xxxx"),
        (TrialRecord, {"field_nodes": {"a": "x"}}, "trial: Expected `int`, got `str` - at `$.field_nodes[...]`"),
        (TrialRecord, {"field_nodes": {"a": -1}}, "trial: Expected `int` >= 0 - at `$.field_nodes[...]`"),
        (TrialRecord, {"trial": 2**31}, "Expected `int` <= 2147483647 - at `$.trial`"),
        (Stats, {"invalid": -2}, "stats: Expected `int` >= 0 - at `$.invalid`"),
    ],
)
def test_values_out_of_range_are_named(cls, changes, problem):
    """Absurd numbers, states outside [0, 1], a mask that allows nothing, a done ack with an action, a float or
    bool version, non-JSON summaries: each a WireError naming the field; shown values are clipped."""
    payload = {
        Obs: _obs().encode(),
        Act: Act(1, 0, 1, 0.5).encode(),
        Learn: Learn(np.ones(3), 2, 1, 0.5).encode(),
        PredictRequest: PredictRequest(np.ones(2), 3).encode(),
        Control: Control("done").encode(),
        TrialRecord: TrialRecord(0, 1, 1.0, 1, 1, 0.1, 0.0).encode(),
        Stats: Stats({"f": 1}).encode(),
    }[cls]
    d = msgpack.unpackb(payload, strict_map_key=False)
    d.update(changes)
    raw = msgpack.packb(d, use_bin_type=True)
    with pytest.raises(WireError) as info:
        cls.decode(raw, "falconet/r/x")
    assert problem in str(info.value), str(info.value)
    assert len(str(info.value)) < 300


def test_new_fields_and_boundaries_are_accepted():
    """What the limits still let through: the largest numbers and dims, a done observation with no valid action,
    the agent's count in a done ack, the store's count in stats (0 from a store that does not send it)."""
    big = Obs(2**31 - 1, 2**31 - 1, 2**63 - 1, 2**31 - 1, np.zeros(MAX_STATE_DIM), np.ones(MAX_ACTIONS, bool), 0.0)
    back = Obs.decode(big.encode(), KEY)
    assert (back.trial, back.seed, back.state_dim, back.n_actions) == (2**31 - 1, 2**63 - 1, MAX_STATE_DIM, MAX_ACTIONS)
    done = Obs.decode(_obs(done=True, terminal=0.0, mask=np.zeros(4)).encode(), KEY)
    assert done.done and not done.mask.any()
    ack = Act.decode(Act(3, 7, None, 0.1, done=True, invalid=12).encode(), "k")
    assert ack.invalid == 12 and ack.action is None
    assert Act.decode(Act(3, 7, 2, 0.1).encode(), "k").invalid is None
    assert msgpack.unpackb(Act(3, 7, 2, 0.1).encode())["invalid"] is None
    assert Stats.decode(Stats({"f": 2}, 1, 2, 5).encode(), "k").invalid == 5
    old = msgpack.unpackb(Stats({"f": 2}).encode())
    del old["invalid"]
    assert Stats.decode(msgpack.packb(old), "k").invalid == 0
    nested = {"invalid_messages": {"world": 1, "agents": {"a": 2}}, "wall_s": 1.5, "abort": None}
    assert Control.decode(Control("done", summary=nested).encode(), "k").summary == nested


def test_requests_without_payload():
    check_no_payload(b"", "k", "info")
    check_no_payload(None, "k", "stats")
    with pytest.raises(
        WireError, match="bad payload on falconet/r/store/stats: stats request carries no payload, got 3 bytes"
    ):
        check_no_payload(b"abc", "falconet/r/store/stats", "stats")


def test_random_mutants_raise_only_wire_errors():
    """Thousands of random corruptions of valid messages: each either decodes or raises WireError (never another
    exception)."""
    import random

    rng = random.Random(6)
    wrong = ["x", [1], {"a": 1}, None, True, -1, 2**31, 2**63, 1.5, float("nan"), b"\x00\x02", b""]
    cases = []
    for _kind, (payload, cls) in sorted(_valid_messages().items()):
        for _ in range(300):
            d = msgpack.unpackb(payload)
            name = rng.choice(sorted(d))
            d[name] = rng.choice(wrong) if rng.random() < 0.8 else _bytes_mutant(rng, d[name])
            raw = msgpack.packb(d, use_bin_type=True)
            cases.append((cls, raw[: rng.randrange(1, len(raw))] if rng.random() < 0.1 else raw))

    def outcome(cls, raw):
        try:
            return repr(cls.decode(raw, "k"))
        except WireError as exc:
            return f"WireError: {exc}"

    outcomes = [outcome(cls, raw) for cls, raw in cases]
    assert sum(o.startswith("WireError") for o in outcomes) > 0.7 * len(cases)


def _bytes_mutant(rng, value):
    if not isinstance(value, bytes) or not value:
        return value
    n = len(value)
    return rng.choice(
        [
            value[:-1],
            np.full(max(1, n // 8), 1.5).tobytes(),
            np.full(max(1, n // 8), np.nan).tobytes(),
            bytes(n),
            b"\x02" * n,
        ]
    )


def test_invalid_messages_are_counted_and_logged_rate_limited(caplog):
    import logging
    import threading

    counter = InvalidMessages(logging.getLogger("falconet.test"), first=3, every=100)
    exc = WireError("falconet/r/obs/a", "obs: missing field 'state'")
    with caplog.at_level(logging.WARNING, "falconet.test"):
        threads = [
            threading.Thread(
                target=lambda: [counter.record("observation", "falconet/r/obs/a", exc) for _ in range(250)]
            )
            for _ in range(4)
        ]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
    assert counter.count == 1000
    lines = {
        int(re.search(r"invalid message (\d+)", r.getMessage()).group(1)): r.getMessage() for r in caplog.records
    }  # threads: in any order
    assert sorted(lines) == [1, 2, 3, *range(100, 1001, 100)] and len(caplog.records) == 13
    assert lines[1] == (
        "observation dropped: bad payload on falconet/r/obs/a: obs: missing field 'state' (invalid message 1)"
    )
    assert lines[3].endswith("(invalid message 3; from now on one in 100 is logged)")
    assert lines[1000].endswith("(invalid message 1000)")
    caplog.clear()
    with caplog.at_level(logging.WARNING, "falconet.test"):
        other = InvalidMessages(logging.getLogger("falconet.test"))
        other.record("predict", "falconet/r/store/predict/z", ValueError("agent 'z' is not in this store's mapping"))
        other.record("learn", "falconet/r/store/learn/a", RuntimeError("boom"))
    (first, second) = caplog.records
    assert first.getMessage().startswith("predict dropped: falconet/r/store/predict/z: agent 'z' is not")
    assert first.exc_info is None and second.exc_info is not None  # a bug, not a bad message: its traceback
    assert "RuntimeError: boom" in second.getMessage()
