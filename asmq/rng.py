"""One seeded random stream per run, identical in plain Python and in the compiled loop.

numpy's generators cannot be shared between numba code and plain Python step for step, so
the project uses SplitMix64 (Steele, Lea and Flood 2014): a 64-bit state, one addition and
a few multiply-xorshifts per draw. The plain class and the compiled functions below are two
spellings of the same arithmetic; `tests/test_rng.py` checks that they agree.

Draws:
- `random()`: a float in [0, 1) from the top 53 bits;
- `below(n)`: an int in [0, n) by the multiply-shift on the top 32 bits (n < 2**32).
"""

from __future__ import annotations

import numba
import numpy as np

MASK64 = (1 << 64) - 1
GOLDEN = 0x9E3779B97F4A7C15
MIX1 = 0xBF58476D1CE4E5B9
MIX2 = 0x94D049BB133111EB


def seed_state(seed: int) -> int:
    """The starting state for a seed: the seed itself, folded into 64 bits."""
    return int(seed) & MASK64


class SplitMix64:
    """The plain-Python stream, used by the reference implementation and the tests."""

    def __init__(self, seed: int):
        self.state = seed_state(seed)

    def next_u64(self) -> int:
        self.state = (self.state + GOLDEN) & MASK64
        z = self.state
        z = ((z ^ (z >> 30)) * MIX1) & MASK64
        z = ((z ^ (z >> 27)) * MIX2) & MASK64
        return z ^ (z >> 31)

    def random(self) -> float:
        return (self.next_u64() >> 11) * (1.0 / 9007199254740992.0)

    def below(self, n: int) -> int:
        return ((self.next_u64() >> 32) * n) >> 32


_GOLDEN = np.uint64(GOLDEN)
_MIX1 = np.uint64(MIX1)
_MIX2 = np.uint64(MIX2)
_S11 = np.uint64(11)
_S27 = np.uint64(27)
_S30 = np.uint64(30)
_S31 = np.uint64(31)
_S32 = np.uint64(32)


@numba.njit(cache=True, inline="always")
def next_u64(state):
    """Advance `state` (a uint64 array of length 1) and return the next 64-bit draw."""
    s = state[0] + _GOLDEN
    state[0] = s
    z = (s ^ (s >> _S30)) * _MIX1
    z = (z ^ (z >> _S27)) * _MIX2
    return z ^ (z >> _S31)


@numba.njit(cache=True, inline="always")
def random01(state):
    return np.float64(next_u64(state) >> _S11) * (1.0 / 9007199254740992.0)


@numba.njit(cache=True, inline="always")
def below(state, n):
    return np.int64(((next_u64(state) >> _S32) * np.uint64(n)) >> _S32)


def new_state(seed: int) -> np.ndarray:
    """The compiled stream's state: a one-element uint64 array."""
    return np.array([seed_state(seed)], dtype=np.uint64)
