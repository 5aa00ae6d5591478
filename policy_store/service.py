"""The policy-store service: hosts the cognitive fields named by the policy mapping and serves their predicts,
learns, info and stats over Zenoh, with a write-ahead log and snapshots for durability. The entry points are
`PolicyStore` and `main` (``python -m policy_store``); keys, threads, batching and request semantics are in
docs/distributed.md, "Semantics" ("Store threads"), persistence and acknowledgement in docs/failures.md,
"Durable store"."""

from __future__ import annotations

import argparse
import collections
import json
import logging
import queue
import secrets
import threading
import time
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import numpy as np
import zenoh

from policy_store import kernels
from policy_store.field import CognitiveField, SnapshotError
from policy_store.mapping import policy_mapping
from policy_store.params import FieldParams
from policy_store.wal import (
    CREATE,
    WalError,
    WalWriter,
    applied_sources,
    list_logs,
    log_files,
    remove_logs,
    replay_entries,
    snapshot_hash,
    write_atomic,
)
from wire import (
    Delta,
    ErrorReply,
    Info,
    Keys,
    Learn,
    LearnBatch,
    PredictReply,
    PredictRequest,
    Snapshot,
    Stats,
    StopFlag,
    WireError,
    add_zenoh_args,
    callback,
    check_name,
    config_from_args,
    open_session,
    payload_bytes,
)
from wire.cli import DEFAULTS, POLICIES, Exit, add_flag, add_policy_flag, run_service
from wire.codec import DELTA_WEIGHT_BYTES, MAX_DELTA_NODES, check_no_payload
from wire.invalid import InvalidMessages

log = logging.getLogger("falconet.store")

_PREDICT, _LEARN, _INFO, _STATS, _STOP, _LEARNS, _SNAPSHOT = range(7)
SNAPSHOT_SUFFIX = ".field"
MAX_BATCH = 4096
URGENT_MAX = 0.01  # seconds, at least, after which an urgent delta goes out although its step is not complete
URGENT_CAP = 0.1  # seconds, at most, of that wait (it is the field's step period when that is longer)
PERIOD_WEIGHT = 0.1  # weight of the latest interval in the mean step period of a field
TEAM_ABSENCES = 2  # deltas in a row without a source's learns after which it leaves the field's team
INLINE_MAX_NODES = 1000


