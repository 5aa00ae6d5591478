"""RemoteField: the field interface (predict, learn) of a field hosted by the policy store, over Zenoh.

predict is one blocking get on ``store/predict/<agent>`` (the only round trip of a decision). learn either is
a fire-and-forget put on ``store/learn/<agent>`` with CongestionControl.BLOCK (so no update is dropped under
load and the next decision never waits for it), or, with `defer_learns`, is kept and travels inside the next
predict request (PredictRequest.learns: the store applies it first, then predicts), so a decision costs the
store one incoming message instead of two; `flush()` sends what is kept as puts (an agent does so before the
done ack of a trial, which has no next predict). The store applies an agent's messages in the order the agent
sent them, so a predict always sees the learns sent before it.

`predict_async` is the same request without blocking: the reply is handed to a callback in Zenoh's network
thread (direct callbacks, wire.callback), which is how an agent node decides without any thread hand-off.
"""

from __future__ import annotations

import logging
from collections.abc import Callable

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
        n_actions: the action count (with the state's length it creates the field on first use); may be set
            later (attribute `n_actions`), before the first request.
        timeout: seconds a predict waits for the store's reply.
        defer_learns: keep learns and send them inside the next predict request (or as puts on flush()).
    """

    def __init__(self, session: zenoh.Session, keys: Keys, agent: str, n_actions: int | None,
                 timeout: float = 10.0, defer_learns: bool = False) -> None:
        self.agent, self.timeout = agent, float(timeout)
        self.n_actions = None if n_actions is None else int(n_actions)
        self._key = keys.predict(agent)
        self._querier = session.declare_querier(self._key, timeout=self.timeout)
        self._publisher = session.declare_publisher(keys.learn(agent),
                                                    congestion_control=zenoh.CongestionControl.BLOCK)
        self.defer_learns = defer_learns
        self._deferred: list[Learn] = []
        self.field_name: str | None = None
        self.n_nodes = 0
        self.predicts = self.learns = self.piggybacked = 0

    def _request(self, state: np.ndarray) -> bytes:
        if self.n_actions is None:
            raise RemoteFieldError(f"{self._key}: n_actions is not set")
        learns, self._deferred = self._deferred, []
        self.piggybacked += len(learns)
        return PredictRequest(np.asarray(state, np.float64), self.n_actions, learns).encode()

    def _answer(self, reply: zenoh.Reply) -> np.ndarray:
        if reply.ok is None:
            if _is_timeout(reply.err):
                raise self._no_reply()
            raise RemoteFieldError(f"{self._key}: the store answered: {_error_text(reply.err, self._key)}")
        try:
            rep = PredictReply.decode(reply.ok.payload, self._key)
        except WireError as exc:
            raise RemoteFieldError(str(exc)) from None
        if len(rep.q) != self.n_actions:
            raise RemoteFieldError(f"{self._key}: the store sent {len(rep.q)} Q values for {self.n_actions} actions")
        self.field_name, self.n_nodes = rep.field, rep.n_nodes
        self.predicts += 1
        return rep.q

    def _no_reply(self) -> RemoteFieldError:
        return RemoteFieldError(f"{self._key}: no reply from the policy store within {self.timeout:g} s")

    def _no_store(self) -> RemoteFieldError:
        return RemoteFieldError(f"{self._key}: no policy store answered (none serves this key, or it went away)")

    def predict(self, state: np.ndarray) -> np.ndarray:
        """Q(state, a) for every action, from the store (one round trip; carries the deferred learns)."""
        for reply in self._querier.get(payload=self._request(state)):
            return self._answer(reply)
        raise self._no_store()

    def predict_async(self, state: np.ndarray, on_q: Callable[[np.ndarray], None],
                      on_error: Callable[[RemoteFieldError], None]) -> None:
        """Send the predict (with the deferred learns) and return at once; exactly one of `on_q(q)` and
        `on_error(exc)` is called later, in Zenoh's network thread (keep them short)."""
        answered = False

        def on_reply(reply: zenoh.Reply) -> None:
            nonlocal answered
            if answered:
                return
            answered = True
            try:
                q = self._answer(reply)
            except RemoteFieldError as exc:
                on_error(exc)
                return
            on_q(q)

        def on_drop() -> None:   # after the last reply (a timeout comes as an error reply first)
            nonlocal answered
            if not answered:
                answered = True
                on_error(self._no_store())

        self._querier.get(_direct(on_reply, on_drop), payload=self._request(state))

    def learn(self, state: np.ndarray, action: int, q: float) -> None:
        """Teach Q(state, action) = q without waiting (the node index is not known here)."""
        msg = Learn(np.asarray(state, np.float64), self.n_actions, int(action), float(q))
        self.learns += 1
        if self.defer_learns:
            self._deferred.append(msg)
        else:
            self._publisher.put(msg.encode())
        return None

    def flush(self) -> None:
        """Put the deferred learns, in order, as standalone learn messages."""
        pending, self._deferred = self._deferred, []
        for msg in pending:
            self._publisher.put(msg.encode())

    def close(self) -> None:
        self.flush()
        for entity in (self._querier, self._publisher):
            try:
                entity.undeclare()
            except Exception:
                pass


def _direct(fn: Callable[[zenoh.Reply], None], drop: Callable[[], None]) -> zenoh.handlers.Callback:
    """A direct reply callback (run in Zenoh's network thread) whose exceptions are logged, never raised."""
    def safe(reply: zenoh.Reply) -> None:
        try:
            fn(reply)
        except Exception:
            log.exception("reply callback failed")

    def safe_drop() -> None:
        try:
            drop()
        except Exception:
            log.exception("reply drop callback failed")
    return zenoh.handlers.Callback(safe, safe_drop, indirect=False)


def _is_timeout(err: zenoh.ReplyError | None) -> bool:
    """Zenoh's own error reply when a get times out (a zenoh/string payload 'Timeout', not an ErrorReply)."""
    try:
        return err is not None and err.payload.to_bytes() == b"Timeout"
    except Exception:
        return False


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
        if _is_timeout(reply.err):
            break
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
