"""The relay floor with falconet's work per message: the "relay-work" and "relay-binary" patterns of `falconet
bench bus`.

A ceiling for a world that relays learns and deltas (docs/performance.md, "A world that relays learns and
deltas"): the relay's messages (N observations each carrying the store's last delta, N actions each carrying
the agent's learn batch, one message world -> store with the team's learn batches and its one delta back),
and in every process the work a relaying system does per message with falconet's own pieces:

- world: the domain (`make(domain)` with the run's world options: step, reset, trial boundaries), every
  observation built and encoded, every action decoded, the learn batches passed on as bytes;
- agent: the observation and its delta decoded, the delta written into its replica
  (CognitiveField.set_nodes), the learner's step on it (TDFalconLearner: predict, choose, the TD target), its
  learn batch and action encoded;
- store: the learn batches decoded, each learn applied to its field (CognitiveField.learn), written to a log
  file (one write a step), the delta built from the changed nodes and encoded.

"relay-work" encodes with falconet's codec (wire: Obs, Act, LearnBatch, Delta, with their checks);
"relay-binary" with BinaryCodec, fixed layouts of a header and raw arrays with length checks only: a
stand-in for a leaner codec, to measure the codec's share. What both leave out, so they bound the relaying
system from above: the lag bookkeeping and acks, the fault paths, the trial rows and stats, the log's fsync
policy. One shared field with the domain's defaults (`RunConfig(domain)`: its FieldParams and world
options). Each step waits for the store's answer as well as the actions, so an agent predicts with at most
its last learn missing from its replica (the staleness of `--max-lag 1`). `falconet bench bus` runs them on
echo; `bench_floor(..., domain="herding")` on any domain.
"""

from __future__ import annotations

import json
import os
import struct
import tempfile
import threading
import time
from typing import NamedTuple

import numpy as np
import zenoh

from agent_node.learner import TDFalconLearner
from launch.config import RunConfig
from policy_store.field import CognitiveField
from policy_store.params import FieldParams
from wire import Act, Delta, LearnBatch, Membership, Obs, StopFlag, callback, payload_bytes
from wire.codec import Learned
from world_server.domains import make

FIELD = "shared"
_LEN = struct.Struct("<I")


def pack(*parts: bytes) -> bytes:
    """Parts as one payload, each after its length (4 bytes)."""
    return b"".join(_LEN.pack(len(p)) + p for p in parts)


def unpack(data: bytes) -> list[bytes]:
    """The parts of pack()."""
    parts, i = [], 0
    while i < len(data):
        (n,) = _LEN.unpack_from(data, i)
        parts.append(data[i + 4 : i + 4 + n])
        i += 4 + n
    return parts


class StepObs(NamedTuple):
    trial: int
    step: int
    reward: float
    done: bool
    terminal: float
    state: np.ndarray
    mask: np.ndarray


class StepAct(NamedTuple):
    action: int | None
    epsilon: float


class Learns(NamedTuple):
    source: int
    first: int
    state_dim: int
    n_actions: int
    learns: list[tuple[np.ndarray, int, float]]


def _weights(field: CognitiveField, nodes: list[int]) -> np.ndarray:
    """The templates of `nodes` as rows (len(nodes) x state_dim + n_actions + 2), as a delta carries them."""
    width = field.state_dim + field.n_actions + 2
    return np.array([field.node_weights(j) for j in nodes]).reshape(len(nodes), width)


