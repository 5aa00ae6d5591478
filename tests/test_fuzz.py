"""Fuzz: thousands of invalid payloads on every key of a live distributed run.

A real run (`falconet run echo`, 3 agents, individual fields: every field is touched by one agent only, so with
replicas that wait for every learn of their own (--max-lag 0) the run is deterministic and equals the in-process
run of the same seed) plays while this test's session (the router itself) puts and queries ~3,700 random,
truncated, oversized, wrong-version, wrong-kind, wrong-typed, wrong-shaped and out-of-range payloads on every
key a process listens to: each agent's observation key and its field's delta key, the action keys (also of an
agent the world does not have), the store's predict, learn, learns, snapshot, info and stats keys, the control
key and the trial rows. Every payload is first checked to be invalid (its decoder raises WireError, or
the store must refuse it: another agent, other dimensions), so no fuzzed message can change the run; a decoder
raising anything but WireError fails the test.

Asserted: every query got exactly one ErrorReply; the run completes and every process exits 0 (the launcher
exits 0 only then); trials.csv equals the in-process run's in every column but wall_s; summary.json's
`invalid_messages` equals what was sent to each process (a put on key K counts once for every subscriber of
K, a query once for the store); each process logged its invalid messages rate-limited.

Why the counts are complete: the fuzz is sent from the router's own session, so a put or query is in the
queue of every destination link when the call returns. After the last one the test waits for a trial row of
the world that arrives after that; the world sends the next trial's messages after that row, so they queue
behind the fuzz on every link, and the next trial's done acks (agents' counts), stats reply (store's) and the
world's own count are taken after every fuzzed message was handled. The run must therefore still have a
trial to play then, which is asserted.

With Zenoh's shared memory off the MiB payloads travel on the links and fill the router's link queues, and a
router on one Zenoh thread then stalls (wire/session.py, RUNTIME_PROFILES): this test is what showed it.
"""

from __future__ import annotations

import collections
import csv
import json
import queue
import random
import re
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import pytest
import zenoh

from launch.router import local_router
from wire import (
    Act,
    Control,
    Delta,
    ErrorReply,
    Keys,
    Learn,
    LearnBatch,
    Learned,
    Obs,
    PredictRequest,
    TrialRecord,
    WireError,
    callback,
    payload_bytes,
)
from wire.codec import MAX_PAYLOAD, check_no_payload
from wire.invalid import LOG_EVERY, LOG_FIRST

pytestmark = [pytest.mark.integration, pytest.mark.slow, pytest.mark.timeout(150)]

PY = sys.executable
RUN = "fuzz"
AGENTS = ["agent_0", "agent_1", "agent_2"]
DIM = N_ACTIONS = 3  # echo's defaults: a one-hot cue of 3 symbols, 3 actions
TRIALS = 400  # long enough that the fuzz ends with trials to spare (it took 30-55 here; asserted)
SEED = 20240606
BLOCK = zenoh.CongestionControl.BLOCK

WRONG: list[Any] = [
    "x",
    "",
    [1, 2],
    [],
    {"a": 1},
    {},
    None,
    True,
    False,
    -1,
    0,
    2**31,
    2**40,
    2**63,
    1.5,
    -0.5,
    float("nan"),
    float("inf"),
    b"\x00" * 5,
    b"",
]
ABSURD = [-1, -(2**40), 2**31, 2**40, 2**63, 2**64 - 1]
KINDS = ["obs", "act", "predict", "q", "learn", "learns", "delta", "snapshot", "info", "stats", "error", "trial"]
KINDS += ["control", "", "OBS"]


def _state(hot: int) -> np.ndarray:
    return np.eye(DIM)[hot % DIM]


def _templates() -> dict[str, bytes]:
    """One valid message of every kind that a process of the run receives."""
    learn = Learn(_state(1), N_ACTIONS, 2, 0.5)
    return {
        "obs": Obs(4, 2, 0, 1, _state(0), np.ones(N_ACTIONS, bool), 1.0).encode(),
        "act": Act(4, 2, 1, 0.25).encode(),
        "predict": PredictRequest(_state(2), N_ACTIONS, [learn]).encode(),
        "learn": learn.encode(),
        "learns": _learns("agent_0.fuzz", 1, N_ACTIONS),
        "delta": _delta("agent_0"),
        "control": Control("done", summary={"env_steps": 5}).encode(),
        "trial": TrialRecord(0, 4, 1.0, 10, 9, 0.4, 1.5, 30, 0, {"agent_0": 3}).encode(),
    }


