"""The policy-store service: hosts the cognitive fields named by the policy mapping and serves them over Zenoh.

Keys (wire.keys): queryables ``store/predict/<agent>``, ``store/info/<agent>``, ``store/stats``; subscriber
``store/learn/<agent>``; liveliness token ``alive/store`` declared once all of them are.

Requests. A predict may carry the agent's learns since its previous predict (PredictRequest.learns, the
agent's usual way to send them): they are applied in order, then the predict is answered. Standalone learns
on ``store/learn/<agent>`` (the last learns of a trial, RemoteField without deferral) are applied where they
arrive.

Threads. Requests are handled in arrival order, either inline in the direct Zenoh callback that received
them or by one worker thread (never both at once: one lock). A callback handles its request itself only when
that is cheap and safe: nothing is queued for the worker (so the order is kept), the worker is idle, and no
field is larger than `inline_max_nodes` nodes (then a predict plus its learn takes ~60-100 µs here, about
the price of the thread hand-off it saves; it only delays the store's own next requests, which would wait
for the worker anyway). Otherwise the callback only enqueues (O(µs), SPEC §5) and the worker drains the
queue: a drained batch is handled in arrival order, a learn where it arrived, and the predicts of one field
that arrived between two of its learns are answered together (one: `predict`; several: one `predict_many`
pass, which gives each the answer it would get alone). A request whose learns are invalid gets an error
reply and none of them is applied. Every predict is therefore answered exactly as if the requests had been
served one by one in arrival order (what the in-process runner computes). Direct callbacks also keep each
link's order, so an agent's predict always sees the learns it sent before.

Fields are created lazily by the first predict or learn of an agent, with that request's state_dim and
n_actions; a later request with other dimensions gets an error reply (predict) or is logged and dropped
(learn). Every Query is finalised, on error too.

Persistence. With a snapshot directory every field that changed is written there every `snapshot_interval`
seconds and on shutdown, as `<field>.field` (CognitiveField.to_bytes), atomically: a temporary file, fsync,
os.replace. At start the snapshots of the mapping's fields are loaded (unless `fresh`); a corrupt snapshot
stops the start with the SnapshotError's message.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import queue
import threading
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import zenoh

from policy_store.field import CognitiveField, SnapshotError
from policy_store.mapping import policy_mapping
from policy_store.params import FieldParams
from wire import (ErrorReply, Info, Keys, Learn, PredictReply, PredictRequest, Stats, StopFlag, WireError,
                  add_zenoh_args, callback, check_name, config_from_args, open_session, payload_bytes, run_process,
                  setup_logging)

log = logging.getLogger("falconet.store")

_PREDICT, _LEARN, _INFO, _STATS, _STOP = range(5)
SNAPSHOT_SUFFIX = ".field"
MAX_BATCH = 4096
INLINE_MAX_NODES = 1000


class PolicyStore:
    """The fields of one run and the request handling; `serve` puts it on a Zenoh session.

    Args:
        keys: the run's key expressions.
        mapping: agent id -> field name (policy_store.mapping.policy_mapping).
        params: FieldParams of fields created here.
        snapshot_dir: where fields are persisted (None: not persisted).
        snapshot_interval: seconds between snapshots of changed fields.
        fresh: start empty even if snapshots exist (they are overwritten).
        inline_max_nodes: callbacks handle a request themselves while no field has more nodes (0: never;
            module docstring).
    """

    def __init__(self, keys: Keys, mapping: Mapping[str, str], params: FieldParams,
                 snapshot_dir: str | Path | None = None, snapshot_interval: float = 30.0,
                 fresh: bool = False, inline_max_nodes: int = INLINE_MAX_NODES) -> None:
        self.keys = keys
        self.mapping = {check_name("agent id", a): check_name("field name", f) for a, f in mapping.items()}
        if not self.mapping:
            raise ValueError("the policy mapping names no agent")
        self.params = params
        self.snapshot_dir = Path(snapshot_dir) if snapshot_dir else None
        self.snapshot_interval = float(snapshot_interval)
        self.fields: dict[str, CognitiveField] = {}
        self.learns = self.predicts = self.batches = self.piggybacked = self.inline = 0
        self.inline_max_nodes = int(inline_max_nodes)
        self._dirty: set[str] = set()
        self._agent_keys: dict[str, str] = {}
        self._queue: queue.SimpleQueue = queue.SimpleQueue()
        self._worker: threading.Thread | None = None
        self._busy = threading.Lock()    # held by whoever handles requests: a callback inline, or the worker
        self._mu = threading.Lock()      # guards _queued
        self._queued = 0                 # requests put on the queue and not handled yet
        self._small = True               # no field has more than inline_max_nodes nodes
        if self.snapshot_dir is not None and not fresh:
            self._load()
        self._update_small()

    # ------------------------------------------------------------------ Zenoh side

    def serve(self, session: zenoh.Session, stop: StopFlag) -> None:
        """Declare everything, run the worker until `stop`, then finalise pending queries and snapshot."""
        k = self.keys
        arrive = self._arrive
        entities = [
            session.declare_queryable(k.predict_all, callback(lambda q: arrive((_PREDICT, q)))),
            session.declare_queryable(k.info_all, callback(lambda q: arrive((_INFO, q)))),
            session.declare_queryable(k.stats, callback(lambda q: arrive((_STATS, q)))),
            session.declare_subscriber(k.learn_all, callback(
                lambda s: arrive((_LEARN, str(s.key_expr), payload_bytes(s.payload))))),
        ]
        stop.on_set(lambda: self._queue.put((_STOP,)))
        self._worker = threading.Thread(target=self._work, name="store-worker", daemon=True)
        self._worker.start()
        token = session.liveliness().declare_token(k.alive_store)
        log.info("serving %d agent(s) on %d field name(s) under %s/store/ (fields loaded: %s)",
                 len(self.mapping), len(set(self.mapping.values())), k.root, sorted(self.fields) or "none")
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
                self.snapshot()
            log.info("stopped (%s): %d learns (%d inside predicts), %d predicts; %d requests handled inline, "
                     "%d batches by the worker; nodes %s", stop.reason, self.learns, self.piggybacked,
                     self.predicts, self.inline, self.batches, self.node_counts())

    def _arrive(self, item: tuple) -> None:
        """A direct callback's request: handled here when cheap and in order (module docstring), else queued."""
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
            if item[0] in (_PREDICT, _INFO, _STATS):
                _reply_err(item[1], "policy store is shutting down")

    # ------------------------------------------------------------------ request handling (worker thread)

    def handle(self, batch: list[tuple]) -> None:
        """Handle a batch in arrival order (module docstring); public so tests can drive it without Zenoh.

        The caller holds the handling lock (or is the only thread, as in tests).
        """
        pending: dict[str, list[tuple[Any, np.ndarray]]] = {}
        for item in batch:
            kind = item[0]
            if kind == _PREDICT:
                query = item[1]
                try:
                    key = str(query.key_expr)
                    agent = self._agent_of(key, "store/predict")
                    req = PredictRequest.decode(query.payload, key)
                    name = self._field_for(agent, req.state_dim, req.n_actions)
                    _check_state(req.state)
                    for i, msg in enumerate(req.learns):
                        _check_state(msg.state, f"learns[{i}]: ")
                except Exception as exc:
                    _log_drop("predict", exc)
                    _reply_err(query, str(exc))
                    continue
                if req.learns:   # the agent's learns since its last predict come first
                    if name in pending:
                        self._flush(name, pending.pop(name))
                    field = self.fields[name]
                    for msg in req.learns:
                        field.learn(msg.state, msg.action, msg.q)
                    self.learns += len(req.learns)
                    self.piggybacked += len(req.learns)
                    self._dirty.add(name)
                pending.setdefault(name, []).append((query, req.state))
            elif kind == _LEARN:
                _, key, payload = item
                try:
                    agent = self._agent_of(key, "store/learn")
                    msg = Learn.decode(payload, key)
                    name = self._field_for(agent, msg.state_dim, msg.n_actions)
                    if name in pending:
                        self._flush(name, pending.pop(name))
                    self.fields[name].learn(msg.state, msg.action, msg.q)
                except Exception as exc:
                    _log_drop("learn", exc)
                    continue
                self.learns += 1
                self._dirty.add(name)
            elif kind == _INFO:
                self._info(item[1])
            elif kind == _STATS:
                query = item[1]
                _reply(query, Stats(self.node_counts(), self.learns, self.predicts).encode())
        for name, items in pending.items():
            self._flush(name, items)
        if self._small:
            self._update_small()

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
        try:   # one request alone (the usual case): predict, the in-process runner's own call; else one pass
            qs = ([field.predict(items[0][1])] if len(items) == 1 else
                  field.predict_many(np.stack([state for _, state in items])))
        except Exception as exc:  # cannot happen for checked states; never leave a query unanswered
            log.exception("predict_many on %s failed", name)
            for query, _ in items:
                _reply_err(query, f"predict failed: {exc}")
            return
        n = field.n_nodes
        for (query, _), q in zip(items, qs):
            _reply(query, PredictReply(q, name, n).encode())
        self.predicts += len(items)

    def _info(self, query: Any) -> None:
        try:
            key = str(query.key_expr)
            agent = self.keys.agent_of(key, "store/info")
            name = self._field_name(agent)
        except ValueError as exc:
            _reply_err(query, str(exc))
            return
        params = self.fields[name].params if name in self.fields else self.params
        _reply(query, Info(agent, name, params.to_dict()).encode())

    def _field_name(self, agent: str) -> str:
        try:
            return self.mapping[agent]
        except KeyError:
            raise ValueError(f"agent {agent!r} is not in this store's policy mapping "
                             f"({', '.join(sorted(self.mapping))})") from None

    def _field_for(self, agent: str, state_dim: int, n_actions: int) -> str:
        name = self._field_name(agent)
        field = self.fields.get(name)
        if field is None:
            self.fields[name] = CognitiveField(state_dim, n_actions, self.params)
            self._dirty.add(name)
            log.info("field %r created for agent %r: state_dim %d, n_actions %d", name, agent, state_dim, n_actions)
        elif (field.state_dim, field.n_actions) != (state_dim, n_actions):
            raise ValueError(f"field {name!r} has state_dim {field.state_dim} and n_actions {field.n_actions}; "
                             f"agent {agent!r} sent state_dim {state_dim} and n_actions {n_actions}")
        return name

    def node_counts(self) -> dict[str, int]:
        """Committed nodes of every field the mapping names (0 for a field not created yet)."""
        return {name: (self.fields[name].n_nodes if name in self.fields else 0)
                for name in sorted(set(self.mapping.values()))}

    # ------------------------------------------------------------------ persistence

    def snapshot(self) -> list[Path]:
        """Write every changed field atomically (tmp file, fsync, os.replace); returns the files written."""
        if self.snapshot_dir is None or not self._dirty:
            return []
        self.snapshot_dir.mkdir(parents=True, exist_ok=True)
        written = []
        for name in sorted(self._dirty):
            path = self.snapshot_dir / f"{name}{SNAPSHOT_SUFFIX}"
            tmp = path.with_name(f".{path.name}.tmp")
            try:
                with open(tmp, "wb") as fh:
                    fh.write(self.fields[name].to_bytes())
                    fh.flush()
                    os.fsync(fh.fileno())
                os.replace(tmp, path)
            except OSError as exc:
                log.error("snapshot of field %r to %s failed: %s", name, path, exc)
                continue
            written.append(path)
        self._dirty.clear()
        log.debug("snapshot: %s", [p.name for p in written])
        return written

    def _load(self) -> None:
        if not self.snapshot_dir.is_dir():
            return
        names = set(self.mapping.values())
        for path in sorted(self.snapshot_dir.glob(f"*{SNAPSHOT_SUFFIX}")):
            name = path.name[: -len(SNAPSHOT_SUFFIX)]
            if name not in names:
                log.warning("snapshot %s names no field of this mapping; not loaded", path)
                continue
            try:
                field = CognitiveField.from_bytes(path.read_bytes())
            except (OSError, SnapshotError) as exc:
                raise ValueError(f"cannot load snapshot {path}: {exc}") from None
            if field.params != self.params:
                log.warning("field %r: the snapshot's FieldParams differ from the given ones; the snapshot's "
                            "are kept", name)
            self.fields[name] = field
            log.info("field %r loaded from %s: %d nodes", name, path, field.n_nodes)


