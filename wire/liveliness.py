"""Liveliness: who is up, without sleeps.

A Membership is a liveliness subscriber with history on a key expression: it learns the tokens already
declared at once and every later appearance or disappearance, keeps the set of live keys under a Condition,
and lets a thread wait for a set of keys with a timeout. SIGKILL of a client is seen in milliseconds; a frozen
process only after the link lease. It also counts every key's appearances, so a waiter can tell a process that
came back (a restart, or a Zenoh client that reconnected by itself and declared its tokens again) from the one
it saw before: `appearances(key)` and `wait_reappeared(key, seen, ...)`.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable, Iterable

import zenoh

from wire.session import callback

log = logging.getLogger("falconet.wire")


class Membership:
    """The live liveliness tokens under `key_expr`; `on_change(key, alive)` runs in Zenoh's thread (keep it
    O(µs))."""

    def __init__(
        self, session: zenoh.Session, key_expr: str, on_change: Callable[[str, bool], None] | None = None
    ) -> None:
        self._alive: set[str] = set()
        self._appeared: dict[str, int] = {}  # key -> how many times it became alive
        self._cond = threading.Condition()
        self._on_change = on_change
        self._sub = session.liveliness().declare_subscriber(key_expr, callback(self._on_sample), history=True)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        alive = sample.kind == zenoh.SampleKind.PUT
        with self._cond:
            if alive:
                if key not in self._alive:
                    self._appeared[key] = self._appeared.get(key, 0) + 1
                self._alive.add(key)
            else:
                self._alive.discard(key)
            self._cond.notify_all()
        if self._on_change is not None:
            self._on_change(key, alive)

    def alive(self) -> set[str]:
        with self._cond:
            return set(self._alive)

    def is_alive(self, key: str) -> bool:
        with self._cond:
            return key in self._alive

    def appearances(self, key: str) -> int:
        """How many times `key` became alive since this Membership was created."""
        with self._cond:
            return self._appeared.get(key, 0)

    def wait_reappeared(self, key: str, seen: int, timeout: float | None, stop: threading.Event | None = None) -> bool:
        """Wait until `key` is alive after more than `seen` appearances (it came back); True when it did."""
        deadline = None if timeout is None else time.monotonic() + timeout
        with self._cond:
            while True:
                if key in self._alive and self._appeared.get(key, 0) > seen:
                    return True
                left = None if deadline is None else deadline - time.monotonic()
                if (left is not None and left <= 0) or (stop is not None and stop.is_set()):
                    return False
                self._cond.wait(left if left is not None else 1.0)

    def wait_for(self, keys: Iterable[str], timeout: float | None, stop: threading.Event | None = None) -> set[str]:
        """Wait until every key is alive; returns the keys still missing (empty: all there).

        Returns early (with what is missing) when `stop` is set; a waiter on `stop` must call wake().
        """
        want = set(keys)
        deadline = None if timeout is None else time.monotonic() + timeout
        with self._cond:
            while True:
                missing = want - self._alive
                if not missing or (stop is not None and stop.is_set()):
                    return missing
                left = None if deadline is None else deadline - time.monotonic()
                if left is not None and left <= 0:
                    return missing
                self._cond.wait(left if left is not None else 1.0)

    def wait_gone(self, keys: Iterable[str], timeout: float | None) -> set[str]:
        """Wait until none of the keys is alive; returns the keys still alive."""
        want = set(keys)
        deadline = None if timeout is None else time.monotonic() + timeout
        with self._cond:
            while True:
                present = want & self._alive
                left = None if deadline is None else deadline - time.monotonic()
                if not present or (left is not None and left <= 0):
                    return present
                self._cond.wait(left)

    def wake(self) -> None:
        """Wake waiters (after setting their stop event)."""
        with self._cond:
            self._cond.notify_all()

    def close(self) -> None:
        try:
            self._sub.undeclare()
        except Exception:  # the session may already be closed
            pass


def wait_for_tokens(
    session: zenoh.Session, keys: Iterable[str], timeout: float, stop: threading.Event | None = None
) -> set[str]:
    """One-shot: wait for every key's liveliness token; returns the missing keys (empty: all there)."""
    keys = set(keys)
    prefix = _common_prefix(keys)
    members = Membership(session, prefix + "**" if prefix.endswith("/") else prefix)
    try:
        return members.wait_for(keys, timeout, stop)
    finally:
        members.close()


def _common_prefix(keys: set[str]) -> str:
    ordered = sorted(keys)
    if len(ordered) == 1:
        return ordered[0]
    first, last = ordered[0], ordered[-1]
    i = 0
    while i < min(len(first), len(last)) and first[i] == last[i]:
        i += 1
    return first[: first.rfind("/", 0, i + 1) + 1]


__all__ = ["Membership", "wait_for_tokens"]
