"""Replica: an agent's own copy of its field, which it predicts with, kept equal to the store's field by the
store's node deltas (a snapshot after a gap or a store restart), and the sender of the agent's numbered learns
to the store, the single writer, resent until a delta or snapshot shows them applied (docs/distributed.md,
"Replicas")."""

from __future__ import annotations

import collections
import logging
import secrets
import threading
from collections.abc import Callable

import numpy as np
import zenoh

from policy_store import aot, kernels
from policy_store.client import direct_callback, error_text, is_timeout
from policy_store.field import CognitiveField, SnapshotError
from policy_store.params import FieldParams
from wire import Delta, Keys, LearnBatch, Learned, Snapshot, WireError, callback, payload_bytes
from wire.codec import MAX_LEARNS
from wire.invalid import InvalidMessages

log = logging.getLogger("falconet.replica")

RESYNC_RETRY = 0.5  # seconds before a snapshot that found no store is asked for again


class Replica:
    """The replica of `field_name` in one agent process, on an open session.

    The field interface of a learner: `predict` is local; `learn` numbers the learn (per `source`, a name unique
    to this process) and keeps it until `flush` puts the kept ones as one LearnBatch on store/learns/<agent>.
    A learn stays unacknowledged until a delta (its `applied`) or a snapshot shows it applied; `resync` (the
    store came back) fetches a snapshot, then sends every unacknowledged learn again, and the store skips those
    it has. `lag` is the count of this process's learns the replica does not reflect yet.

    Every method and callback runs under `lock` (the agent node's), and `on_change` is called under it after
    each delta or snapshot applied, so the node can go on with an observation that waited for the replica.
    """

    def __init__(
        self,
        session: zenoh.Session,
        keys: Keys,
        agent: str,
        field_name: str,
        params: FieldParams,
        lock: threading.RLock,
        on_change: Callable[[], None],
        invalid: InvalidMessages,
        timeout: float = 10.0,
    ) -> None:
        kernels.compiled()  # loaded here, before the agent declares itself ready, not at its first observation
        if aot.mode().module is None:
            log.warning("agent %s runs its kernels on numba JIT: %s", agent, aot.mode().reason)
        self.agent, self.field_name, self.params = agent, field_name, params
        self.source = f"{agent}.{secrets.token_hex(6)}"
        self.field: CognitiveField | None = None
        self.incarnation: int | None = None  # of the store whose deltas this replica follows
        self.seq = 0  # the field's last delta applied
        self.synced = False  # a snapshot was applied: the replica follows the store
        self.numbered = 0  # this process's learns so far
        self.reflected = 0  # of those, the ones the replica reflects
        self.deltas = self.snapshots = self.gaps = self.resent = 0
        self._lock, self._on_change, self.invalid = lock, on_change, invalid
        self._unsent: list[Learned] = []
        self._unacked: collections.deque[tuple[int, Learned]] = collections.deque()  # (number, learn), sent
        self._buffer: list[Delta] = []  # deltas that came while a snapshot is fetched
        self._fetching = False
        self._resend_due = False  # a resync is asked for: resend the unacknowledged learns after its snapshot
        self._timer: threading.Timer | None = None
        self._closed = False
        self._delta_key = keys.delta(field_name)
        self._snapshot_key = keys.snapshot(agent)
        self._querier = session.declare_querier(self._snapshot_key, timeout=float(timeout))
        self._publisher = session.declare_publisher(
            keys.learns(agent), congestion_control=zenoh.CongestionControl.BLOCK
        )
        self._sub = session.declare_subscriber(self._delta_key, callback(self._on_delta))

    # ------------------------------------------------------------------ the field interface

    @property
    def lag(self) -> int:
        return self.numbered - self.reflected

    def ensure(self, state_dim: int, n_actions: int) -> None:
        """The field's dims (from an observation): an empty field until the store has one."""
        if self.field is None:
            self.field = CognitiveField(state_dim, n_actions, self.params)
        elif (self.field.state_dim, self.field.n_actions) != (state_dim, n_actions):
            raise ValueError(
                f"field {self.field_name!r} has state_dim {self.field.state_dim} and n_actions "
                f"{self.field.n_actions}; the observation has {state_dim} and {n_actions}"
            )

    def predict(self, state: np.ndarray) -> np.ndarray:
        if self.field is None:
            raise RuntimeError("the replica has no field yet: ensure() its dims first")
        return self.field.predict(state)

    def learn(self, state: np.ndarray, action: int, q: float) -> None:
        """Keep one learn for the next flush (the store applies it; the node index is not known here)."""
        self.numbered += 1
        self._unsent.append(Learned(np.asarray(state, np.float64), int(action), float(q)))

    @property
    def unsent(self) -> int:
        """The learns kept for the next flush."""
        return len(self._unsent)

    def flush(self, trial: int = 0, step: int = 0, urgent: bool = False, last: bool = False) -> None:
        """Put the kept learns, oldest first, as learn batches of the observation (trial, step) that made them;
        they wait for their acknowledgement. The store coalesces a step's learns of the whole team into one
        delta; `urgent`: the caller will wait for these, so it publishes their delta soon; `last`: the trial's
        last learns of this agent (its later steps do not wait for it). While a resync is under way they only
        wait: the resend after its snapshot carries them, in order."""
        if not self._unsent:
            return
        first = self.numbered - len(self._unsent) + 1
        learns, self._unsent = self._unsent, []
        self._unacked.extend(enumerate(learns, first))
        if not self._resend_due:
            self._put(first, learns, trial, step, urgent, last)

    def _put(self, first: int, learns: list[Learned], trial: int, step: int, urgent: bool, last: bool) -> None:
        field = self.field
        assert field is not None  # a learn follows a predict, which needs the field
        dims = (field.state_dim, field.n_actions)
        for start in range(0, len(learns), MAX_LEARNS):
            part = learns[start : start + MAX_LEARNS]
            batch = LearnBatch(self.source, first + start, *dims, part, trial, step, urgent, last)
            self._publisher.put(batch.encode())

    def _ack(self, applied: int) -> None:
        if applied > self.reflected:
            self.reflected = min(applied, self.numbered)
            while self._unacked and self._unacked[0][0] <= self.reflected:
                self._unacked.popleft()

    # ------------------------------------------------------------------ deltas and snapshots

    def _on_delta(self, sample: zenoh.Sample) -> None:
        key = self._delta_key
        try:
            delta = Delta.decode(payload_bytes(sample.payload), key)
            if delta.field != self.field_name:
                raise WireError(key, f"delta of field {delta.field!r} on the key of field {self.field_name!r}")
        except WireError as exc:
            self.invalid.record("delta", key, exc)
            return
        with self._lock:
            if self._closed:
                return
            if self._fetching or not self.synced or self._resend_due:
                self._buffer.append(delta)
                self._fetch()
                return
            self._apply_or_resync(delta)
            self._on_change()

    def _apply_or_resync(self, delta: Delta) -> None:
        """Apply the next delta in order; one out of order or that does not fit fetches a snapshot."""
        if delta.incarnation == self.incarnation and delta.seq <= self.seq:
            return  # applied already (or older than the snapshot)
        if delta.incarnation != self.incarnation or delta.seq != self.seq + 1 or not self._fits(delta):
            self.gaps += 1
            log.info(
                "field %r: delta %d of store %d after delta %d of store %s; fetching a snapshot",
                self.field_name,
                delta.seq,
                delta.incarnation,
                self.seq,
                self.incarnation,
            )
            self._buffer.append(delta)
            self._fetch()
            return
        self._apply(delta)

    def _apply(self, delta: Delta) -> None:
        self.ensure(delta.state_dim, delta.n_actions)
        field = self.field
        assert field is not None
        field.set_nodes(delta.nodes, delta.weights)
        self.seq = delta.seq
        self.deltas += 1
        self._ack(delta.applied.get(self.source, 0))

    def _fits(self, delta: Delta) -> bool:
        """Whether the delta's nodes continue this replica's field (each index at most the committed count, which
        ends at the delta's n_nodes) with its dims."""
        field = self.field
        if field is not None and (field.state_dim, field.n_actions) != (delta.state_dim, delta.n_actions):
            return False
        n = field.n_nodes if field is not None else 0
        for j in delta.nodes.tolist():
            if j > n:
                return False
            n += j == n
        return n == delta.n_nodes

    def resync(self) -> None:
        """Fetch a snapshot, then send every unacknowledged learn again (the store came back, or learns seem lost)."""
        self._resend_due = True
        self._fetch()

    def _fetch(self) -> None:
        if self._fetching or self._closed:
            return
        self._fetching = True
        answered = False

        def on_reply(reply: zenoh.Reply) -> None:
            nonlocal answered
            if not answered:
                answered = True
                self._on_snapshot(reply)

        def on_drop() -> None:
            if not answered:
                self._on_snapshot(None)

        self._querier.get(direct_callback(on_reply, on_drop))

    def _on_snapshot(self, reply: zenoh.Reply | None) -> None:
        with self._lock:
            self._fetching = False
            if self._closed:
                return
            try:
                snap = self._snapshot(reply)
            except (WireError, SnapshotError, ValueError) as exc:
                log.info("%s; asking again in %g s", exc, RESYNC_RETRY)
                self._retry_later()
                return
            if snap.blob:
                field = CognitiveField.from_bytes(snap.blob)
                if self.field is not None and (field.state_dim, field.n_actions) != (
                    self.field.state_dim,
                    self.field.n_actions,
                ):
                    log.warning("snapshot of field %r has other dims than this agent's observations", snap.field)
                self.field = field
            elif self.field is not None:  # the store has no field yet (or a fresh one): empty
                self.field = CognitiveField(self.field.state_dim, self.field.n_actions, self.params)
            if snap.incarnation != self.incarnation:
                log.info(
                    "field %r follows store incarnation %d from delta %d", self.field_name, snap.incarnation, snap.seq
                )
            self.incarnation, self.seq, self.synced = snap.incarnation, snap.seq, True
            self.snapshots += 1
            self._ack(snap.applied.get(self.source, 0))
            if self._resend_due:
                self._resend_due = False
                if self._unacked:
                    self.resent += len(self._unacked)
                    log.info("sending %d unacknowledged learn(s) again", len(self._unacked))
                    self._put(
                        self._unacked[0][0], [learned for _, learned in self._unacked], 0, 0, urgent=True, last=False
                    )
            # the deltas that came meanwhile and continue the snapshot; one that does not is dropped with the
            # rest (the next delta fetches a snapshot again), so a stray delta cannot make the replica loop
            buffered, self._buffer = sorted(self._buffer, key=lambda d: d.seq), []
            for delta in buffered:
                if delta.incarnation != self.incarnation or delta.seq <= self.seq:
                    continue
                if delta.seq != self.seq + 1 or not self._fits(delta):
                    break
                self._apply(delta)
            self._on_change()

    def _snapshot(self, reply: zenoh.Reply | None) -> Snapshot:
        key = self._snapshot_key
        if reply is None:
            raise ValueError(f"{key}: no policy store answered")
        if reply.ok is None:
            if is_timeout(reply.err):
                raise ValueError(f"{key}: no reply from the policy store")
            raise ValueError(f"{key}: the store answered: {error_text(reply.err, key)}")
        snap = Snapshot.decode(reply.ok.payload, key)
        if snap.field != self.field_name:
            raise ValueError(f"{key}: a snapshot of field {snap.field!r}, not {self.field_name!r}")
        return snap

    def _retry_later(self) -> None:
        if self._timer is not None:
            self._timer.cancel()

        def again() -> None:
            with self._lock:
                self._fetch()

        self._timer = threading.Timer(RESYNC_RETRY, again)
        self._timer.daemon = True
        self._timer.start()

    def close(self) -> None:
        with self._lock:
            self._closed = True
            if self._timer is not None:
                self._timer.cancel()
        for entity in (self._sub, self._querier, self._publisher):
            try:
                entity.undeclare()
            except Exception:
                pass


