"""numpy's default random stream, drawn inside the compiled kernels from a state array.

``np.random.default_rng(seed).standard_normal()`` is a PCG64 generator (a 128-bit LCG with
the XSL-RR output) and numpy's 256-layer ziggurat. The kernels draw the very same numbers
from a member's state, four uint64 words ``(state_high, state_low, inc_high, inc_low)``
(:func:`pcg64_state`), advanced in place. A batch then passes every member's generator as
one ``(B, 4)`` array instead of one numpy ``Generator`` object each, which numba unboxes
one by one through ctypes (tens of microseconds a member). The tests hold the stream to
numpy's, bit for bit, over every branch of the ziggurat.
"""

from __future__ import annotations

import math

import numpy as np
from llvmlite import ir
from numba.core import types
from numba.extending import intrinsic

# numpy's ziggurat tables for the standard normal, as numba's own Generator support carries
# them (the same values as numpy's ziggurat_constants.h)
from numba.np.random._constants import fi_double, ki_double, wi_double, ziggurat_nor_inv_r, ziggurat_nor_r

from .jit import kernel, leaf

N_RNG_STATE = 4  # uint64 words: state (high, low), increment (high, low)

_MASK32 = np.uint64(0xFFFFFFFF)
_S32 = np.uint64(32)
_MULT_HIGH = np.uint64(2549297995355413924)  # PCG's default 128-bit multiplier
_MULT_LOW = np.uint64(4865540595714422341)
_KI = np.asarray(ki_double, dtype=np.uint64)
_WI = np.asarray(wi_double, dtype=np.float64)
_FI = np.asarray(fi_double, dtype=np.float64)
_NOR_R = float(ziggurat_nor_r)
_NOR_INV_R = float(ziggurat_nor_inv_r)
_TWO_M53 = 1.0 / 9007199254740992.0


@intrinsic
def _mul_high(typingctx, a, b):
    """The high 64 bits of the 128-bit product of two uint64, as one LLVM i128 multiply (one
    ``mul`` instruction on x86-64 and AArch64)."""
    sig = types.uint64(types.uint64, types.uint64)

    def codegen(context, builder, signature, args):
        wide = ir.IntType(128)
        product = builder.mul(builder.zext(args[0], wide), builder.zext(args[1], wide))
        return builder.trunc(builder.lshr(product, ir.Constant(wide, 64)), ir.IntType(64))

    return sig, codegen


@leaf
def _step(s):
    """state <- state * multiplier + increment (mod 2^128), in place."""
    hi, lo = s[0], s[1]
    new_lo = lo * _MULT_LOW
    new_hi = _mul_high(lo, _MULT_LOW) + lo * _MULT_HIGH + hi * _MULT_LOW
    out_lo = new_lo + s[3]
    carry = np.uint64(1) if out_lo < new_lo else np.uint64(0)
    s[0] = new_hi + s[2] + carry
    s[1] = out_lo


@leaf
def next_uint64(s):
    """The next 64 random bits of the stream of state ``s``.

    Parameters
    ----------
    s : numpy.ndarray
        (N_RNG_STATE,) uint64 generator state (:func:`pcg64_state`), advanced in place.

    Returns
    -------
    numpy.uint64
        The 64 bits, PCG64's XSL-RR output: numpy's ``PCG64.random_raw()``.
    """
    _step(s)
    hi, lo = s[0], s[1]
    x = hi ^ lo
    rot = hi >> np.uint64(58)
    return (x >> rot) | (x << ((np.uint64(64) - rot) & np.uint64(63)))


@leaf
def next_double(s):
    """A uniform double in [0, 1) from the stream of state ``s``, as numpy makes it.

    Parameters
    ----------
    s : numpy.ndarray
        (N_RNG_STATE,) uint64 generator state (:func:`pcg64_state`), advanced in place.

    Returns
    -------
    float
        The top 53 bits of :func:`next_uint64` times 2^-53.
    """
    return np.float64(next_uint64(s) >> np.uint64(11)) * _TWO_M53


