"""RemoteField: the field interface (predict, learn) of a field hosted by the policy store, over Zenoh.

A predict is one get on ``store/predict/<agent>``, the only round trip of a decision, blocking (`predict`) or
answered in Zenoh's network thread (`predict_async`); a learn is a put on ``store/learn/<agent>`` or travels
inside the next predict request. With `store_wait` a predict that finds no store is sent again once the store
is back. RemoteField's docstring gives the details.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import cast

import numpy as np
import zenoh

from policy_store.params import FieldParams
from wire import ErrorReply, Info, Keys, Learn, Learned, Membership, PredictReply, PredictRequest, Stats, WireError

log = logging.getLogger("falconet.client")


class RemoteFieldError(RuntimeError):
    """The store did not answer, or answered with an error."""


class StoreUnavailable(RemoteFieldError):
    """No store answered: none serves the key (`timed_out` False) or the reply timed out (True); retryable."""

    def __init__(self, message: str, timed_out: bool) -> None:
        super().__init__(message)
        self.timed_out = timed_out


@dataclass(eq=False)  # compared by identity
class _Retry:
    """A predict waiting to be sent again: its request, callbacks, failures so far and deadline (monotonic s)."""

    payload: bytes
    on_q: Callable[[np.ndarray], None]
    on_error: Callable[[RemoteFieldError], None]
    failures: int
    seen: int  # the store's appearances when the failed attempt was sent
    deadline: float
    error: StoreUnavailable
    timer: threading.Timer | None = None


class RemoteField:
    """The field that the store maps `agent` onto; same interface as CognitiveField for a learner.

    predict is one blocking get on ``store/predict/<agent>`` (the only round trip of a decision). learn either is
    a fire-and-forget put on ``store/learn/<agent>`` with CongestionControl.BLOCK (so no update is dropped under
    load and the next decision never waits for it), or, with `defer_learns`, is kept and travels inside the next
    predict request (PredictRequest.learns: the store applies it first, then predicts), so a decision costs the
    store one incoming message instead of two; `flush()` sends what is kept as puts (an agent does so before the
    done ack of a trial, which has no next predict). The store applies an agent's messages in the order the
    agent sent them, so a predict always sees the learns sent before it. `predict_async` is the same request
    without blocking: the reply is handed to a callback in Zenoh's network thread (direct callbacks,
    wire.callback), which is how an agent node decides without any thread hand-off.

    Retries (`store_wait` > 0). A predict that no store answers (none serves the key: the store is gone or
    restarting, or the router link is down) is sent again, the very same request with the same learns, once the
    store's liveliness token is back (a new appearance: the restarted store, or the old one after a
    reconnection); one whose reply timed out while the store stayed up is sent again at once. At most `retries`
    times and within `store_wait` seconds of the first failure (a timer, not a sleep, ends the wait); then the
    failure is reported as without retries. An error reply of the store is never retried. Learns inside a
    retried request may so be applied twice (if the store applied them and lost the reply): at least once, not
    exactly once. While the store's token is gone, `flush()` keeps the learns for the next predict instead of
    putting them to no subscriber (learns put just before a crash is noticed are lost).

    Args:
        session: an open Zenoh session.
        keys: the run's key expressions.
        agent: the agent id (requests go to that agent's keys).
        n_actions: the action count (with the state's length it creates the field on first use); may be set
            later (attribute `n_actions`), before the first request.
        timeout: seconds a predict waits for the store's reply.
        defer_learns: keep learns and send them inside the next predict request (or as puts on flush()).
        store_wait: seconds a failed predict waits for the store to come back (0: no retries; see Retries).
        retries: at most this many retries per predict (with store_wait > 0).
    """

    def __init__(
        self,
        session: zenoh.Session,
        keys: Keys,
        agent: str,
        n_actions: int | None,
        timeout: float = 10.0,
        defer_learns: bool = False,
        store_wait: float = 0.0,
        retries: int = 5,
    ) -> None:
        if store_wait < 0 or retries < 0:
            raise ValueError(f"store_wait and retries must be >= 0, got {store_wait} and {retries}")
        self.agent, self.timeout = agent, float(timeout)
        self.n_actions = None if n_actions is None else int(n_actions)
        self._key = keys.predict(agent)
        self._querier = session.declare_querier(self._key, timeout=self.timeout)
        self._publisher = session.declare_publisher(keys.learn(agent), congestion_control=zenoh.CongestionControl.BLOCK)
        self.defer_learns = defer_learns
        self._deferred: list[Learn] = []
        self.field_name: str | None = None
        self.n_nodes = 0
        self.predicts = self.learns = self.piggybacked = 0
        self.store_wait, self.retries = float(store_wait), int(retries)
        self.retried = 0  # predicts sent again after a failure
        self._store_key = keys.alive_store
        self._lock = threading.Lock()  # guards _waiting and _closed (Zenoh's thread, timers, the caller)
        self._waiting: list[_Retry] = []
        self._closed = False
        self._members = Membership(session, keys.alive_store, self._on_store) if self.store_wait > 0 else None

    def _request(self, state: np.ndarray) -> bytes:
        if self.n_actions is None:
            raise RemoteFieldError(f"{self._key}: n_actions is not set")
        learns, self._deferred = self._deferred, []
        self.piggybacked += len(learns)
        piggybacked = [Learned(m.state, m.action, m.q) for m in learns]
        return PredictRequest(np.asarray(state, np.float64), self.n_actions, piggybacked).encode()

    def _answer(self, reply: zenoh.Reply) -> np.ndarray:
        if reply.ok is None:
            if is_timeout(reply.err):
                raise self._no_reply()
            raise RemoteFieldError(f"{self._key}: the store answered: {error_text(reply.err, self._key)}")
        try:
            rep = PredictReply.decode(reply.ok.payload, self._key)
        except WireError as exc:
            raise RemoteFieldError(str(exc)) from None
        if len(rep.q) != self.n_actions:
            raise RemoteFieldError(f"{self._key}: the store sent {len(rep.q)} Q values for {self.n_actions} actions")
        self.field_name, self.n_nodes = rep.field, rep.n_nodes
        self.predicts += 1
        return rep.q

    def _no_reply(self) -> StoreUnavailable:
        return StoreUnavailable(f"{self._key}: no reply from the policy store within {self.timeout:g} s", True)

    def _no_store(self) -> StoreUnavailable:
        return StoreUnavailable(f"{self._key}: no policy store answered (none serves this key, or it went away)", False)

    def _seen(self) -> int:
        return self._members.appearances(self._store_key) if self._members is not None else 0

    def _gave_up(self, exc: StoreUnavailable, failures: int, why: str) -> RemoteFieldError:
        if self._members is None:
            return exc
        return RemoteFieldError(f"{exc}; {why} (attempt {failures} of {self.retries + 1})")

    def predict(self, state: np.ndarray) -> np.ndarray:
        """Q(state, a) for every action, from the store (one round trip; carries the deferred learns; retried
        as the class docstring says)."""
        payload, failures, deadline = self._request(state), 0, None
        while True:
            seen = self._seen()
            try:
                for reply in self._querier.get(payload=payload):
                    return self._answer(reply)
                raise self._no_store()
            except StoreUnavailable as exc:
                failures += 1
                if self._members is None or failures > self.retries:
                    raise self._gave_up(exc, failures, "no retry left") from None
                deadline = deadline or time.monotonic() + self.store_wait
                left = deadline - time.monotonic()
                if left <= 0 or (not exc.timed_out and not self._members.wait_reappeared(self._store_key, seen, left)):
                    raise self._gave_up(exc, failures, self._late()) from None
                self.retried += 1

    def predict_async(
        self, state: np.ndarray, on_q: Callable[[np.ndarray], None], on_error: Callable[[RemoteFieldError], None]
    ) -> None:
        """Send the predict (with the deferred learns) and return at once; exactly one of `on_q(q)` and
        `on_error(exc)` is called later, in Zenoh's network thread (keep them short)."""
        self._send(self._request(state), on_q, on_error, 0, None)

    def _send(
        self,
        payload: bytes,
        on_q: Callable[[np.ndarray], None],
        on_error: Callable[[RemoteFieldError], None],
        failures: int,
        deadline: float | None,
    ) -> None:
        answered = False
        seen = self._seen()

        def on_reply(reply: zenoh.Reply) -> None:
            nonlocal answered
            if answered:
                return
            answered = True
            try:
                q = self._answer(reply)
            except StoreUnavailable as exc:
                self._failed(payload, on_q, on_error, failures, seen, deadline, exc)
                return
            except RemoteFieldError as exc:
                on_error(exc)
                return
            on_q(q)

        def on_drop() -> None:  # after the last reply (a timeout comes as an error reply first)
            nonlocal answered
            if not answered:
                answered = True
                self._failed(payload, on_q, on_error, failures, seen, deadline, self._no_store())

        self._querier.get(direct_callback(on_reply, on_drop), payload=payload)

    def _failed(
        self,
        payload: bytes,
        on_q: Callable[[np.ndarray], None],
        on_error: Callable[[RemoteFieldError], None],
        failures: int,
        seen: int,
        deadline: float | None,
        exc: StoreUnavailable,
    ) -> None:
        """A predict_async attempt found no store: wait for it to come back (bounded), or report the failure."""
        failures += 1
        if self._members is None or failures > self.retries:
            on_error(self._gave_up(exc, failures, "no retry left"))
            return
        retry = _Retry(payload, on_q, on_error, failures, seen, deadline or time.monotonic() + self.store_wait, exc)
        if time.monotonic() >= retry.deadline:
            on_error(self._gave_up(exc, failures, self._late()))
            return
        with self._lock:
            if self._closed:
                return
            ready = self._ready(retry)
            if not ready:
                self._waiting.append(retry)
                retry.timer = threading.Timer(max(0.0, retry.deadline - time.monotonic()), self._expire, (retry,))
                retry.timer.daemon = True
                retry.timer.start()
        log.warning(
            "%s; %s (retry %d of %d)",
            exc,
            "sending it again" if ready else f"waiting up to {self.store_wait:g} s for the store to come back",
            failures,
            self.retries,
        )
        if ready:
            self._resend(retry)

    def _ready(self, retry: _Retry) -> bool:
        """Whether a failed predict may go again now: the store is up, and (unless the reply merely timed
        out) it came back since the attempt was sent."""
        members = cast(Membership, self._members)  # retries exist only with a Membership (store_wait > 0)
        return members.is_alive(self._store_key) and (
            retry.error.timed_out or members.appearances(self._store_key) > retry.seen
        )

    def _resend(self, retry: _Retry) -> None:
        self.retried += 1
        self._send(retry.payload, retry.on_q, retry.on_error, retry.failures, retry.deadline)

    def _on_store(self, _key: str, alive: bool) -> None:
        """The store's token came or went (Zenoh's thread): send the waiting predicts that may go now."""
        if not alive:
            return
        with self._lock:
            ready = [r for r in self._waiting if self._ready(r)]
            self._waiting = [r for r in self._waiting if r not in ready]
        for retry in ready:
            cast(threading.Timer, retry.timer).cancel()  # every waiting retry has its timer
            log.info("%s: the policy store is back; sending the predict again", self._key)
            self._resend(retry)

    def _expire(self, retry: _Retry) -> None:
        """The store did not come back in time (a timer thread): report the failure."""
        with self._lock:
            if retry not in self._waiting:
                return
            self._waiting.remove(retry)
        retry.on_error(self._gave_up(retry.error, retry.failures, self._late()))

    def _late(self) -> str:
        return f"the store did not come back within {self.store_wait:g} s"

    def learn(self, state: np.ndarray, action: int, q: float) -> None:
        """Teach Q(state, action) = q without waiting (the node index is not known here)."""
        if self.n_actions is None:
            raise RemoteFieldError(f"{self._key}: n_actions is not set")
        msg = Learn(np.asarray(state, np.float64), self.n_actions, int(action), float(q))
        self.learns += 1
        if self.defer_learns:
            self._deferred.append(msg)
        else:
            self._publisher.put(msg.encode())
        return None

    def flush(self) -> None:
        """Put the deferred learns, in order, as standalone learn messages (kept for the next predict while
        the store's token is gone, with store_wait > 0)."""
        if self._members is not None and self._deferred and not self._members.is_alive(self._store_key):
            log.info(
                "%s: the policy store is gone; %d learn(s) wait for the next predict", self._key, len(self._deferred)
            )
            return
        pending, self._deferred = self._deferred, []
        for msg in pending:
            self._publisher.put(msg.encode())

    def close(self) -> None:
        """Flush, drop the predicts still waiting for the store, undeclare everything."""
        self.flush()
        with self._lock:
            self._closed = True
            waiting, self._waiting = self._waiting, []
        for retry in waiting:
            cast(threading.Timer, retry.timer).cancel()  # every waiting retry has its timer
        if self._members is not None:
            self._members.close()
        for entity in (self._querier, self._publisher):
            try:
                entity.undeclare()
            except Exception:
                pass


def direct_callback(fn: Callable[[zenoh.Reply], None], drop: Callable[[], None]) -> zenoh.handlers.Callback:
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


def is_timeout(err: zenoh.ReplyError | None) -> bool:
    """Zenoh's own error reply when a get times out (a zenoh/string payload 'Timeout', not an ErrorReply)."""
    try:
        return err is not None and err.payload.to_bytes() == b"Timeout"
    except Exception:
        return False


def error_text(err: zenoh.ReplyError | None, key: str) -> str:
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
        if is_timeout(reply.err):
            break
        raise RemoteFieldError(f"{key}: the store answered: {error_text(reply.err, key)}")
    raise RemoteFieldError(f"{key}: no reply from the policy store within {timeout:g} s")


def fetch_info(session: zenoh.Session, keys: Keys, agent: str, timeout: float = 10.0) -> Info:
    """The agent's field name and FieldParams (dict) from the store's info queryable."""
    key = keys.info(agent)
    try:
        return Info.decode(_get_one(session, key, timeout), key)
    except WireError as exc:
        raise RemoteFieldError(str(exc)) from None


def fetch_params(session: zenoh.Session, keys: Keys, agent: str, timeout: float = 10.0) -> tuple[str, FieldParams]:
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


__all__ = [
    "RemoteField",
    "RemoteFieldError",
    "StoreUnavailable",
    "direct_callback",
    "error_text",
    "fetch_info",
    "fetch_params",
    "fetch_stats",
    "is_timeout",
]