def percentile(hist: dict[str, int], p: float) -> float | None:
    """The p-th percentile (nearest rank) of a histogram {value: count} with numeric string keys."""
    items = sorted((float(k), c) for k, c in hist.items() if c > 0)
    total = sum(c for _, c in items)
    if not total:
        return None
    rank, seen = max(1, -(-p * total // 100)), 0
    for value, count in items:
        seen += count
        if seen >= rank:
            return value
    return items[-1][0]


def lag_summary(hist: dict[str, int]) -> dict[str, float | None]:
    """p50, p99 and max of a lag histogram (in learns)."""
    return {"p50": percentile(hist, 50), "p99": percentile(hist, 99), "max": percentile(hist, 100)}


def replica_figures(reports: list[dict]) -> dict:
    """One agent's replica figures over its processes' reports (AgentNode.report, one per incarnation): lag at
    predict time (p50, p99, max, in the agent's own learns), how often and how long it waited (ms), outages."""
    lag: collections.Counter[str] = collections.Counter()
    waits: collections.Counter[str] = collections.Counter()
    totals: collections.Counter[str] = collections.Counter()
    unit = 1e-5
    for rep in reports:
        lag.update(rep.get("lag", {}))
        waits.update(rep.get("waits", {}))
        unit = rep.get("wait_unit_s", unit)
        for name in ("decisions", "learns", "outage_decisions", "deltas", "snapshots", "gaps", "resent"):
            totals[name] += int(rep.get(name, 0))
    n_waits = sum(waits.values())
    ms = {str(round(float(k) * unit * 1e3, 3)): c for k, c in waits.items()}
    return {
        "processes": len(reports),
        "max_lag": reports[-1].get("max_lag") if reports else None,
        "predicts": sum(lag.values()),
        "lag": lag_summary(dict(lag)),
        "waits": n_waits,
        "wait_share": round(n_waits / max(1, sum(lag.values())), 4),
        "wait_ms": {
            "total": round(sum(float(k) * c for k, c in ms.items()), 3),
            "p50": percentile(ms, 50),
            "p99": percentile(ms, 99),
            "max": percentile(ms, 100),
        },
        **totals,
    }


__all__ = ["Replica", "RESYNC_RETRY", "lag_summary", "percentile", "replica_figures"]
