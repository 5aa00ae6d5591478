"""RemoteField: the field interface (predict, learn) of a field hosted by the policy store, over Zenoh.

predict is one blocking get on ``store/predict/<agent>`` (the only round trip of a decision); learn is a
fire-and-forget put on ``store/learn/<agent>`` with CongestionControl.BLOCK, so no update is dropped under
load and the next decision never waits for it. The store applies an agent's messages in the order the agent
sent them, so a predict always sees the learns put before it.
"""

from __future__ import annotations

import logging

import numpy as np
import zenoh

from policy_store.params import FieldParams
from wire import ErrorReply, Info, Keys, Learn, PredictReply, PredictRequest, Stats, WireError

log = logging.getLogger("falconet.client")


class RemoteFieldError(RuntimeError):
    """The store did not answer, or answered with an error."""


class RemoteField:
    """The field that the store maps `agent` onto; same interface as CognitiveField for a learner.

    Args:
        session: an open Zenoh session.
        keys: the run's key expressions.
        agent: the agent id (requests go to that agent's keys).
        n_actions: the action count (with the state's length it creates the field on first use).
        timeout: seconds a predict waits for the store's reply.
        defer_learns: keep learns until flush() (or the next predict, which flushes first), so a caller can
            publish its action before the learn: the store still gets every learn before the next predict.
    """

    def __init__(self, session: zenoh.Session, keys: Keys, agent: str, n_actions: int,
                 timeout: float = 10.0, defer_learns: bool = False) -> None:
        self.agent, self.n_actions, self.timeout = agent, int(n_actions), float(timeout)
        self._key = keys.predict(agent)
        self._querier = session.declare_querier(self._key, timeout=self.timeout)
        self._publisher = session.declare_publisher(keys.learn(agent),
                                                    congestion_control=zenoh.CongestionControl.BLOCK)
        self.defer_learns = defer_learns
        self._deferred: list[bytes] = []
        self.field_name: str | None = None
        self.n_nodes = 0
        self.predicts = self.learns = 0

    def predict(self, state: np.ndarray) -> np.ndarray:
        """Q(state, a) for every action, from the store (one round trip)."""
        if self._deferred:
            self.flush()
        payload = PredictRequest(np.asarray(state, np.float64), self.n_actions).encode()
        for reply in self._querier.get(payload=payload):
            if reply.ok is not None:
                try:
                    rep = PredictReply.decode(reply.ok.payload, self._key)
                except WireError as exc:
                    raise RemoteFieldError(str(exc)) from None
                if len(rep.q) != self.n_actions:
                    raise RemoteFieldError(f"{self._key}: the store sent {len(rep.q)} Q values for "
                                           f"{self.n_actions} actions")
                self.field_name, self.n_nodes = rep.field, rep.n_nodes
                self.predicts += 1
                return rep.q
            raise RemoteFieldError(f"{self._key}: the store answered: {_error_text(reply.err, self._key)}")
        raise RemoteFieldError(f"{self._key}: no reply from the policy store within {self.timeout:g} s")

    def learn(self, state: np.ndarray, action: int, q: float) -> None:
        """Teach Q(state, action) = q; a put, so it returns at once (the node index is not known here)."""
        payload = Learn(np.asarray(state, np.float64), self.n_actions, int(action), float(q)).encode()
        self.learns += 1
        if self.defer_learns:
            self._deferred.append(payload)
        else:
            self._publisher.put(payload)
        return None

    def flush(self) -> None:
        """Put the deferred learns, in order."""
        pending, self._deferred = self._deferred, []
        for payload in pending:
            self._publisher.put(payload)

    def close(self) -> None:
        self.flush()
        for entity in (self._querier, self._publisher):
            try:
                entity.undeclare()
            except Exception:
                pass


def _error_text(err: zenoh.ReplyError | None, key: str) -> str:
    if err is None:
        return "an empty reply"
    try:
        return ErrorReply.decode(err.payload, key).message
    except WireError as exc:
        return str(exc)


def _get_one(session: zenoh.Session, key: str, timeout: float):
    for reply in session.get(key, timeout=timeout):
        if reply.ok is not None:
            return reply.ok.payload
        raise RemoteFieldError(f"{key}: the store answered: {_error_text(reply.err, key)}")
    raise RemoteFieldError(f"{key}: no reply from the policy store within {timeout:g} s")


def fetch_info(session: zenoh.Session, keys: Keys, agent: str, timeout: float = 10.0) -> Info:
    """The agent's field name and FieldParams (dict) from the store's info queryable."""
    key = keys.info(agent)
    try:
        return Info.decode(_get_one(session, key, timeout), key)
    except WireError as exc:
        raise RemoteFieldError(str(exc)) from None


def fetch_params(session: zenoh.Session, keys: Keys, agent: str,
                 timeout: float = 10.0) -> tuple[str, FieldParams]:
    """(field name, FieldParams) of the agent, from the store's info queryable."""
    info = fetch_info(session, keys, agent, timeout)
    try:
        return info.field, FieldParams.from_dict(info.params)
    except (TypeError, ValueError) as exc:
        raise RemoteFieldError(f"{keys.info(agent)}: the store sent unusable FieldParams: {exc}") from None


def fetch_stats(session: zenoh.Session, keys: Keys, timeout: float = 10.0) -> Stats:
    """Committed nodes per field from the store's stats queryable."""
    try:
        return Stats.decode(_get_one(session, keys.stats, timeout), keys.stats)
    except WireError as exc:
        raise RemoteFieldError(str(exc)) from None


__all__ = ["RemoteField", "RemoteFieldError", "fetch_info", "fetch_params", "fetch_stats"]