class PolicyStore:
    """The fields of one run and the request handling; `serve` puts it on a Zenoh session.

    Args:
        keys: the run's key expressions.
        mapping: agent id -> field name (policy_store.mapping.policy_mapping).
        params: FieldParams of fields created here.
        snapshot_dir: where fields are persisted (None: not persisted).
        snapshot_interval: seconds between snapshots of changed fields.
        fresh: start empty: delete the mapping's snapshots and the write-ahead logs in snapshot_dir.
        inline_max_nodes: callbacks handle a request themselves while no field has more nodes (0: never;
            docs/distributed.md, "Store threads").
        wal_fsync: fdatasync the write-ahead log before each reply that acknowledges learns
            (docs/failures.md, "Durable store").
        policy: "replica": publish every field's node deltas for the agents' replicas (docs/distributed.md,
            "Replicas"); "central": agents predict here and no deltas are published.

    Raises ValueError when snapshot_dir holds a corrupt snapshot or log, or the log cannot be started.
    """

    def __init__(
        self,
        keys: Keys,
        mapping: Mapping[str, str],
        params: FieldParams,
        snapshot_dir: str | Path | None = None,
        snapshot_interval: float = DEFAULTS.snapshot_interval,
        fresh: bool = False,
        inline_max_nodes: int = INLINE_MAX_NODES,
        wal_fsync: bool = False,
        policy: str = DEFAULTS.policy,
    ) -> None:
        if policy not in POLICIES:
            raise ValueError(f"--policy must be one of {', '.join(POLICIES)}, got {policy!r}")
        self.policy = policy
        self.incarnation = secrets.randbits(63)  # tells replicas that a restarted store's deltas start anew
        self.applied: dict[str, int] = {}  # learn source -> number of its last learn applied
        self._seq: dict[str, int] = {}  # field -> sequence number of its last delta
        self._changed: dict[str, dict[int, None]] = {}  # field -> nodes changed since its last delta, in order
        self._touched: dict[str, dict[str, int]] = {}  # field -> sources of the learns since its last delta
        # the team of a step: source -> deltas in a row without its learns (it leaves the team at TEAM_ABSENCES)
        self._team: dict[str, dict[str, int]] = {}
        self._latest: dict[str, dict[str, tuple[int, int]]] = {}  # field -> source -> latest (trial, step) sent
        self._finished: dict[str, dict[str, int]] = {}  # field -> source -> trial whose last learns it has sent
        self._open: dict[str, tuple[tuple[int, int], bool]] = {}  # field -> (step, strict) the next delta closes
        self._missing: dict[str, set[str]] = {}  # field -> sources of the team the open step still waits for
        self._period: dict[str, float] = {}  # field -> mean seconds between the deltas of complete steps
        self._closed_at: dict[str, float] = {}  # field -> when its last complete step's delta went out
        self._closed: dict[str, tuple[int, int]] = {}  # field -> the step its last delta closed
        self._urgent: dict[str, tuple[float, float]] = {}  # field -> (since, deadline) of a delta a replica waits for
        self.urgent_max = 0.0  # serve: URGENT_MAX (0: urgent deltas go out at once)
        self.published_by: collections.Counter[str] = collections.Counter()  # why each delta went out
        self._urgent_due = threading.Event()  # wakes the thread that publishes urgent deltas at their deadline
        self._published_n: dict[str, int] = {}  # field -> committed nodes as of its last delta
        self._publish: Callable[[str, bytes], None] | None = None  # (field, payload): set by serve
        self.deltas = self.skipped = 0  # deltas published; numbered learns skipped as already applied
        self.out_of_order = 0  # learn batches dropped because their source's earlier learns had not come
        self.keys = keys
        self.mapping = {check_name("agent id", a): check_name("field name", f) for a, f in mapping.items()}
        if not self.mapping:
            raise ValueError("the policy mapping names no agent")
        self.params = params
        self.snapshot_dir = Path(snapshot_dir) if snapshot_dir else None
        self.snapshot_interval = float(snapshot_interval)
        self.fields: dict[str, CognitiveField] = {}
        self.learns = self.predicts = self.batches = self.piggybacked = self.inline = 0
        self.invalid = InvalidMessages(log)  # requests and learns rejected (counted in Stats.invalid)
        self.inline_max_nodes = int(inline_max_nodes)
        self._dirty: set[str] = set()
        self._agent_keys: dict[str, str] = {}
        self._queue: queue.SimpleQueue = queue.SimpleQueue()
        self._worker: threading.Thread | None = None
        self._busy = threading.Lock()  # held by whoever handles requests: a callback inline, or the worker
        self._mu = threading.Lock()  # guards _queued
        self._queued = 0  # requests put on the queue and not handled yet
        self._small = True  # no field has more than inline_max_nodes nodes
        self.wal_fsync = bool(wal_fsync)
        self.wal_error = ""  # why the log could not be written (then every reply is an error)
        self.replayed = 0  # learns replayed from the log at start
        self._wal: WalWriter | None = None
        self._generation = 0  # of the current log file
        self._snap_hash: dict[str, str] = {}  # field -> snapshot_hash of its snapshot file
        self._params_dict = params.to_dict()
        self._on_fatal: Callable[[str], None] = lambda reason: None
        if self.snapshot_dir is not None:
            try:
                self.snapshot_dir.mkdir(parents=True, exist_ok=True)
                if fresh:
                    self._clear()
                else:
                    self._load()
                self._rotate()  # the first log (and the replayed learns into snapshots)
            except OSError as exc:
                raise ValueError(f"cannot start persistence in {self.snapshot_dir}: {exc}") from None
        self._update_small()

    # ------------------------------------------------------------------ Zenoh side

    def serve(self, session: zenoh.Session, stop: StopFlag) -> None:
        """Declare everything, run the worker until `stop`, then finalise pending queries and snapshot."""
        k = self.keys
        arrive = self._arrive
        entities: list[zenoh.Queryable | zenoh.Subscriber | zenoh.Publisher] = [
            session.declare_queryable(k.predict_all, callback(lambda q: arrive((_PREDICT, q)))),
            session.declare_queryable(k.info_all, callback(lambda q: arrive((_INFO, q)))),
            session.declare_queryable(k.stats, callback(lambda q: arrive((_STATS, q)))),
            session.declare_subscriber(
                k.learn_all, callback(lambda s: arrive((_LEARN, str(s.key_expr), payload_bytes(s.payload))))
            ),
            session.declare_subscriber(
                k.learns_all, callback(lambda s: arrive((_LEARNS, str(s.key_expr), payload_bytes(s.payload))))
            ),
            session.declare_queryable(k.snapshot_all, callback(lambda q: arrive((_SNAPSHOT, q)))),
        ]
        if self.policy == "replica":
            # DROP: a callback must never block on Zenoh; a lost delta is a gap, which a snapshot repairs
            publishers = {
                name: session.declare_publisher(k.delta(name), congestion_control=zenoh.CongestionControl.DROP)
                for name in sorted(set(self.mapping.values()))
            }
            entities += publishers.values()
            self._publish = lambda name, payload: publishers[name].put(payload)
        stop.on_set(lambda: self._queue.put((_STOP,)))
        if self.policy == "replica":
            self.urgent_max = URGENT_MAX
            stop.on_set(self._urgent_due.set)
            threading.Thread(target=self._publish_urgent, args=(stop,), name="store-urgent", daemon=True).start()
        self._on_fatal = stop.set
        self._worker = threading.Thread(target=self._work, name="store-worker", daemon=True)
        self._worker.start()
        kernels.compiled()  # loaded before the store declares itself ready, not at the first field's creation
        token = session.liveliness().declare_token(k.alive_store)
        log.info(
            "serving %d agent(s) on %d field name(s) under %s/store/, policy %s, incarnation %d (fields loaded: %s)",
            len(self.mapping),
            len(set(self.mapping.values())),
            k.root,
            self.policy,
            self.incarnation,
            sorted(self.fields) or "none",
        )
        try:
            stop.wait(None)
        finally:
            token.undeclare()
            self._queue.put((_STOP,))
            self._worker.join(timeout=30)
            for entity in entities:
                entity.undeclare()
            with self._busy:
                self._finalise_pending()
                self.close()
            log.info(
                "stopped (%s): %d learns (%d inside predicts, %d skipped as applied before), %d predicts, "
                "%d deltas (%s); %d requests handled inline, %d batches by the worker; nodes %s",
                stop.reason,
                self.learns,
                self.piggybacked,
                self.skipped,
                self.predicts,
                self.deltas,
                ", ".join(f"{n} {reason}" for reason, n in sorted(self.published_by.items())) or "none",
                self.inline,
                self.batches,
                self.node_counts(),
            )

    def _arrive(self, item: tuple) -> None:
        """A direct callback's request: handled here when cheap and in order (docs/distributed.md), else queued."""
        with self._mu:
            if not (self._queued == 0 and self._small and self._busy.acquire(blocking=False)):
                self._queued += 1
                self._queue.put(item)
                return
        try:
            self.inline += 1
            self.handle([item])
        except Exception:
            log.exception("store: inline request failed")
        finally:
            self._busy.release()

    def _update_small(self) -> None:
        limit = self.inline_max_nodes
        self._small = limit > 0 and all(f.n_nodes <= limit for f in self.fields.values())

    def _work(self) -> None:
        next_snapshot = time.monotonic() + self.snapshot_interval
        while True:
            timeout = max(0.0, next_snapshot - time.monotonic()) if self.snapshot_dir else None
            try:
                batch = [self._queue.get(timeout=timeout)]
            except queue.Empty:
                batch = []
            while len(batch) < MAX_BATCH:
                try:
                    batch.append(self._queue.get_nowait())
                except queue.Empty:
                    break
            stopping = any(item[0] == _STOP for item in batch)
            work = [item for item in batch if item[0] != _STOP]
            if work:
                with self._busy:
                    try:
                        self.batches += 1
                        self.handle(work)
                    except Exception:
                        log.exception("store worker: batch failed")
                with self._mu:
                    self._queued -= len(work)
            if self.snapshot_dir is not None and time.monotonic() >= next_snapshot:
                with self._busy:
                    self.snapshot()
                next_snapshot = time.monotonic() + self.snapshot_interval
            if stopping:
                return

    def _finalise_pending(self) -> None:
        """Queries still queued at shutdown get an error reply, so no caller waits for its timeout."""
        while True:
            try:
                item = self._queue.get_nowait()
            except queue.Empty:
                return
            if item[0] in (_PREDICT, _INFO, _STATS, _SNAPSHOT):
                _reply_err(item[1], "policy store is shutting down")

    # ------------------------------------------------------------------ request handling (worker thread)

    def handle(self, batch: list[tuple]) -> None:
        """Handle a batch in arrival order (docs/distributed.md, "Store threads"); public so tests can drive it without Zenoh.

        The caller holds the handling lock (or is the only thread, as in tests).
        """
        pending: dict[str, list[tuple[Any, np.ndarray]]] = {}
        standalone = False  # a learn or predict whose learns no delta acknowledges was applied
        for item in batch:
            kind = item[0]
            standalone = standalone or kind in (_PREDICT, _LEARN)
            if kind == _PREDICT:
                query = item[1]
                try:
                    key = str(query.key_expr)
                    agent = self._agent_of(key, "store/predict")
                    req = PredictRequest.decode(query.payload, key)
                    name = self._field_for(agent, req.state_dim, req.n_actions)
                except Exception as exc:
                    self.invalid.record("predict", str(query.key_expr), exc)
                    self._send_err(query, str(exc))
                    continue
                if req.learns:  # the agent's learns since its last predict come first
                    if name in pending:
                        self._flush(name, pending.pop(name))
                    for learned in req.learns:
                        self._learn(name, learned.state, learned.action, learned.q)
                    self.piggybacked += len(req.learns)
                pending.setdefault(name, []).append((query, req.state))
            elif kind == _LEARN:
                _, key, payload = item
                try:
                    agent = self._agent_of(key, "store/learn")
                    msg = Learn.decode(payload, key)
                    name = self._field_for(agent, msg.state_dim, msg.n_actions)
                    if name in pending:
                        self._flush(name, pending.pop(name))
                    self._learn(name, msg.state, msg.action, msg.q)
                except Exception as exc:
                    self.invalid.record("learn", key, exc)
                    continue
            elif kind == _LEARNS:
                _, key, payload = item
                try:
                    agent = self._agent_of(key, "store/learns")
                    batch_msg = LearnBatch.decode(payload, key)
                    name = self._field_for(agent, batch_msg.state_dim, batch_msg.n_actions)
                except Exception as exc:
                    self.invalid.record("learn batch", key, exc)
                    continue
                if name in pending:
                    self._flush(name, pending.pop(name))
                self._learn_batch(name, batch_msg)
            elif kind == _SNAPSHOT:
                self._snapshot_reply(item[1])
            elif kind == _INFO:
                self._info(item[1])
            elif kind == _STATS:
                self._stats(item[1])
        for name, items in pending.items():
            self._flush(name, items)
        if standalone:  # standalone learns after the last reply (numbered ones wait for the write of their delta)
            self._durable()
        self._publish_ready()
        if self._small:
            self._update_small()

    def _learn(self, name: str, state: np.ndarray, action: int, q: float, source: str = "", number: int = 0) -> None:
        """Apply one learn to field `name` and log it; in replica policy, note the node it changed."""
        j = self.fields[name].learn(state, action, q)
        if self._wal is not None:
            self._wal.learn(name, state, action, q, source, number)
        self.learns += 1
        self._dirty.add(name)
        if self.policy == "replica":
            self._changed.setdefault(name, {})[j] = None

    def _learn_batch(self, name: str, msg: LearnBatch) -> None:
        """A replica's numbered learns, in order, skipping those of its source applied before (a resend). A batch
        that does not continue its source's learns waits for the replica to send the missing ones again (it does
        after a snapshot); a source not seen before starts where its first batch does."""
        known = self.applied.get(msg.source)
        if known is not None and msg.first > known + 1:
            self.out_of_order += 1
            log.info(
                "learns %d..%d of source %s come before %d..%d; dropped until the replica sends them again",
                msg.first,
                msg.first + len(msg.learns) - 1,
                msg.source,
                known + 1,
                msg.first - 1,
            )
            return
        if self.policy == "replica":
            self._note_step(name, msg)
        last = msg.first - 1 if known is None else known
        for number, learned in enumerate(msg.learns, msg.first):
            if number <= last:
                self.skipped += 1
                continue
            self._learn(name, learned.state, learned.action, learned.q, msg.source, number)
            last = number
        self.applied[msg.source] = last
        if self.policy == "replica":
            self._changed.setdefault(name, {})
            self._touched.setdefault(name, {})[msg.source] = last
            if msg.urgent:
                self._mark_urgent(name)

    def _note_step(self, name: str, msg: LearnBatch) -> None:
        """Where the batch's source is in the field's steps, before its learns are applied: the step its
        field's next delta closes (docs/distributed.md, "Replicas") opens with the first learns since the last
        delta, and waits for every source of the team that has sent no learns of it or a later step (nor the
        last learns of its trial). A field's first step, whose team is not known yet, closes when learns of a
        later step come; a source's second batch since the last delta makes the delta urgent (its replica
        may wait for the first)."""
        step = (msg.trial, msg.step)
        team = self._team.get(name)
        opened = self._open.get(name)
        if not team and opened is not None and step > opened[0]:
            self._publish_deltas([name], "first step")
            opened = None
        if msg.source in self._touched.get(name, ()):
            self._mark_urgent(name)
        latest = self._latest.setdefault(name, {})
        if step > latest.get(msg.source, (-1, -1)):
            latest[msg.source] = step
        if msg.last:
            self._finished.setdefault(name, {})[msg.source] = msg.trial
        if opened is None:
            closed = self._closed.get(name)
            opened = self._open[name] = (step, False) if closed is None or step > closed else (closed, True)
            team = self._team.get(name, {})
            self._missing[name] = {source for source in team if self._behind(name, source, opened)}
        else:
            missing = self._missing[name]
            if msg.source in missing and not self._behind(name, msg.source, opened):
                missing.discard(msg.source)

    def _behind(self, name: str, source: str, opened: tuple[tuple[int, int], bool]) -> bool:
        """Whether the open step still waits for `source`: its latest learns are of an earlier step (or, strict,
        of the step the last delta closed) and it has not sent the last learns of that step's trial."""
        (trial, step), strict = opened
        latest = self._latest.get(name, {}).get(source, (-1, -1))
        if latest > (trial, step) or (latest == (trial, step) and not strict):
            return False
        return self._finished.get(name, {}).get(source) != trial

    def _mark_urgent(self, name: str) -> None:
        """A replica waits for the field's next delta: it goes out when its step is complete, or urgent_max (or
        the field's step period, when longer, up to URGENT_CAP) after the first mark (docs/distributed.md,
        "Replicas")."""
        if name in self._urgent:
            return
        now = time.monotonic()
        wait = min(URGENT_CAP, max(self.urgent_max, self._period.get(name, 0.0))) if self.urgent_max else 0.0
        self._urgent[name] = (now, now + wait)
        if wait:
            self._urgent_due.set()

    def _ready_fields(self) -> list[tuple[str, str]]:
        """The changed fields whose delta goes out now, with the reason (docs/distributed.md, "Replicas"): every
        source of the team has sent its learns of the open step (the step is complete), or its urgent deadline
        has passed, or no source numbers the learns (not coalesced)."""
        ready = []
        for name in self._changed:
            due = self._urgent.get(name, (0.0, None))[1]
            if not self._touched.get(name):
                ready.append((name, "unnumbered"))
            elif self._team.get(name) and not self._missing.get(name):
                ready.append((name, "complete"))
            elif due is not None and time.monotonic() >= due:
                ready.append((name, "urgent"))
        return ready

    def _publish_urgent(self, stop: StopFlag) -> None:
        """Thread: publish each urgent delta whose step has not completed by its deadline (_mark_urgent)."""
        timeout: float | None = None  # until the earliest deadline (None: no field is urgent)
        while not stop.is_set():
            self._urgent_due.wait(timeout)  # a field newly urgent (its deadline may be the earliest) or a deadline
            self._urgent_due.clear()
            with self._busy:
                self._publish_ready()
                due = min((deadline for _, deadline in self._urgent.values()), default=None)
            timeout = None if due is None else max(0.0, due - time.monotonic())

    def _publish_ready(self) -> None:
        for name, reason in self._ready_fields():
            self._publish_deltas([name], reason)

    def _publish_deltas(self, names: list[str] | None = None, reason: str = "snapshot") -> None:
        """Publish what changed in each field (of `names`; None: every field) since its last delta, once it is in
        the log (in pieces of at most MAX_DELTA_NODES nodes and DELTA_WEIGHT_BYTES of weights, each with the
        field's next sequence number); `reason` is counted in published_by."""
        if not self._changed or not self._durable():
            return
        for name in list(self._changed) if names is None else names:
            nodes = self._changed.pop(name, None)
            if nodes is None:
                continue
            self.published_by[reason] += 1
            sources = self._touched.pop(name, {})
            self._urgent.pop(name, None)
            self._next_team(name, sources, reason)
            field = self.fields[name]
            order = list(nodes)
            n = self._published_n.get(name, 0)
            width = field.state_dim + field.n_actions + 2
            size = max(1, min(MAX_DELTA_NODES, DELTA_WEIGHT_BYTES // (8 * width)))
            for start in range(0, max(len(order), 1), size):
                part = order[start : start + size]
                n = max([n, *(j + 1 for j in part)])
                seq = self._seq[name] = self._seq.get(name, 0) + 1
                msg = Delta(
                    name,
                    self.incarnation,
                    seq,
                    field.state_dim,
                    field.n_actions,
                    n,
                    np.array(part, np.uint32),
                    np.array([field.node_weights(j) for j in part]).reshape(len(part), width),
                    sources if start == 0 else {},
                )
                self.deltas += 1
                if self._publish is not None:
                    try:
                        self._publish(name, msg.encode())
                    except Exception as exc:  # the replicas see the gap and fetch a snapshot
                        log.warning("delta %d of field %r not published: %s", seq, name, exc)
            self._published_n[name] = n

    def _next_team(self, name: str, sources: Mapping[str, int], reason: str) -> None:
        """After a delta of `name` with the learns of `sources`: they are in the team of its next step, and a
        source absent from TEAM_ABSENCES deltas in a row leaves it; the step period's mean is updated when the
        delta closed a complete step."""
        team = self._team.setdefault(name, {})
        for source in list(team):
            if source not in sources:
                team[source] += 1
                if team[source] >= TEAM_ABSENCES:
                    del team[source]
                    self._latest.get(name, {}).pop(source, None)
                    self._finished.get(name, {}).pop(source, None)
        team.update(dict.fromkeys(sources, 0))
        opened = self._open.pop(name, None)
        self._missing.pop(name, None)
        if opened is not None:
            self._closed[name] = opened[0]
        if reason == "complete":
            now = time.monotonic()
            before = self._closed_at.get(name)
            if before is not None:
                mean = self._period.get(name, now - before)
                self._period[name] = mean + PERIOD_WEIGHT * (now - before - mean)
            self._closed_at[name] = now

    def _snapshot_reply(self, query: Any) -> None:
        """The agent's field as it is after every delta published so far, with that delta's sequence number and
        the learns applied of the agent's sources (replica.Replica names them `<agent>.<suffix>`)."""
        key = str(query.key_expr)
        try:
            check_no_payload(query.payload, key, "snapshot")
            agent = self._agent_of(key, "store/snapshot")
            name = self._field_name(agent)
        except ValueError as exc:
            self.invalid.record("snapshot request", key, exc)
            self._send_err(query, str(exc))
            return
        self._durable()
        self._publish_deltas()
        field = self.fields.get(name)
        blob = field.to_bytes() if field is not None else b""
        mine = {source: n for source, n in self.applied.items() if source.startswith(f"{agent}.")}
        self._send(query, Snapshot(name, self.incarnation, self._seq.get(name, 0), blob, mine).encode())

    def _agent_of(self, key: str, section: str) -> str:
        """Keys.agent_of, remembered for the mapping's agents (a request's key is one of a few)."""
        agent = self._agent_keys.get(key)
        if agent is None:
            agent = self.keys.agent_of(key, section)
            if agent in self.mapping:
                self._agent_keys[key] = agent
        return agent

    def _flush(self, name: str, items: list[tuple[Any, np.ndarray]]) -> None:
        field = self.fields[name]
        try:  # one request alone (the usual case): predict, the in-process runner's own call; else one pass
            qs = (
                [field.predict(items[0][1])]
                if len(items) == 1
                else field.predict_many(np.stack([state for _, state in items]))
            )
        except Exception as exc:  # cannot happen for checked states; never leave a query unanswered
            log.exception("predict_many on %s failed", name)
            for query, _ in items:
                self._send_err(query, f"predict failed: {exc}")
            return
        n = field.n_nodes
        for (query, _), q in zip(items, qs):
            self._send(query, PredictReply(q, name, n).encode())
        self.predicts += len(items)

    def _durable(self) -> bool:
        """Write the logged entries not written yet (one write); False once the log cannot be written (the
        store then stops: docs/failures.md, "Durable store")."""
        wal = self._wal
        if wal is not None and wal.pending and not self.wal_error:
            try:
                wal.commit()
            except OSError as exc:
                self.wal_error = f"the policy store cannot write its write-ahead log {wal.path}: {exc}"
                log.error("%s; stopping (the learns of this write are not acknowledged)", self.wal_error)
                self._on_fatal(self.wal_error)
        return not self.wal_error

    def _send(self, query: Any, payload: bytes) -> None:
        """Reply once every learn applied so far is in the log (which acknowledges them), else an error."""
        if self._durable():
            _reply(query, payload)
        else:
            _reply_err(query, self.wal_error)

    def _send_err(self, query: Any, message: str) -> None:
        self._durable()
        _reply_err(query, message)

    def _info(self, query: Any) -> None:
        key = str(query.key_expr)
        try:
            check_no_payload(query.payload, key, "info")
            agent = self.keys.agent_of(key, "store/info")
            name = self._field_name(agent)
        except ValueError as exc:
            self.invalid.record("info request", key, exc)
            self._send_err(query, str(exc))
            return
        params = self.fields[name].params if name in self.fields else self.params
        self._send(query, Info(agent, name, params.to_dict()).encode())

    def _stats(self, query: Any) -> None:
        key = str(query.key_expr)
        try:
            check_no_payload(query.payload, key, "stats")
        except WireError as exc:
            self.invalid.record("stats request", key, exc)
            self._send_err(query, str(exc))
            return
        self._send(query, Stats(self.node_counts(), self.learns, self.predicts, self.invalid.count).encode())

    def _field_name(self, agent: str) -> str:
        try:
            return self.mapping[agent]
        except KeyError:
            raise ValueError(
                f"agent {agent!r} is not in this store's policy mapping ({', '.join(sorted(self.mapping))})"
            ) from None

    def _field_for(self, agent: str, state_dim: int, n_actions: int) -> str:
        name = self._field_name(agent)
        field = self.fields.get(name)
        if field is None:
            self.fields[name] = CognitiveField(state_dim, n_actions, self.params)
            self._dirty.add(name)
            if self._wal is not None:
                self._wal.create_field(name, state_dim, n_actions, self._params_dict)
            log.info("field %r created for agent %r: state_dim %d, n_actions %d", name, agent, state_dim, n_actions)
        elif (field.state_dim, field.n_actions) != (state_dim, n_actions):
            raise ValueError(
                f"field {name!r} has state_dim {field.state_dim} and n_actions {field.n_actions}; "
                f"agent {agent!r} sent state_dim {state_dim} and n_actions {n_actions}"
            )
        return name

    def node_counts(self) -> dict[str, int]:
        """Committed nodes of every field the mapping names (0 for a field not created yet)."""
        return {
            name: (self.fields[name].n_nodes if name in self.fields else 0)
            for name in sorted(set(self.mapping.values()))
        }

    # ------------------------------------------------------------------ persistence

    def snapshot(self) -> list[Path]:
        """Write every changed field atomically and go on logging in a new file (docs/failures.md, "Durable store");
        returns the snapshot files written. A failure is logged; the older logs are then kept, so nothing is lost."""
        if self.snapshot_dir is None or not self._dirty:
            return []
        try:
            return self._rotate()
        except OSError as exc:
            log.error(
                "snapshot in %s failed: %s (learns are still logged to %s)",
                self.snapshot_dir,
                exc,
                self._wal.path if self._wal else "nothing",
            )
            return []

    def close(self) -> None:
        """The final snapshot; once every field is in its snapshot the logs are removed (nothing to replay)."""
        if self.snapshot_dir is None:
            return
        self.snapshot()
        if self._wal is not None and not self._dirty:
            self._wal.close()
            self._wal = None
            remove_logs(self._snapshots, self._generation + 1)

    @property
    def _snapshots(self) -> Path:
        """The snapshot/WAL directory; only persistence code asks, and only when there is one."""
        if self.snapshot_dir is None:
            raise RuntimeError("the store runs without a snapshot directory")
        return self.snapshot_dir

    def _rotate(self) -> list[Path]:
        """policy_store.wal's rotation: the next log (its base: every field's snapshot hash after this
        snapshot), the changed fields' snapshots, then, if all were written, the older logs removed."""
        self._durable()
        blobs = {name: self.fields[name].to_bytes() for name in sorted(self._dirty)}
        hashes = {name: snapshot_hash(blob) for name, blob in blobs.items()}
        writer = WalWriter.start(
            self._snapshots, self._generation + 1, {**self._snap_hash, **hashes}, self.wal_fsync, self.applied
        )
        if self._wal is not None:
            self._wal.close()
        self._wal, self._generation = writer, self._generation + 1
        written, failed = [], set()
        for name, blob in blobs.items():
            path = self._snapshots / f"{name}{SNAPSHOT_SUFFIX}"
            try:
                write_atomic(path, blob)
            except OSError as exc:
                log.error("snapshot of field %r to %s failed: %s", name, path, exc)
                failed.add(name)
                continue
            self._snap_hash[name] = hashes[name]
            written.append(path)
        self._dirty = failed
        if not failed:
            remove_logs(self._snapshots, self._generation)
        log.debug("snapshot: %s; logging to %s", [p.name for p in written], writer.path.name)
        return written

    def _clear(self) -> None:
        """`fresh`: delete the mapping's snapshots and every log, so no later start can see them."""
        paths = [self._snapshots / f"{name}{SNAPSHOT_SUFFIX}" for name in sorted(set(self.mapping.values()))]
        removed = [p for p in paths if p.exists()] + [p for _, p in log_files(self._snapshots)]
        for path in removed:
            path.unlink()
        if removed:
            log.info("fresh start: deleted %s", ", ".join(p.name for p in removed))

    def _load(self) -> None:
        """The mapping's snapshots, then the logged entries they miss (policy_store.wal, Recovery)."""
        names = set(self.mapping.values())
        others: dict[str, str] = {}  # hashes of the snapshots of other fields: which of their learns are in them
        for path in sorted(self._snapshots.glob(f"*{SNAPSHOT_SUFFIX}")):
            name = path.name[: -len(SNAPSHOT_SUFFIX)]
            if name not in names:
                log.warning("snapshot %s names no field of this mapping; not loaded", path)
                others[name] = snapshot_hash(path.read_bytes())
                continue
            try:
                blob = path.read_bytes()
                field = CognitiveField.from_bytes(blob)
            except (OSError, SnapshotError) as exc:
                raise ValueError(f"cannot load snapshot {path}: {exc}") from None
            if field.params != self.params:
                log.warning(
                    "field %r: the snapshot's FieldParams differ from the given ones; the snapshot's are kept", name
                )
            self.fields[name] = field
            self._snap_hash[name] = snapshot_hash(blob)
            log.info("field %r loaded from %s: %d nodes", name, path, field.n_nodes)
        logs = list_logs(self._snapshots)  # WalError is a ValueError naming file and offset
        self._generation = max((lf.generation for lf in logs), default=0)
        for lf in logs:
            if lf.torn:
                log.warning(
                    "write-ahead log %s: %s; dropped (a write the crash interrupted: never acknowledged)",
                    lf.path,
                    lf.torn,
                )
        entries = replay_entries(logs, {**others, **self._snap_hash})
        self.applied = applied_sources(logs)
        foreign = sorted({entry[1] for _, _, entry in entries} - names)
        if foreign:
            raise WalError(
                f"write-ahead logs in {self.snapshot_dir} hold learns of field(s) {', '.join(foreign)}, "
                f"which this store's policy mapping does not name ({', '.join(sorted(names))}); start "
                f"with the mapping that wrote them, or with --fresh"
            )
        for lf, off, entry in entries:
            try:
                self._replay(entry)
            except ValueError as exc:
                raise WalError(
                    f"write-ahead log {lf.path}: byte offset {off}: cannot replay {entry[:2]}: {exc}"
                ) from None
        if logs:
            log.info(
                "replayed %d learn(s) from %s: nodes %s",
                self.replayed,
                ", ".join(lf.path.name for lf in logs),
                self.node_counts(),
            )

    def _replay(self, entry: tuple) -> None:
        kind, name = entry[0], entry[1]
        if kind == CREATE:
            _, _, state_dim, n_actions, params = entry
            if name in self.fields:
                raise ValueError(f"field {name!r} is created twice")
            field_params = FieldParams.from_dict(params)
            if field_params != self.params:
                log.warning("field %r: the logged FieldParams differ from the given ones; the logged are kept", name)
            self.fields[name] = CognitiveField(state_dim, n_actions, field_params)
        else:
            field = self.fields.get(name)
            if field is None:
                raise ValueError(f"a learn of field {name!r}, which no snapshot or earlier entry creates")
            action, q, state = entry[2:5]
            field.learn(np.frombuffer(state, "<f8"), action, q)
            self.replayed += 1
        self._dirty.add(name)


def _reply(query: Any, payload: bytes) -> None:
    try:
        with query:
            query.reply(query.key_expr, payload)
    except Exception as exc:  # the querier may have timed out and gone
        log.debug("reply failed: %s", exc)


def _reply_err(query: Any, message: str) -> None:
    try:
        with query:
            query.reply_err(ErrorReply(message).encode())
    except Exception as exc:
        log.debug("error reply failed: %s", exc)


def run(conf: zenoh.Config, store: PolicyStore, stop: StopFlag) -> int:
    """The store process: one session, served until `stop` is set; 1 if the write-ahead log failed."""
    with open_session(conf) as session:
        store.serve(session, stop)
    return Exit.FAILED if store.wal_error else Exit.OK


def parse_sharing(text: str) -> str | dict[str, list[str]]:
    """--sharing: 'shared', 'individual', or JSON groups {"field": ["agent", ...]}."""
    text = text.strip()
    if text.startswith("{"):
        try:
            groups = json.loads(text)
        except json.JSONDecodeError as exc:
            raise ValueError(f"--sharing groups are not valid JSON: {exc}") from None
        if not isinstance(groups, dict) or not all(isinstance(v, list) for v in groups.values()):
            raise ValueError('--sharing groups must be a JSON object {"field": ["agent", ...]}')
        return groups
    return text


def parse_params(text: str | None) -> FieldParams:
    """--params: FieldParams.to_dict() as JSON, or @FILE holding it; None gives FieldParams' defaults."""
    if not text:
        return FieldParams()
    if text.startswith("@"):
        try:
            text = Path(text[1:]).read_text()
        except OSError as exc:
            raise ValueError(f"--params: cannot read {text[1:]}: {exc}") from None
    try:
        data = json.loads(text)
    except json.JSONDecodeError as exc:
        raise ValueError(f"--params is not valid JSON: {exc}") from None
    if not isinstance(data, dict):
        raise ValueError("--params must be a JSON object of FieldParams values")
    return FieldParams.from_dict(data)


def build_parser(prog: str = "python -m policy_store") -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog=prog,
        description="The policy store: hosts the cognitive fields of a run and serves "
        "predict, learn, info and stats over Zenoh.",
    )
    p.add_argument("--agents", required=True, help="comma-separated agent ids, in the world's possible_agents order")
    p.add_argument(
        "--sharing",
        default="shared",
        help='shared, individual, or JSON groups {"field": ["agent", ...]} (default shared)',
    )
    p.add_argument(
        "--params", default=None, metavar="JSON|@FILE", help="FieldParams as JSON (default: FieldParams' defaults)"
    )
    p.add_argument(
        "--snapshot-dir",
        default=None,
        help="persist fields here: snapshots plus a write-ahead log of every learn, replayed at start "
        "(default: not persisted)",
    )
    add_flag(p, "snapshot_interval")
    p.add_argument(
        "--fresh",
        action="store_true",
        help="start empty: delete the mapping's snapshots and the write-ahead logs in --snapshot-dir",
    )
    p.add_argument(
        "--wal-fsync",
        action="store_true",
        help="fdatasync the write-ahead log before each reply that acknowledges learns: survives an OS "
        "crash or power loss too (without it, a kill of the store loses no acknowledged learn)",
    )
    p.add_argument(
        "--inline-max-nodes",
        type=int,
        default=INLINE_MAX_NODES,
        metavar="N",
        help=f"callbacks answer requests themselves while no field has more than N nodes; 0: always hand "
        f"requests to the worker thread (default {INLINE_MAX_NODES})",
    )
    add_policy_flag(
        p,
        "replica: publish every field's node deltas for the agents' replicas; central: agents predict here and no "
        "deltas are published",
    )
    add_zenoh_args(p)
    return p


def _prepare(args: argparse.Namespace) -> Callable[[StopFlag], int]:
    """Validate the arguments and load the store (ValueError naming what is wrong); returns its body."""
    keys = Keys(args.run)
    agents = [a.strip() for a in args.agents.split(",") if a.strip()]
    mapping = policy_mapping(agents, parse_sharing(args.sharing))
    store = PolicyStore(
        keys,
        mapping,
        parse_params(args.params),
        args.snapshot_dir,
        args.snapshot_interval,
        args.fresh,
        args.inline_max_nodes,
        args.wal_fsync,
        args.policy,
    )
    conf = config_from_args(args)
    return lambda stop: run(conf, store, stop)


def main(argv: list[str] | None = None, prog: str = "python -m policy_store") -> int:
    return run_service(build_parser(prog), argv, "store", _prepare, log)


__all__ = ["PolicyStore", "run", "main", "SNAPSHOT_SUFFIX", "parse_sharing", "parse_params"]