@leaf
def _ziggurat(s, r):
    """numpy's ziggurat for the standard normal from its first 64-bit word ``r`` (drawn from
    the stream of ``s``): the layer, sign and magnitude from ``r``; a rejected draw goes on
    with further words of ``s``."""
    while True:
        idx = r & np.uint64(0xFF)  # unsigned: indexing needs no negative-index wraparound
        r = r >> np.uint64(8)
        rabs = (r >> np.uint64(1)) & np.uint64(0x000FFFFFFFFFFFFF)
        x = np.float64(rabs) * _WI[idx]
        if r & np.uint64(1):
            x = -x
        if rabs < _KI[idx]:
            return x  # 99.3 % of draws
        if idx == np.uint64(0):
            while True:  # the tail beyond the base layer
                xx = -_NOR_INV_R * math.log1p(-next_double(s))
                yy = -math.log1p(-next_double(s))
                if yy + yy > xx * xx:
                    return -(_NOR_R + xx) if ((rabs >> np.uint64(8)) & np.uint64(1)) else _NOR_R + xx
        elif (_FI[idx - np.uint64(1)] - _FI[idx]) * next_double(s) + _FI[idx] < math.exp(-0.5 * x * x):
            return x
        r = next_uint64(s)


@leaf
def standard_normal(s):
    """One standard normal from the stream of state ``s``: numpy's ziggurat.

    Parameters
    ----------
    s : numpy.ndarray
        (N_RNG_STATE,) uint64 generator state (:func:`pcg64_state`), advanced in place.

    Returns
    -------
    float
        The same number ``Generator.standard_normal()`` gives.
    """
    return _ziggurat(s, next_uint64(s))


@leaf
def standard_normals_into(s, scale, out):
    """``out`` (n, c) filled row by row with standard normals from the stream of ``s`` times
    ``scale``: ``default_rng(seed).standard_normal((n, c)) * scale``. The state stays in
    registers while the ziggurat's first test accepts (99.3 % of draws), which is what makes
    this faster than one :func:`standard_normal` call per value.

    Parameters
    ----------
    s : numpy.ndarray
        (N_RNG_STATE,) uint64 generator state (:func:`pcg64_state`), advanced in place.
    scale : float
        The factor on every draw (e.g. a noise's standard deviation).
    out : numpy.ndarray
        (n, c) float64 output: receives the scaled draws.
    """
    hi, lo, inc_hi, inc_lo = s[0], s[1], s[2], s[3]
    for i in range(out.shape[0]):
        for j in range(out.shape[1]):
            new_lo = lo * _MULT_LOW
            new_hi = _mul_high(lo, _MULT_LOW) + lo * _MULT_HIGH + hi * _MULT_LOW
            lo = new_lo + inc_lo
            hi = new_hi + inc_hi + (np.uint64(1) if lo < new_lo else np.uint64(0))
            x = hi ^ lo  # XSL-RR output
            rot = hi >> np.uint64(58)
            r = (x >> rot) | (x << ((np.uint64(64) - rot) & np.uint64(63)))
            idx = r & np.uint64(0xFF)
            rabs = (r >> np.uint64(9)) & np.uint64(0x000FFFFFFFFFFFFF)
            if rabs < _KI[idx]:
                v = np.float64(rabs) * _WI[idx]
                out[i, j] = (-v if (r >> np.uint64(8)) & np.uint64(1) else v) * scale
            else:  # the rest of the ziggurat, on the state array
                s[0], s[1] = hi, lo
                out[i, j] = _ziggurat(s, r) * scale
                hi, lo = s[0], s[1]
    s[0], s[1] = hi, lo


@kernel
def _seed_rows(words, out):
    """PCG64's seeding from SeedSequence words: ``words`` (B, 4) uint64 -> ``out`` (B, 4)."""
    one = np.uint64(1)
    for b in range(words.shape[0]):
        s = out[b]
        # increment = (initseq << 1) | 1, from the 128-bit initseq (words 2, 3)
        s[2] = (words[b, 2] << one) | (words[b, 3] >> np.uint64(63))
        s[3] = (words[b, 3] << one) | one
        s[0] = np.uint64(0)
        s[1] = np.uint64(0)
        _step(s)
        lo = s[1] + words[b, 1]  # state += initstate (words 0, 1)
        s[0] = s[0] + words[b, 0] + (one if lo < s[1] else np.uint64(0))
        s[1] = lo
        _step(s)


