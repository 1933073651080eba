"""numpy's PCG64 stream inside numba: the same doubles as ``Generator.random``, and jumps ahead.

The engine (kernels.py) must see exactly the uniforms the reference loop draws with
``np.random.default_rng(seed_sequence).random(...)``, but most of them are never used (an
evaluation run that ends after 5 of 15 steps leaves 80 of its 120 uniforms unread). Generating
them costs more than the whole algorithm, so the kernels read the stream at the positions they
need and jump over the rest: PCG64 is a 128-bit LCG, state' = MULT * state + inc (mod 2^128),
so d steps are one multiply-add, state_d = A_d * state + G_d * inc with A_d = MULT^d and
G_d = 1 + MULT + ... + MULT^(d-1). A double is numpy's ``(next_uint64 >> 11) * 2^-53`` of the
XSL-RR output of the new state (numpy/random/src/pcg64/pcg64.h). tests/learner/test_pcg64.py
checks both against numpy.

A stream is a row ``[state_hi, state_lo, inc_hi, inc_lo]`` of a uint64 array, which the kernels
hold in four local variables while they use it; every 128-bit number is a (hi, lo) pair of
uint64 (numba has no 128-bit integers). Jumps are looked up in a table of (A_d, G_d) for every
d the kernels need (shorter than two blocks of uniforms).
"""

from __future__ import annotations

import numpy as np
from numba import njit
from numpy.typing import NDArray

U64 = NDArray[np.uint64]

MULT = 0x2360ED051FC65DA44385DF649FCCF645
"""PCG_DEFAULT_MULTIPLIER_128."""
_MASK64 = (1 << 64) - 1
_MASK128 = (1 << 128) - 1
_M32 = np.uint64(0xFFFFFFFF)
_S32 = np.uint64(32)
_ONE = np.uint64(1)
_ZERO = np.uint64(0)
_MULT_HI = np.uint64(MULT >> 64)
_MULT_LO = np.uint64(MULT & _MASK64)
_TO_DOUBLE = 1.0 / 9007199254740992.0  # 2^-53


def stream_states(seeds: list[np.random.SeedSequence]) -> U64:
    """One stream row per seed, the state ``np.random.default_rng(seed)`` starts from."""
    out = np.empty((len(seeds), 4), dtype=np.uint64)
    for k, seed in enumerate(seeds):
        st = np.random.PCG64(seed).state["state"]
        out[k] = _split(st["state"]) + _split(st["inc"])
    return out


def jump_table(n: int) -> U64:
    """(A_d, G_d) for every jump length d < n, as rows ``[A_hi, A_lo, G_hi, G_lo]``."""
    table = np.empty((max(n, 1), 4), dtype=np.uint64)
    a, g = 1, 0
    for d in range(len(table)):
        table[d] = _split(a) + _split(g)
        a, g = (a * MULT) & _MASK128, (g * MULT + 1) & _MASK128
    return table


def _split(x: int) -> tuple[int, int]:
    return x >> 64, x & _MASK64


@njit(cache=True, inline="always")
def _mulhi64(a: np.uint64, b: np.uint64) -> np.uint64:
    """The high 64 bits of the 128-bit product a * b."""
    a0, a1 = a & _M32, a >> _S32
    b0, b1 = b & _M32, b >> _S32
    p00, p01, p10, p11 = a0 * b0, a0 * b1, a1 * b0, a1 * b1
    mid = (p00 >> _S32) + (p01 & _M32) + (p10 & _M32)
    return p11 + (p01 >> _S32) + (p10 >> _S32) + (mid >> _S32)


@njit(cache=True, inline="always")
def _muladd(ah: np.uint64, al: np.uint64, bh: np.uint64, bl: np.uint64, ch: np.uint64,
            cl: np.uint64) -> tuple[np.uint64, np.uint64]:
    """a * b + c (mod 2^128), every number a (hi, lo) pair."""
    lo = al * bl
    hi = _mulhi64(al, bl) + ah * bl + al * bh
    out_lo = lo + cl
    carry = _ONE if out_lo < lo else _ZERO
    return hi + ch + carry, out_lo


@njit(cache=True, inline="always")
def step(hi: np.uint64, lo: np.uint64, inc_hi: np.uint64, inc_lo: np.uint64
         ) -> tuple[np.uint64, np.uint64]:
    """The state after one step: MULT * state + inc."""
    return _muladd(_MULT_HI, _MULT_LO, hi, lo, inc_hi, inc_lo)


@njit(cache=True, inline="always")
def output(hi: np.uint64, lo: np.uint64) -> float:
    """numpy's double of a (new) state: XSL-RR to 64 bits, the top 53 of them times 2^-53."""
    x = hi ^ lo
    rot = hi >> np.uint64(58)
    out = (x >> rot) | (x << ((np.uint64(64) - rot) & np.uint64(63)))
    return float(out >> np.uint64(11)) * _TO_DOUBLE


@njit(cache=True, inline="always")
def jump(hi: np.uint64, lo: np.uint64, inc_hi: np.uint64, inc_lo: np.uint64, d: int,
         small: U64) -> tuple[np.uint64, np.uint64]:
    """The state d steps on, 0 <= d < len(small): A_d * state + G_d * inc.

    Scalars in and out (the kernels keep a stream in four local variables): a numba call
    that takes several arrays costs a reference-count update per array, more than a step."""
    if d == 0:
        return hi, lo
    ch, cl = _muladd(small[d, 2], small[d, 3], inc_hi, inc_lo, _ZERO, _ZERO)
    return _muladd(small[d, 0], small[d, 1], hi, lo, ch, cl)


@njit(cache=True, inline="always")
def read(hi: np.uint64, lo: np.uint64, inc_hi: np.uint64, inc_lo: np.uint64, d: int,
         small: U64) -> tuple[np.uint64, np.uint64, float]:
    """Skip d uniforms, then draw one: the new state and the double."""
    hi, lo = jump(hi, lo, inc_hi, inc_lo, d, small)
    hi, lo = step(hi, lo, inc_hi, inc_lo)
    return hi, lo, output(hi, lo)