def _learns(source: str, first: int, n_actions: int) -> bytes:
    return LearnBatch(source, first, DIM, n_actions, [Learned(_state(1), 2, 0.5)], trial=4, step=2).encode()


def _delta(field: str) -> bytes:
    return Delta(field, 1, 1, DIM, N_ACTIONS, 1, [0], np.ones((1, DIM + N_ACTIONS + 2))).encode()


def _mutate_value(rng: random.Random, value: Any) -> Any:
    """A wrong replacement for one field value: another type, an absurd number, or a bad vector."""
    if isinstance(value, bytes) and value and rng.random() < 0.7:
        n = len(value)
        return rng.choice(
            [
                value[:-1],
                value + b"\x00",
                b"\x02" * n,
                bytes(n),
                np.full(max(1, n // 8), np.nan).tobytes(),
                np.full(max(1, n // 8), 1.5).tobytes(),
                np.full(max(1, n // 8), -0.25).tobytes(),
                np.full(max(1, n // 8), np.inf).tobytes(),
            ]
        )
    if isinstance(value, list) and value and rng.random() < 0.7:  # a piggybacked learn, inside
        inner = [list(x) if isinstance(x, list) else x for x in value]
        i = rng.randrange(len(inner))
        if isinstance(inner[i], list) and inner[i] and rng.random() < 0.8:
            j = rng.randrange(len(inner[i]))
            inner[i][j] = _mutate_value(rng, inner[i][j])
        else:
            inner[i] = rng.choice(WRONG)
        return inner
    if isinstance(value, dict) and rng.random() < 0.7:
        return {
            **value,
            rng.choice(["env_steps", "x", "agent_0"]): rng.choice([b"\x01", float("nan"), -1, "n", [[[[[1]]]]]]),
        }
    if isinstance(value, int) and not isinstance(value, bool) and rng.random() < 0.5:
        return rng.choice(ABSURD)
    return rng.choice(WRONG)


def _mutant(rng: random.Random, kind: str, valid: bytes) -> bytes:
    """One payload derived from `valid` (of `kind`) by one of the fuzz families; possibly still valid (the
    caller checks)."""
    family = rng.choice(
        ["random", "truncated", "oversized", "field", "field", "field", "missing", "version", "kind", "not_map"]
    )
    if family == "oversized" and MAX_PAYLOAD[kind] > 64 * 1024 and rng.random() < 0.8:
        family = "field"  # fewer of the megabyte ones: they cost the bus, not the decoder
    if family == "random":
        return rng.randbytes(rng.randrange(1, 300))
    if family == "truncated":
        return valid[: rng.randrange(0, len(valid))]
    d = msgpack.unpackb(valid, raw=False)
    if family == "oversized":
        d["pad"] = bytes(MAX_PAYLOAD[kind] - len(valid) + rng.randrange(16, 4096))
    elif family == "field":
        name = rng.choice([k for k in d if k not in ("v", "kind")])
        d[name] = _mutate_value(rng, d[name])
    elif family == "missing":
        del d[rng.choice([k for k in d if k != "kind"])]
    elif family == "version":
        d["v"] = rng.choice([0, 1, 3, "2", 2.0, None, True, -2, 2**40])
    elif family == "kind":
        d["kind"] = rng.choice([k for k in KINDS if k != kind] + [5, None, b"obs"])
    else:
        return msgpack.packb(rng.choice([[1, 2, 3], 7, "obs", None, 2.5, b"xx", [d]]), use_bin_type=True)
    return msgpack.packb(d, use_bin_type=True)


def _is_invalid(decode: Callable[[bytes], Any], payload: bytes) -> bool:
    """True when `decode` rejects `payload` with a WireError; anything but a WireError is a codec bug."""
    try:
        decode(payload)
    except WireError:
        return True
    except Exception as exc:  # pragma: no cover - what this test is for
        pytest.fail(f"the decoder raised {type(exc).__name__} instead of WireError on {payload[:80]!r}: {exc}")
    return False


class Plan:
    """The fuzz: (op, key, payload, receivers) items, and how many each process must count."""

    def __init__(self, keys: Keys, seed: int) -> None:
        self.rng = random.Random(seed)
        self.keys = keys
        self.items: list[tuple[str, str, bytes, list[str]]] = []
        self.expected: collections.Counter = collections.Counter()
        self.templates = _templates()
        self.redrawn = 0

    def add(self, op: str, key: str, payload: bytes, receivers: list[str]) -> None:
        self.items.append((op, key, payload, receivers))
        self.expected.update(receivers)

    def fuzz(self, op: str, key: str, kind: str, decode: Callable[[bytes], Any], n: int, receivers: list[str]) -> None:
        """n invalid payloads for `key`, derived from a valid `kind` message (info, stats: from any kind)."""
        for _ in range(n):
            while True:
                source = kind if kind in self.templates else self.rng.choice(sorted(self.templates))
                payload = _mutant(self.rng, source, self.templates[source])
                if _is_invalid(decode, payload):
                    break
                self.redrawn += 1
            self.add(op, key, payload, receivers)


def _plan(keys: Keys) -> Plan:
    plan = Plan(keys, SEED)
    k = keys
    for agent in AGENTS:
        plan.fuzz("put", k.obs(agent), "obs", lambda p, key=k.obs(agent): Obs.decode(p, key), 250, [agent])
        plan.fuzz("put", k.act(agent), "act", lambda p, key=k.act(agent): Act.decode(p, key), 150, ["world"])
        plan.fuzz(
            "get",
            k.predict(agent),
            "predict",
            lambda p, key=k.predict(agent): PredictRequest.decode(p, key),
            150,
            ["store"],
        )
        plan.fuzz("put", k.learn(agent), "learn", lambda p, key=k.learn(agent): Learn.decode(p, key), 150, ["store"])
        plan.fuzz(
            "get", k.info(agent), "info", lambda p, key=k.info(agent): check_no_payload(p, key, "info"), 50, ["store"]
        )
        plan.fuzz(
            "put", k.learns(agent), "learns", lambda p, key=k.learns(agent): LearnBatch.decode(p, key), 80, ["store"]
        )
        plan.fuzz(
            "get",
            k.snapshot(agent),
            "snapshot",
            lambda p, key=k.snapshot(agent): check_no_payload(p, key, "snapshot"),
            40,
            ["store"],
        )
        # individual fields: each agent's field is named after it, and only that agent follows its deltas
        plan.fuzz("put", k.delta(agent), "delta", lambda p, key=k.delta(agent): Delta.decode(p, key), 60, [agent])
    plan.fuzz("get", k.stats, "stats", lambda p: check_no_payload(p, k.stats, "stats"), 150, ["store"])
    plan.fuzz("put", k.control, "control", lambda p: Control.decode(p, k.control), 250, [*AGENTS, "launcher"])
    plan.fuzz("put", k.trials, "trial", lambda p: TrialRecord.decode(p, k.trials), 200, ["launcher"])
    # valid encodings that the receiver must still refuse: an agent it does not serve, other dimensions
    t = plan.templates
    for _ in range(20):
        plan.add("put", k.act("ghost"), t["act"], ["world"])
        plan.add("get", k.predict("ghost"), t["predict"], ["store"])
        plan.add("get", k.predict("agent_0"), PredictRequest(np.zeros(DIM + 1), N_ACTIONS).encode(), ["store"])
        plan.add("put", k.learn("ghost"), t["learn"], ["store"])
        plan.add("put", k.learn("agent_1"), Learn(np.zeros(DIM), N_ACTIONS + 1, 0, 0.5).encode(), ["store"])
        plan.add("get", k.info("ghost"), b"", ["store"])
        plan.add("put", k.learns("ghost"), t["learns"], ["store"])
        plan.add("put", k.learns("agent_2"), _learns("agent_2.fuzz", 1, N_ACTIONS + 1), ["store"])
        plan.add("get", k.snapshot("ghost"), b"", ["store"])
        plan.add("put", k.delta("agent_0"), _delta("agent_1"), ["agent_0"])  # another field's delta
    # keys nobody listens to in this way: no process may count these
    for _ in range(10):
        plan.add("put", k.predict("agent_0"), t["predict"][:5], [])
        plan.add("put", k.stats, b"\x00", [])
        plan.add("get", k.obs("agent_0"), t["obs"][:5], [])
        plan.add("put", f"{k.act('agent_0')}/extra", b"\x00", [])
        plan.add("put", k.obs("ghost"), b"\x00", [])
    plan.rng.shuffle(plan.items)
    return plan


def _send(session: zenoh.Session, plan: Plan) -> int:
    """Every item of the plan, in order; returns the number of ErrorReplies (the only answer allowed)."""
    errors = 0
    for op, key, payload, receivers in plan.items:
        if op == "put":
            session.put(key, payload, congestion_control=BLOCK)
            continue
        # BLOCK as the puts: a query dropped by a full link queue (the plan sends MiB payloads) is no answer
        replies = list(session.get(key, payload=payload, timeout=10.0, congestion_control=BLOCK))
        if not receivers:
            assert replies == [], f"{key}: nobody serves it, yet {len(replies)} replies"
            continue
        assert len(replies) == 1, f"{key}: {len(replies)} replies to an invalid query"
        (reply,) = replies
        assert reply.ok is None, f"{key}: an invalid query got an answer"
        message = ErrorReply.decode(reply.err.payload, key).message
        assert message, f"{key}: an empty ErrorReply"
        errors += 1
    return errors


def _expected_log_lines(n: int) -> int:
    """Lines InvalidMessages writes for n invalid messages: the first LOG_FIRST, then one in LOG_EVERY."""
    return min(n, LOG_FIRST) + sum(1 for m in range(LOG_FIRST + 1, n + 1) if m % LOG_EVERY == 0)


def _rows(path: Path) -> list[dict]:
    with open(path, newline="") as fh:
        return [{c: v for c, v in row.items() if c != "wall_s"} for row in csv.DictReader(fh)]


def _cli(out: Path, *extra: str) -> list[str]:
    return [
        PY,
        "-m",
        "launch",
        "run",
        "echo",
        "--trials",
        str(TRIALS),
        "--sharing",
        "individual",
        "--option",
        f"n_agents={len(AGENTS)}",
        "--out",
        str(out),
        *extra,
    ]


def test_fuzz_on_every_key_of_a_live_run(tmp_path):
    keys = Keys(f"{RUN}-s0")
    plan = _plan(keys)
    assert len(plan.items) > 3000
    reference = subprocess.run(
        _cli(tmp_path / "ref", "--mode", "inprocess"), capture_output=True, text=True, timeout=60
    )
    assert reference.returncode == 0, reference.stderr
    router = local_router()
    session = router.session
    rows: queue.SimpleQueue = queue.SimpleQueue()
    sub = session.declare_subscriber(keys.trials, callback(lambda s: rows.put(payload_bytes(s.payload))))
    out = tmp_path / "fuzzed"
    stderr_path = tmp_path / "launcher.err"
    with open(stderr_path, "w") as err:
        launcher = subprocess.Popen(
            _cli(out, "--run", RUN, "--connect", router.endpoint, "--max-lag", "0"),
            stdout=subprocess.DEVNULL,
            stderr=err,
            stdin=subprocess.DEVNULL,
        )
    try:
        rows.get(timeout=60)  # trial 1 is done: every process is up and serving
        errors = _send(session, plan)
        while True:  # rows that came while fuzzing; the next one is routed after the last fuzzed message
            try:
                rows.get_nowait()
            except queue.Empty:
                break
        after = TrialRecord.decode(rows.get(timeout=60), keys.trials)
        assert after.trial < TRIALS, "the run ended before the fuzz was counted: raise TRIALS"
        assert launcher.wait(120) == 0, stderr_path.read_text()
    finally:
        if launcher.poll() is None:  # SIGTERM: the launcher stops its children, in order
            launcher.terminate()
            launcher.wait(60)
        sub.undeclare()
        router.close()
    assert errors == sum(1 for op, _, _, receivers in plan.items if op == "get" and receivers)
    # the run's results are those of the same run without fuzz (in-process: same seed, same trials)
    assert _rows(out / "trials.csv") == _rows(tmp_path / "ref" / "trials.csv")
    summary = json.loads((out / "summary.json").read_text())
    want = {
        "world": plan.expected["world"],
        "store": plan.expected["store"],
        "launcher": plan.expected["launcher"],
        "agents": {a: plan.expected[a] for a in AGENTS},
    }
    assert summary["invalid_messages"] == want, (summary["invalid_messages"], want)
    assert summary["invalid_messages_per_seed"] == [want]
    # rate-limited logs: the first LOG_FIRST invalid messages, then one in LOG_EVERY
    logs = out / "logs" / keys.run
    texts = {
        "world": (logs / "world.log").read_text(),
        "store": (logs / "store.log").read_text(),
        "launcher": stderr_path.read_text(),
        **{a: (logs / f"agent-{a}.log").read_text() for a in AGENTS},
    }
    for name, text in texts.items():
        lines = [line for line in text.splitlines() if re.search(r" dropped: .*\(invalid message \d+", line)]
        assert len(lines) == _expected_log_lines(plan.expected[name]), (name, len(lines), lines[:3])
        assert all(keys.root in line for line in lines), name
        assert max(len(line) for line in lines) < 600, f"{name}: a log line grows with the payload"
    assert "Traceback" not in "".join(texts.values())
