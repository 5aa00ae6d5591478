"""numpy's SeedSequence and PCG64 (the bit generator of `np.random.default_rng`) as compiled code, bit for bit.

A world reseeded at every trial pays numpy's per-call overhead several times per trial (a SeedSequence, a
PCG64, a Generator, then each draw), which in a short trial costs more than its steps. The functions here
compute the same words and draw the same numbers from a PCG64 state held in a small uint64 array (`State`);
docs/performance.md, "The in-process step", says where they are used and how they are tested.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from policy_store.aot import njit

# A PCG64 state as a uint64 array: the 128-bit LCG state and increment as (high, low) halves, then
# has_uint32 and uinteger (the buffered upper half of the last 64-bit draw, which next_uint32 returns next).
STATE_HI, STATE_LO, INC_HI, INC_LO, HAS_UINT32, UINTEGER = range(6)
STATE_WORDS = 6
MAX_FAST_SEED = 2**32 - 1
"""Seeds 0 .. MAX_FAST_SEED are one uint32 word, hashed here; other seeds go through numpy's SeedSequence."""

_M32 = np.uint64(0xFFFFFFFF)
_S16, _S32, _S58 = np.uint64(16), np.uint64(32), np.uint64(58)
_INIT_A, _MULT_A = np.uint64(0x43B0D7E5), np.uint64(0x931E8875)
_INIT_B, _MULT_B = np.uint64(0x8B51F9DD), np.uint64(0x58F38DED)
_MIX_L, _MIX_R = np.uint64(0xCA01F9DD), np.uint64(0x4973F715)
_MUL_HI, _MUL_LO = np.uint64(0x2360ED051FC65DA4), np.uint64(0x4385DF649FCCF645)  # PCG's 128-bit multiplier
_POOL = 4


@njit(cache=True)
def _hashmix(value: np.uint64, hash_const: np.ndarray) -> np.uint64:
    value = (value ^ hash_const[0]) & _M32
    hash_const[0] = (hash_const[0] * _MULT_A) & _M32
    value = (value * hash_const[0]) & _M32
    return value ^ (value >> _S16)


@njit(cache=True)
def _mix(x: np.uint64, y: np.uint64) -> np.uint64:
    result = (_MIX_L * x - _MIX_R * y) & _M32
    return result ^ (result >> _S16)


@njit(cache=True)
def seed_sequence_words(entropy: np.ndarray, n_words: int) -> np.ndarray:
    """`SeedSequence(entropy).generate_state(n_words)` (uint32 words, as uint64 values) for the entropy given as
    its uint32 words (`entropy`, uint64 values below 2**32), with the default pool size and no spawn key."""
    pool = np.zeros(_POOL, np.uint64)
    hash_const = np.full(1, _INIT_A)
    for i in range(_POOL):
        pool[i] = _hashmix(entropy[i] if i < entropy.shape[0] else np.uint64(0), hash_const)
    for i_src in range(_POOL):
        for i_dst in range(_POOL):
            if i_src != i_dst:
                pool[i_dst] = _mix(pool[i_dst], _hashmix(pool[i_src], hash_const))
    for i_src in range(_POOL, entropy.shape[0]):
        for i_dst in range(_POOL):
            pool[i_dst] = _mix(pool[i_dst], _hashmix(entropy[i_src], hash_const))
    out = np.empty(n_words, np.uint64)
    h = _INIT_B
    for i in range(n_words):
        v = (pool[i % _POOL] ^ h) & _M32
        h = (h * _MULT_B) & _M32
        v = (v * h) & _M32
        out[i] = v ^ (v >> _S16)
    return out


@njit(cache=True)
def sequence_word(first: int, second: int) -> int:
    """`SeedSequence([first, second]).generate_state(1)[0]` for 0 <= first, second <= MAX_FAST_SEED."""
    entropy = np.empty(2, np.uint64)
    entropy[0], entropy[1] = first, second
    return np.int64(seed_sequence_words(entropy, 1)[0])


@njit(cache=True)
def _mul128(ah: np.uint64, al: np.uint64, bh: np.uint64, bl: np.uint64) -> tuple[np.uint64, np.uint64]:
    """(ah, al) * (bh, bl) modulo 2**128, as (high, low) 64-bit halves."""
    a0, a1, b0, b1 = al & _M32, al >> _S32, bl & _M32, bl >> _S32
    p00, p01, p10, p11 = a0 * b0, a0 * b1, a1 * b0, a1 * b1
    mid = (p00 >> _S32) + (p01 & _M32) + (p10 & _M32)
    carry_hi = p11 + (p01 >> _S32) + (p10 >> _S32) + (mid >> _S32)
    return carry_hi + al * bh + ah * bl, al * bl


@njit(cache=True)
def _step(st: np.ndarray) -> None:
    """One LCG step: state = state * multiplier + increment (mod 2**128)."""
    hi, lo = _mul128(st[STATE_HI], st[STATE_LO], _MUL_HI, _MUL_LO)
    new_lo = lo + st[INC_LO]
    st[STATE_HI] = hi + st[INC_HI] + (np.uint64(1) if new_lo < lo else np.uint64(0))
    st[STATE_LO] = new_lo