class WireCodec:
    """falconet's codec (wire)."""

    @staticmethod
    def obs(o: StepObs, index: int) -> bytes:
        return Obs(
            trial=o.trial,
            step=o.step,
            seed=o.trial,
            index=index,
            state=o.state,
            mask=o.mask,
            reward=o.reward if o.step else None,
            done=o.done,
            terminal=o.terminal if o.done else None,
        ).encode()

    @staticmethod
    def read_obs(raw: bytes) -> StepObs:
        m = Obs.decode(raw, "obs")
        return StepObs(m.trial, m.step, m.reward or 0.0, m.done, m.terminal or 0.0, m.state, m.mask)

    @staticmethod
    def act(o: StepObs, a: StepAct) -> bytes:
        return Act(trial=o.trial, step=o.step, action=a.action, epsilon=a.epsilon, done=o.done).encode()

    @staticmethod
    def read_act(raw: bytes) -> StepAct:
        m = Act.decode(raw, "act")
        return StepAct(m.action, m.epsilon)

    @staticmethod
    def learns(b: Learns) -> bytes:
        return LearnBatch(
            source=f"agent-{b.source}",
            first=b.first,
            state_dim=b.state_dim,
            n_actions=b.n_actions,
            learns=[Learned(s, a, q) for s, a, q in b.learns],
        ).encode()

    @staticmethod
    def read_learns(raw: bytes) -> Learns:
        m = LearnBatch.decode(raw, "learns")
        return Learns(
            int(m.source[6:]), m.first, m.state_dim, m.n_actions, [(x.state, x.action, x.q) for x in m.learns]
        )

    @staticmethod
    def delta(seq: int, field: CognitiveField, nodes: list[int], applied: dict[int, int]) -> bytes:
        return Delta(
            field=FIELD,
            incarnation=1,
            seq=seq,
            state_dim=field.state_dim,
            n_actions=field.n_actions,
            n_nodes=field.n_nodes,
            nodes=np.array(nodes, np.uint32),
            weights=_weights(field, nodes),
            applied={f"agent-{k}": v for k, v in applied.items()},
        ).encode()

    @staticmethod
    def read_delta(raw: bytes) -> tuple[np.ndarray, np.ndarray]:
        m = Delta.decode(raw, "delta")
        return m.nodes, m.weights


class BinaryCodec:
    """Fixed layouts: a struct header, then raw little-endian arrays; lengths checked by struct and numpy."""

    OBS = struct.Struct("<qqdBdii")  # trial, step, reward, done, terminal, state_dim, n_actions; state; mask
    ACT = struct.Struct("<idB")  # action (-1: none), epsilon, done
    LEARNS = struct.Struct("<qiiii")  # first, source, state_dim, n_actions, count; states, actions, qs
    DELTA = struct.Struct("<qiii")  # seq, n_nodes, count, width; nodes, weights

    @classmethod
    def obs(cls, o: StepObs, index: int) -> bytes:
        state, mask = np.asarray(o.state, np.float64), np.asarray(o.mask, np.int8)
        head = cls.OBS.pack(o.trial, o.step, o.reward, o.done, o.terminal, len(state), len(mask))
        return head + state.tobytes() + mask.tobytes()

    @classmethod
    def read_obs(cls, raw: bytes) -> StepObs:
        trial, step, reward, done, terminal, dim, n = cls.OBS.unpack_from(raw)
        state = np.frombuffer(raw, np.float64, dim, cls.OBS.size).copy()
        mask = np.frombuffer(raw, np.int8, n, cls.OBS.size + 8 * dim).copy()
        return StepObs(trial, step, reward, bool(done), terminal, state, mask)

    @classmethod
    def act(cls, o: StepObs, a: StepAct) -> bytes:
        return cls.ACT.pack(-1 if a.action is None else a.action, a.epsilon, o.done)

    @classmethod
    def read_act(cls, raw: bytes) -> StepAct:
        action, epsilon, _ = cls.ACT.unpack(raw)
        return StepAct(None if action < 0 else action, epsilon)

    @classmethod
    def learns(cls, b: Learns) -> bytes:
        head = cls.LEARNS.pack(b.first, b.source, b.state_dim, b.n_actions, len(b.learns))
        states = b"".join(np.asarray(s, np.float64).tobytes() for s, _, _ in b.learns)
        actions = np.array([a for _, a, _ in b.learns], np.int32).tobytes()
        return head + states + actions + np.array([q for _, _, q in b.learns], np.float64).tobytes()

    @classmethod
    def read_learns(cls, raw: bytes) -> Learns:
        first, source, dim, n, count = cls.LEARNS.unpack_from(raw)
        at = cls.LEARNS.size
        states = np.frombuffer(raw, np.float64, count * dim, at).reshape(count, dim)
        actions = np.frombuffer(raw, np.int32, count, at + 8 * count * dim).tolist()
        qs = np.frombuffer(raw, np.float64, count, at + 8 * count * dim + 4 * count).tolist()
        return Learns(source, first, dim, n, [(np.ascontiguousarray(s), a, q) for s, a, q in zip(states, actions, qs)])

    @classmethod
    def delta(cls, seq: int, field: CognitiveField, nodes: list[int], applied: dict[int, int]) -> bytes:
        weights = _weights(field, nodes)
        head = cls.DELTA.pack(seq, field.n_nodes, len(nodes), weights.shape[1])
        return head + np.array(nodes, np.uint32).tobytes() + weights.tobytes()

    @classmethod
    def read_delta(cls, raw: bytes) -> tuple[np.ndarray, np.ndarray]:
        _, _, count, width = cls.DELTA.unpack_from(raw)
        nodes = np.frombuffer(raw, np.uint32, count, cls.DELTA.size)
        return nodes, np.frombuffer(raw, np.float64, count * width, cls.DELTA.size + 4 * count).reshape(count, width)


