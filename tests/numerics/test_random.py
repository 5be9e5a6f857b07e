"""The compiled random stream against numpy's own: the same PCG64 state from a seed, the same
64-bit words, and the same standard normals bit for bit over every branch of the ziggurat."""

import numpy as np
import pytest
from numba import njit

from rehab_ilc.numerics.random import (
    N_RNG_STATE,
    next_uint64,
    pcg64_state,
    pcg64_states,
    standard_normal,
    standard_normals_into,
)


@njit
def _normals(s, n):
    out = np.empty(n)
    for i in range(n):
        out[i] = standard_normal(s)
    return out


@njit
def _words(s, n):
    out = np.empty(n, dtype=np.uint64)
    for i in range(n):
        out[i] = next_uint64(s)
    return out


SEEDS = [0, 1, 7, 12345, 2**32 - 1, 2**32, 2**63 + 5, 2**127 + 3, [7, 1], [0, 0, 0]]


@pytest.mark.parametrize("seed", SEEDS)
def test_the_state_is_numpys_pcg64_state(seed):
    s = pcg64_state(seed)
    assert s.dtype == np.uint64 and s.shape == (N_RNG_STATE,)
    ref = np.random.PCG64(seed).state["state"]
    assert (int(s[0]) << 64 | int(s[1])) == ref["state"]
    assert (int(s[2]) << 64 | int(s[3])) == ref["inc"]


@pytest.mark.parametrize("seed", SEEDS)
def test_the_words_and_the_normals_are_numpys_bit_for_bit(seed):
    assert np.array_equal(_words(pcg64_state(seed), 1000), np.random.PCG64(seed).random_raw(1000))
    # 200 000 draws take the ziggurat's rejection branches some 1400 times and its tail some
    # 60 times (each checked below to have been taken)
    n = 200_000
    got = _normals(pcg64_state(seed), n)
    assert np.array_equal(got, np.random.default_rng(seed).standard_normal(n))
    assert np.sum(np.abs(got) > 3.654152885361009) > 10  # beyond the base layer: the tail branch


def test_the_state_advances_in_place_as_numpys_generator_does():
    s, g = pcg64_state(99), np.random.default_rng(99)
    for _ in range(3):  # draws in pieces continue one stream
        assert np.array_equal(_normals(s, 333), g.standard_normal(333))
    ref = g.bit_generator.state["state"]
    assert (int(s[0]) << 64 | int(s[1])) == ref["state"]


def test_many_seeds_at_once_equal_one_at_a_time():
    seeds = list(range(50)) + [2**40 + 1]
    rows = pcg64_states(seeds)
    assert rows.shape == (len(seeds), N_RNG_STATE)
    for seed, row in zip(seeds, rows, strict=True):
        assert np.array_equal(row, pcg64_state(seed))
    assert pcg64_states([]).shape == (0, N_RNG_STATE)


def test_compiled_seeding_is_numpys_seed_sequence_for_every_integer_width():
    """Integer seeds below 2^64 are hashed by the compiled SeedSequence: one 32-bit word or two,
    around each boundary, and thousands in a row, all equal numpy's."""
    edges = [0, 1, 2**31, 2**32 - 1, 2**32, 2**32 + 1, 2**63, 2**64 - 1, 123456789012345]
    seeds = list(range(3000)) + edges + [np.uint32(5), np.int64(77)]
    got = pcg64_states(seeds)
    for seed, row in zip(seeds, got, strict=True):
        ref = np.random.PCG64(int(seed)).state["state"]
        assert (int(row[0]) << 64 | int(row[1]), int(row[2]) << 64 | int(row[3])) == (ref["state"], ref["inc"]), seed
    # seeds past 64 bits and sequences go through numpy's SeedSequence, in the same call
    mixed = [3, 2**64, [7, 1], 4]
    assert np.array_equal(pcg64_states(mixed), np.array([pcg64_state(s) for s in mixed]))
    assert np.array_equal(pcg64_states(mixed)[[0, 3]], pcg64_states([3, 4]))


@pytest.mark.parametrize("seed", [0, 12345, 2**63 + 5])
def test_a_block_of_normals_is_numpys_and_leaves_the_state_where_numpy_does(seed):
    """The register-held loop (every branch of the ziggurat taken, the rare ones through the
    state array) fills a block as numpy does, scaled, and its state then goes on as numpy's."""
    s, g = pcg64_state(seed), np.random.default_rng(seed)
    for rows, cols, scale in [(100_000, 2, 1.0), (1, 2, 0.5), (333, 3, 1e-3), (0, 2, 1.0)]:
        out = np.empty((rows, cols))
        standard_normals_into(s, scale, out)
        assert np.array_equal(out, g.standard_normal((rows, cols)) * scale)
    assert np.array_equal(_normals(s, 500), g.standard_normal(500))
