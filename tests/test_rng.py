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


# SplitMix64's published first outputs for seed 0 (Vigna's reference splitmix64.c): the two
# implementations above agree with each other, and these hold them to the generator itself.
KNOWN_FROM_SEED_0 = (0xE220A8397B1DCDAF, 0x6E789E6AA1B965F4, 0x06C45D188009454F)


def test_both_streams_give_splitmix64s_known_answer():
    plain = SplitMix64(0)
    assert tuple(plain.next_u64() for _ in KNOWN_FROM_SEED_0) == KNOWN_FROM_SEED_0
    state = new_state(0)
    assert tuple(int(next_u64(state)) for _ in KNOWN_FROM_SEED_0) == KNOWN_FROM_SEED_0
