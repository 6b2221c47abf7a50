import numba
import numpy as np

from asmq.rng import SplitMix64, below, new_state, next_u64, random01


@numba.njit
def _draws(state, n, bound):
    out = np.empty((n, 3))
    for i in range(n):
        out[i, 0] = np.float64(next_u64(state) >> np.uint64(40))
        out[i, 1] = random01(state)
        out[i, 2] = below(state, bound)
    return out


def test_compiled_and_plain_streams_agree():
    compiled = _draws(new_state(2021), 1000, 6)
    plain = SplitMix64(2021)
    expected = np.array(
        [[plain.next_u64() >> 40, plain.random(), plain.below(6)] for _ in range(1000)]
    )
    np.testing.assert_array_equal(compiled, expected)


def test_draws_are_in_range_and_roughly_uniform():
    rng = SplitMix64(7)
    values = [rng.below(6) for _ in range(60000)]
    counts = np.bincount(values, minlength=6)
    assert counts.min() > 9500 and counts.max() < 10500
    floats = [rng.random() for _ in range(1000)]
    assert 0.0 <= min(floats) and max(floats) < 1.0


def test_seeds_give_different_streams():
    assert SplitMix64(1).next_u64() != SplitMix64(2).next_u64()
