"""ExactStateIndex: the committed nodes of a field grouped by their exact state template, for searches whose
state vigilance is 1.

With state vigilance 1 a search (learn, the vigilant prediction, direct access) can only ever visit nodes whose
state match with the input x is 1: their w_S is > 0 wherever x is, and the overlap |x ^ w_S| summed in order
equals |x| summed in order. The index keeps every distinct template (a "key", by its bytes) with its nodes,
and for every key the other keys that "cover" it in exactly that sense, computed once when a key appears.
The nodes of x's key and of the keys covering it are then the complete candidate set of the search, in
ascending node order; docs/kernels.md gives the argument and when a field uses the index.
"""

from __future__ import annotations

from bisect import insort

import numpy as np

from policy_store.aot import njit

_EMPTY = np.empty(0, np.int64)


@njit(cache=True)
def _support(x: np.ndarray, words: int) -> np.ndarray:
    """Bit words of the entries of x that are > 0."""
    bits = np.zeros(words, np.uint64)
    for k in range(x.shape[0]):
        if x[k] > 0.0:
            bits[k // 64] |= np.uint64(1) << np.uint64(k % 64)
    return bits


@njit(cache=True)
def _sums_equal(keys: np.ndarray, t: int, x: int) -> bool:
    """Whether the in-order sum of min(key t, key x) reaches the in-order sum of key x: state match 1 of
    template t with input x, as the kernels compute it, once t's support covers x's."""
    num = 0.0
    total = 0.0
    for k in range(keys.shape[1]):
        xk = keys[x, k]
        v = keys[t, k]
        num += v if v < xk else xk
        total += xk
    return num >= total


@njit(cache=True)
def _relations(keys: np.ndarray, bits: np.ndarray, alive: np.ndarray, slot: int) -> tuple[np.ndarray, np.ndarray]:
    """(live keys other than `slot` that cover key `slot`, live keys that key `slot` covers). Key t covers key
    x when t, as a template, has state match 1 with x as the input: t > 0 wherever x > 0 (support bits) and
    _sums_equal."""
    above = np.empty(keys.shape[0], np.int64)
    below = np.empty(keys.shape[0], np.int64)
    na = nb = 0
    words = bits.shape[1]
    for t in range(keys.shape[0]):
        if not alive[t] or t == slot:
            continue
        t_in_x = x_in_t = True  # support of t within that of x, and the other way round
        for word in range(words):
            both = bits[t, word] & bits[slot, word]
            t_in_x = t_in_x and both == bits[t, word]
            x_in_t = x_in_t and both == bits[slot, word]
        if x_in_t and _sums_equal(keys, t, slot):
            above[na] = t
            na += 1
        if t_in_x and _sums_equal(keys, slot, t):
            below[nb] = t
            nb += 1
    return above[:na], below[:nb]


SIGNATURES = {
    "_support": "uint64[::1](float64[::1], int64)",
    "_relations": "Tuple((int64[::1], int64[::1]))(float64[:, ::1], uint64[:, ::1], boolean[::1], int64)",
}
"""The kernels the index calls from Python, with their signatures (exported by the ahead-of-time module,
policy_store/aot.py); the index passes exactly these types."""


class ExactStateIndex:
    """Distinct state templates of a field's committed nodes, their nodes, and which templates cover which.

    `add(j, template)` registers a newly committed node, `move(j, template)` a node whose template changed;
    `candidates(x)` gives, for an input x that is some node's template, the ascending indices of every
    committed node that has state match 1 with x (None when x is no node's template: the caller scans).
    """

    def __init__(self, state_dim: int) -> None:
        self._words = (state_dim + 63) // 64
        self._slot_of: dict[bytes, int] = {}
        self._bytes: list[bytes] = []
        self._nodes: list[list[int]] = []  # per key slot: its nodes, ascending
        self._above: list[set[int]] = []  # per key slot: the other keys that cover it
        self._below: list[set[int]] = []  # per key slot: the keys it covers
        self._cand: list[np.ndarray | None] = []  # per key slot: its candidates, built on demand
        self._node_slot: list[int] = []  # per node: its key slot
        self._free: list[int] = []
        self._keys = np.zeros((0, state_dim))  # one row per key slot (dead slots keep stale rows)
        self._bits = np.zeros((0, self._words), np.uint64)
        self._alive = np.zeros(0, np.bool_)

    def __len__(self) -> int:
        """Number of nodes registered."""
        return len(self._node_slot)

    def candidates(self, key: bytes) -> np.ndarray | None:
        """Ascending committed nodes with state match 1 with the input whose bytes are `key`, or None when no
        node has exactly that template."""
        slot = self._slot_of.get(key)
        if slot is None:
            return None
        cand = self._cand[slot]
        if cand is None:
            nodes = list(self._nodes[slot])
            for other in self._above[slot]:
                nodes.extend(self._nodes[other])
            nodes.sort()
            cand = self._cand[slot] = np.array(nodes, np.int64)
        return cand

    def add(self, j: int, template: np.ndarray) -> None:
        """Register node j (the next node index) with state template `template`."""
        if j != len(self._node_slot):
            raise ValueError(f"node {j} is not the next node ({len(self._node_slot)})")
        self._node_slot.append(-1)
        self._place(j, template, template.tobytes())

    def move(self, j: int, template: np.ndarray) -> None:
        """Node j's state template is now `template`."""
        key = template.tobytes()
        if self._bytes[self._node_slot[j]] != key:
            self._move(j, template, key)

    def write(self, nodes: np.ndarray, templates: np.ndarray) -> None:
        """Node nodes[i]'s state template is now templates[i] (K rows), in order: `add` for the next node, `move`
        for any other. A replica's delta mostly rewrites nodes whose template stays, which cost one comparison."""
        raw, size = templates.tobytes(), templates.shape[1] * templates.itemsize
        slots, keys = self._node_slot, self._bytes
        for i, j in enumerate(nodes.tolist()):
            key = raw[i * size : (i + 1) * size]
            if j == len(slots):
                slots.append(-1)
                self._place(j, templates[i], key)
            elif keys[slots[j]] != key:
                self._move(j, templates[i], key)

    # ------------------------------------------------------------------ internals

    def _move(self, j: int, template: np.ndarray, key: bytes) -> None:
        """Node j leaves its key for `key`, another one."""
        old = self._node_slot[j]
        nodes = self._nodes[old]
        nodes.remove(j)
        if nodes:
            self._changed(old)
        else:
            self._drop(old)
        self._place(j, template, key)

    def _place(self, j: int, template: np.ndarray, key: bytes) -> None:
        slot = self._slot_of.get(key)
        if slot is None:
            slot = self._new_slot(template, key)
        insort(self._nodes[slot], j)
        self._node_slot[j] = slot
        self._changed(slot)

    def _changed(self, slot: int) -> None:
        """The nodes of key `slot` changed: forget its cached candidates and those of the keys it covers."""
        self._cand[slot] = None
        for other in self._below[slot]:
            self._cand[other] = None

    def _new_slot(self, template: np.ndarray, key: bytes) -> int:
        if self._free:
            slot = self._free.pop()
            self._bytes[slot] = key
        else:
            slot = len(self._bytes)
            if slot == len(self._alive):
                self._grow(max(64, 2 * slot))
            self._bytes.append(key)
            self._nodes.append([])
            self._above.append(set())
            self._below.append(set())
            self._cand.append(None)
        self._keys[slot] = template
        self._bits[slot] = _support(self._keys[slot], self._words)
        self._alive[slot] = True
        self._slot_of[key] = slot
        above, below = _relations(self._keys, self._bits, self._alive, slot)
        self._above[slot] = set(above.tolist())
        self._below[slot] = set(below.tolist())
        for other in self._above[slot]:
            self._below[other].add(slot)
        for other in self._below[slot]:
            self._above[other].add(slot)
            self._cand[other] = None
        self._cand[slot] = None
        return slot

    def _drop(self, slot: int) -> None:
        """Key `slot` has no nodes left: remove it and its relations."""
        for other in self._below[slot]:
            self._above[other].discard(slot)
            self._cand[other] = None
        for other in self._above[slot]:
            self._below[other].discard(slot)
        self._above[slot], self._below[slot] = set(), set()
        self._cand[slot] = None
        self._alive[slot] = False
        del self._slot_of[self._bytes[slot]]
        self._free.append(slot)

    def _grow(self, capacity: int) -> None:
        keys = np.zeros((capacity, self._keys.shape[1]))
        keys[: len(self._keys)] = self._keys
        bits = np.zeros((capacity, self._words), np.uint64)
        bits[: len(self._bits)] = self._bits
        alive = np.zeros(capacity, np.bool_)
        alive[: len(self._alive)] = self._alive
        self._keys, self._bits, self._alive = keys, bits, alive