def _log_drop(what: str, exc: Exception) -> None:
    if isinstance(exc, (WireError, ValueError)):
        log.warning("%s dropped: %s", what, exc)
    else:
        log.exception("%s dropped: unexpected %s", what, type(exc).__name__)


def _check_state(state: np.ndarray, where: str = "") -> None:
    values = state.tolist()   # finite already (the codec checks); Python's min/max beat numpy's on short vectors
    if values and (min(values) < 0.0 or max(values) > 1.0):
        bad = next(i for i, v in enumerate(values) if not 0.0 <= v <= 1.0)
        raise ValueError(f"{where}state values must lie in [0, 1]; index {bad} is {values[bad]}")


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
    """The store process: one session, served until `stop` is set."""
    with open_session(conf) as session:
        store.serve(session, stop)
    return 0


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
    """--params: FieldParams.to_dict() as JSON, or @FILE holding it; None gives the SPEC defaults."""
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


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m policy_store",
                                description="The policy store: hosts the cognitive fields of a run and serves "
                                            "predict, learn, info and stats over Zenoh.")
    p.add_argument("--agents", required=True,
                   help="comma-separated agent ids, in the world's possible_agents order")
    p.add_argument("--sharing", default="shared",
                   help='shared, individual, or JSON groups {"field": ["agent", ...]} (default shared)')
    p.add_argument("--params", default=None, metavar="JSON|@FILE", help="FieldParams as JSON (default: SPEC)")
    p.add_argument("--snapshot-dir", default=None, help="persist fields here (default: not persisted)")
    p.add_argument("--snapshot-interval", type=float, default=30.0, help="seconds between snapshots (default 30)")
    p.add_argument("--fresh", action="store_true", help="ignore existing snapshots (they are overwritten)")
    p.add_argument("--inline-max-nodes", type=int, default=INLINE_MAX_NODES, metavar="N",
                   help=f"callbacks answer requests themselves while no field has more than N nodes (default "
                        f"{INLINE_MAX_NODES}; 0: always hand requests to the worker thread)")
    add_zenoh_args(p)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    setup_logging(args.log_level, "store")
    try:
        keys = Keys(args.run)
        agents = [a.strip() for a in args.agents.split(",") if a.strip()]
        mapping = policy_mapping(agents, parse_sharing(args.sharing))
        store = PolicyStore(keys, mapping, parse_params(args.params), args.snapshot_dir, args.snapshot_interval,
                            args.fresh, args.inline_max_nodes)
        conf = config_from_args(args)
    except ValueError as exc:
        log.error("%s", exc)
        return 2
    return run_process(lambda stop: run(conf, store, stop), args.exit_with_parent, log, 1)


__all__ = ["PolicyStore", "run", "main", "SNAPSHOT_SUFFIX", "parse_sharing", "parse_params"]