Codec = type[WireCodec] | type[BinaryCodec]
CODECS: dict[str, Codec] = {"relay-work": WireCodec, "relay-binary": BinaryCodec}
"""The codec of each pattern."""


class _Replica:
    """The learner's field in an agent: predicts on the replica, keeps the learns for the next learn batch."""

    def __init__(self, state_dim: int, n_actions: int, params: FieldParams) -> None:
        self.field = CognitiveField(state_dim, n_actions, params)
        self.learns: list[tuple[np.ndarray, int, float]] = []

    def predict(self, state: np.ndarray) -> np.ndarray:
        return self.field.predict(state)

    def learn(self, state: np.ndarray, action: int, q: float) -> None:
        self.learns.append((state, action, q))


def serve_until_quit(session: zenoh.Session, root: str, token: str, stop: StopFlag, seconds: float = 120.0) -> None:
    """Declare the liveliness token <root>/<token> and hold it until the quit message on <root>/quit (or
    `seconds`): the life of every helper process of `falconet bench bus` once its callbacks are declared."""
    session.declare_subscriber(f"{root}/quit", callback(lambda _s: stop.set("quit")))
    alive = session.liveliness().declare_token(f"{root}/{token}")
    stop.wait(seconds)
    alive.undeclare()


def work_agent(session: zenoh.Session, root: str, index: int, stop: StopFlag, codec: Codec, domain: str) -> int:
    """A relay-work agent on obs/<index>, answering on act/<index> from the callback (module docstring)."""
    act = session.declare_publisher(f"{root}/act/{index}")
    params = RunConfig(domain).params
    made: list[tuple[_Replica, TDFalconLearner]] = []  # the replica and learner, made with the first observation
    numbered = [1]

    def on_obs(sample: zenoh.Sample) -> None:
        parts = unpack(payload_bytes(sample.payload))
        obs = codec.read_obs(parts[0])
        if not made:
            first = _Replica(len(obs.state), len(obs.mask), params)
            made.append((first, TDFalconLearner(first, len(obs.mask), params, np.random.default_rng(index))))
        replica, learner = made[0]
        if len(parts) > 1:
            replica.field.set_nodes(*codec.read_delta(parts[1]))
        if obs.done:
            learner.finish(obs.terminal)
            action = None
        elif obs.step == 0:
            action = learner.start(obs.state, obs.mask)
        else:
            action = learner.step(obs.reward, obs.state, obs.mask)
        reply = [codec.act(obs, StepAct(action, learner.epsilon))]
        if replica.learns:
            field = replica.field
            reply.append(codec.learns(Learns(index, numbered[0], field.state_dim, field.n_actions, replica.learns)))
            numbered[0] += len(replica.learns)
            replica.learns = []
        act.put(pack(*reply))

    session.declare_subscriber(f"{root}/obs/{index}", callback(on_obs))
    serve_until_quit(session, root, f"bare/{index}", stop)
    return 0


def work_store(session: zenoh.Session, root: str, stop: StopFlag, codec: Codec, domain: str) -> int:
    """The relay-work store: learns every batch of a world message, logs them, answers with one delta."""
    out = session.declare_publisher(f"{root}/relay/out")
    params = RunConfig(domain).params
    fields: list[CognitiveField] = []  # the one field, made with the first batch
    seq, applied = [0], {}
    log_fd, log_path = tempfile.mkstemp(prefix="falconet-relay-work-", suffix=".log")
    os.unlink(log_path)

    def on_learns(sample: zenoh.Sample) -> None:
        raw = payload_bytes(sample.payload)
        changed: dict[int, None] = {}
        for part in unpack(raw):
            batch = codec.read_learns(part)
            if not fields:
                fields.append(CognitiveField(batch.state_dim, batch.n_actions, params))
            for state, action, q in batch.learns:
                changed[fields[0].learn(state, action, q)] = None
            applied[batch.source] = batch.first + len(batch.learns) - 1
        os.write(log_fd, raw)
        seq[0] += 1
        out.put(codec.delta(seq[0], fields[0], list(changed), applied))

    session.declare_subscriber(f"{root}/relay/in", callback(on_learns))
    serve_until_quit(session, root, "bare/store", stop)
    os.close(log_fd)
    return 0