# numpy's SeedSequence (its hash constants; a pool of four 32-bit words), in uint64 arithmetic
# masked to 32 bits (numba widens 32-bit integer products to 64 bits)
_INIT_A, _MULT_A = np.uint64(0x43B0D7E5), np.uint64(0x931E8875)
_INIT_B, _MULT_B = np.uint64(0x8B51F9DD), np.uint64(0x58F38DED)
_MIX_L, _MIX_R = np.uint64(0xCA01F9DD), np.uint64(0x4973F715)
_X16 = np.uint64(16)
_POOL = 4


@leaf
def _hashmix(value, h):
    value = value ^ h[0]
    h[0] = (h[0] * _MULT_A) & _MASK32
    value = (value * h[0]) & _MASK32
    return value ^ (value >> _X16)


@leaf
def _mix(x, y):
    r = ((_MIX_L * x) - (_MIX_R * y)) & _MASK32
    return r ^ (r >> _X16)


@kernel
def _seed_sequence_words(seeds, words):
    """``SeedSequence(seed).generate_state(4, np.uint64)`` for each seed 0 <= seed < 2^64
    (``seeds`` (B,) uint64) into ``words`` (B, 4) uint64: numpy's hashing of the seed's 32-bit
    words into the pool, then of the pool into the state words."""
    h = np.empty(1, dtype=np.uint64)
    entropy = np.empty(2, dtype=np.uint64)
    pool = np.empty(_POOL, dtype=np.uint64)
    out = np.empty(2 * N_RNG_STATE, dtype=np.uint64)
    for b in range(seeds.shape[0]):
        seed = seeds[b]
        entropy[0] = seed & _MASK32
        entropy[1] = seed >> _S32
        n_entropy = 2 if entropy[1] != 0 else 1  # the seed's words, least significant first
        h[0] = _INIT_A
        for i in range(_POOL):
            pool[i] = _hashmix(entropy[i] if i < n_entropy else np.uint64(0), h)
        for i_src in range(_POOL):
            for i_dst in range(_POOL):
                if i_src != i_dst:
                    pool[i_dst] = _mix(pool[i_dst], _hashmix(pool[i_src], h))
        c = _INIT_B
        for i in range(2 * N_RNG_STATE):
            v = pool[i % _POOL] ^ c
            c = (c * _MULT_B) & _MASK32
            v = (v * c) & _MASK32
            out[i] = v ^ (v >> _X16)
        for i in range(N_RNG_STATE):  # little-endian pairs of 32-bit words
            words[b, i] = out[2 * i] | (out[2 * i + 1] << _S32)


def pcg64_states(seeds) -> np.ndarray:
    """The states of ``np.random.default_rng(seed)`` for each seed. Integer seeds below 2^64
    are hashed here, compiled, all at once; others by numpy's SeedSequence.

    Parameters
    ----------
    seeds : iterable
        B seeds, each an int >= 0 or a sequence of them, as numpy's ``SeedSequence`` takes it.

    Returns
    -------
    numpy.ndarray
        (B, :data:`N_RNG_STATE`) uint64, one generator state a row.
    """
    seeds = list(seeds)
    words = np.empty((len(seeds), N_RNG_STATE), dtype=np.uint64)
    small = [b for b, seed in enumerate(seeds) if isinstance(seed, (int, np.integer)) and 0 <= seed < 2**64]
    if small:
        rows = np.empty((len(small), N_RNG_STATE), dtype=np.uint64)
        _seed_sequence_words(np.array([seeds[b] for b in small], dtype=np.uint64), rows)
        words[small] = rows
    if len(small) < len(seeds):
        others = set(range(len(seeds))) - set(small)
        for b in sorted(others):
            words[b] = np.random.SeedSequence(seeds[b]).generate_state(N_RNG_STATE, np.uint64)
    out = np.empty_like(words)
    if len(seeds):
        _seed_rows(words, out)
    return out


def pcg64_state(seed) -> np.ndarray:
    """The state of ``np.random.default_rng(seed)``.

    Parameters
    ----------
    seed : int or sequence of int
        The seed (>= 0), as numpy's ``SeedSequence`` takes it.

    Returns
    -------
    numpy.ndarray
        (:data:`N_RNG_STATE`,) uint64 ``(state_high, state_low, inc_high, inc_low)``.
    """
    return pcg64_states([seed])[0]