@njit(cache=True)
def seed_state(st: np.ndarray, seed: int) -> None:
    """Write into `st` the state of `np.random.PCG64(seed)` for 0 <= seed <= MAX_FAST_SEED."""
    words = seed_sequence_words(np.full(1, np.uint64(seed)), 8)
    init_hi, init_lo = words[0] | (words[1] << _S32), words[2] | (words[3] << _S32)
    seq_hi, seq_lo = words[4] | (words[5] << _S32), words[6] | (words[7] << _S32)
    st[STATE_HI], st[STATE_LO] = np.uint64(0), np.uint64(0)
    st[INC_HI] = (seq_hi << np.uint64(1)) | (seq_lo >> np.uint64(63))
    st[INC_LO] = (seq_lo << np.uint64(1)) | np.uint64(1)
    _step(st)
    lo = st[STATE_LO] + init_lo
    st[STATE_HI] = st[STATE_HI] + init_hi + (np.uint64(1) if lo < init_lo else np.uint64(0))
    st[STATE_LO] = lo
    _step(st)
    st[HAS_UINT32], st[UINTEGER] = np.uint64(0), np.uint64(0)


@njit(cache=True)
def next_uint64(st: np.ndarray) -> np.uint64:
    """The bit generator's next 64-bit output (XSL-RR of the stepped state)."""
    _step(st)
    hi, lo = st[STATE_HI], st[STATE_LO]
    v, r = hi ^ lo, hi >> _S58
    return (v >> r) | (v << ((np.uint64(64) - r) & np.uint64(63)))


@njit(cache=True)
def next_uint32(st: np.ndarray) -> np.uint64:
    """The bit generator's next 32-bit output: the low half of a 64-bit draw, then its buffered high half."""
    if st[HAS_UINT32] != 0:
        st[HAS_UINT32] = np.uint64(0)
        return st[UINTEGER]
    v = next_uint64(st)
    st[HAS_UINT32], st[UINTEGER] = np.uint64(1), v >> _S32
    return v & _M32


@njit(cache=True)
def below(st: np.ndarray, n: int) -> int:
    """`Generator.integers(n)` for 1 <= n <= 2**32: Lemire's multiply-and-reject on next_uint32."""
    if n == 1:
        return np.int64(0)
    un = np.uint64(n)
    m = next_uint32(st) * un
    if (m & _M32) < un:
        threshold = (np.uint64(0x100000000) - un) % un
        while (m & _M32) < threshold:
            m = next_uint32(st) * un
    return np.int64(m >> _S32)


@njit(cache=True)
def sample(st: np.ndarray, population: int, out: np.ndarray) -> None:
    """`Generator.choice(population, len(out), replace=False)` into `out`, drawn as numpy draws it: Floyd's
    algorithm then a shuffle of the sample, or for a large sample of a population above 10,000 a partial
    shuffle of the whole population."""
    size = out.shape[0]
    if population > 10_000 and size > population // 50:  # numpy's tail shuffle of the whole population
        idx = np.arange(population)
        for i in range(population - 1, max(population - size, 1) - 1, -1):
            k = below(st, i + 1)
            idx[i], idx[k] = idx[k], idx[i]
        out[:] = idx[population - size :]
        return
    taken = np.zeros(population, np.bool_)
    for j in range(population - size, population):
        val = below(st, j + 1)
        pick = j if taken[val] else val
        taken[pick] = True
        out[j - population + size] = pick
    for i in range(size - 1, 0, -1):
        k = below(st, i + 1)
        out[i], out[k] = out[k], out[i]


_U1, _I1 = "uint64[::1]", "int64[::1]"
SIGNATURES = {
    "seed_sequence_words": f"{_U1}({_U1}, int64)",
    "sequence_word": "int64(int64, int64)",
    "seed_state": f"void({_U1}, int64)",
    "next_uint64": f"uint64({_U1})",
    "below": f"int64({_U1}, int64)",
    "sample": f"void({_U1}, int64, {_I1})",
}
"""The functions Python calls, with the signatures the ahead-of-time module exports them with (policy_store/aot.py):
a state is a C-contiguous uint64 array (`new_state`), `sample`'s output a C-contiguous int64 array; in that module
nothing checks these types, so the callers pass exactly them."""


def new_state() -> np.ndarray:
    """An all-zero state array, to be filled by `seed_state` or `load_state`."""
    return np.zeros(STATE_WORDS, np.uint64)


def seed_any(st: np.ndarray, seed: Any) -> None:
    """Write into `st` the state of `np.random.default_rng(seed)`'s bit generator: `seed_state` for an int in
    0 .. MAX_FAST_SEED, numpy's own seeding for anything else default_rng accepts (a PCG64 state)."""
    if isinstance(seed, int) and 0 <= seed <= MAX_FAST_SEED:
        seed_state(st, seed)
        return
    state = np.random.default_rng(seed).bit_generator.state
    if state["bit_generator"] != "PCG64":
        raise ValueError(f"seed must give a PCG64 stream, got a {state['bit_generator']} generator")
    load_state(st, state)


def load_state(st: np.ndarray, state: Mapping[str, Any]) -> None:
    """Write a PCG64 `bit_generator.state` dict into `st`."""
    inner = state["state"]
    mask = (1 << 64) - 1
    st[STATE_HI], st[STATE_LO] = inner["state"] >> 64, inner["state"] & mask
    st[INC_HI], st[INC_LO] = inner["inc"] >> 64, inner["inc"] & mask
    st[HAS_UINT32], st[UINTEGER] = state["has_uint32"], state["uinteger"]


def as_state(st: np.ndarray) -> dict[str, Any]:
    """The PCG64 `bit_generator.state` dict of `st`."""
    return {
        "bit_generator": "PCG64",
        "state": {
            "state": (int(st[STATE_HI]) << 64) | int(st[STATE_LO]),
            "inc": (int(st[INC_HI]) << 64) | int(st[INC_LO]),
        },
        "has_uint32": int(st[HAS_UINT32]),
        "uinteger": int(st[UINTEGER]),
    }