def work_world(
    session: zenoh.Session, root: str, n_agents: int, seconds: float, members: list[str], codec: Codec, domain: str
) -> int:
    """The relay-work world: steps the domain with the team's actions for `seconds`, relaying learns and
    deltas; puts {"steps": round-trip latencies (s), "cpu_s", "wall_s": the loop's CPU and wall time,
    "env_steps": domain steps} to <root>/floor as JSON (as the floor's world; the rate is env_steps / wall_s,
    as the system counts it: a trial's done round trip is not an env step)."""
    options = RunConfig(domain).world_options
    world = make(domain, **({**options, "n_agents": n_agents} if domain == "echo" else options))
    ids = world.possible_agents
    if len(ids) != n_agents:
        raise ValueError(f"{domain} with options {options} has {len(ids)} agents, not {n_agents}")
    obs_pubs = [session.declare_publisher(f"{root}/obs/{i}") for i in range(n_agents)]
    to_store = session.declare_publisher(f"{root}/relay/in")
    got = threading.Condition()
    acts: dict[int, StepAct] = {}
    learns: list[bytes] = []
    delta: list[bytes] = []  # the store's last answer, not yet sent on
    answered = [True]  # the store has answered the world's last message (none yet: True)

    def on_act(sample: zenoh.Sample) -> None:
        parts = unpack(payload_bytes(sample.payload))
        index = int(str(sample.key_expr).rsplit("/", 1)[1])
        msg = codec.read_act(parts[0])
        with got:
            acts[index] = msg
            learns.extend(parts[1:])
            got.notify()

    def on_delta(sample: zenoh.Sample) -> None:
        with got:
            delta[:] = [payload_bytes(sample.payload)]
            answered[0] = True
            got.notify()

    session.declare_subscriber(f"{root}/act/*", callback(on_act))
    session.declare_subscriber(f"{root}/relay/out", callback(on_delta))
    watch = Membership(session, f"{root}/bare/*")
    missing = watch.wait_for(members, 30.0)
    watch.close()
    steps: list[float] = []
    cpu0, wall0 = time.process_time(), time.perf_counter()
    trial, step, env_steps = 1, 0, 0  # trials count from 1
    observations, infos = world.reset(seed=trial)
    rewards: dict[str, float] = {}
    done = False
    end = time.monotonic() + seconds
    while not missing and time.monotonic() < end:
        with got:
            t0 = time.perf_counter()
            # the team's learns of the last step go to the store while the agents decide (the step waits for its
            # answer too); the delta of the step before rides on these observations
            if learns:
                to_store.put(pack(*learns))
                learns.clear()
                answered[0] = False
            extra = delta[:]
            delta.clear()
            acts.clear()
            for i, agent in enumerate(ids):
                r = float(rewards.get(agent, 0.0))
                o = StepObs(trial, step, r, done, r, observations[agent], infos[agent]["action_mask"])
                obs_pubs[i].put(pack(codec.obs(o, i), *extra))
            if not got.wait_for(lambda: len(acts) == n_agents and answered[0], timeout=2.0):
                break
            steps.append(time.perf_counter() - t0)
            chosen = {ids[i]: a.action or 0 for i, a in acts.items()}  # (a done step's acks: not stepped)
        if done:
            trial, step, done, rewards = trial + 1, 0, False, {}
            observations, infos = world.reset(seed=trial)
            continue
        observations, rewards, terminated, truncated, infos = world.step(chosen)
        step, env_steps = step + 1, env_steps + 1
        done = any(terminated.values()) or any(truncated.values())
    cpu, wall = time.process_time() - cpu0, time.perf_counter() - wall0
    session.put(f"{root}/floor", json.dumps({"steps": steps, "cpu_s": cpu, "wall_s": wall, "env_steps": env_steps}))
    return 0 if steps else 1
