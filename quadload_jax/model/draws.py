"""``jax.random``'s threefry draws on scalar keys, bit for bit, for the rollout's noise.

The rollout draws measurement noise and turbulence at every control instant of every member.  Through
``jax.random`` each draw is a chain of threefry-2x32 hashes that XLA's CPU backend runs as a rolled loop of
five iterations per hash (JAX lowers the hash so on CPU), each a separate small kernel over the batch: ~740 ns
per member for one measurement (fold-ins, a five-way split, five normal (3,) draws; one core, B = 4096).
Written here on (B,) uint32 arrays with the 20 rounds unrolled, the same hashes fuse with the arithmetic around
them.

Same bits as ``jax.random`` with the default threefry implementation and ``jax_threefry_partitionable`` on
(JAX's default): a key is the pair ``(k1, k2)`` of a raw ``PRNGKey``'s two uint32 words, and

- ``fold_in(key, d)`` is ``threefry2x32(key, (0, d))``;
- ``split(key, n)[j]`` is ``fold_in(key, j)`` (the partitionable split);
- the j-th 32-bit word of ``random_bits(key, (n,))`` is the xor of ``threefry2x32(key, (0, j))``'s two words
  (64-bit: the first word shifted up by 32, or'ed with the second);
- ``normal`` is ``sqrt(2) erfinv(u)`` with ``u`` uniform on [nextafter(-1, 0), 1) from the mantissa bits.

``tests/test_vehicle_parts.py`` holds every function to ``jax.random`` (so a JAX release that changed its
streams would be caught there, not silently give other runs).
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
from jax import lax

from ..numerics import computed_once

_ROTATIONS = ((13, 15, 26, 6), (17, 29, 16, 24))
_PARITY = np.uint32(0x1BD11BDA)


def _rotl(x, d: int):
    return (x << np.uint32(d)) | (x >> np.uint32(32 - d))


def threefry2x32(k1, k2, x1, x2):
    """The threefry-2x32 hash (20 rounds, JAX's) of the counter ``(x1, x2)`` under the key ``(k1, k2)``, all
    uint32 arrays of one shape (or broadcastable): the two output words."""
    ks = (k1, k2, k1 ^ k2 ^ _PARITY)
    x1 = x1 + ks[0]
    x2 = x2 + ks[1]
    for j in range(5):
        for r in _ROTATIONS[j % 2]:
            x1 = x1 + x2
            x2 = _rotl(x2, r)
            x2 = x1 ^ x2
        x1 = x1 + ks[(j + 1) % 3]
        x2 = x2 + ks[(j + 2) % 3] + np.uint32(j + 1)
    return x1, x2


def key_words(key):
    """A raw ``PRNGKey`` (2,) uint32 -> its pair of words ``(k1, k2)``."""
    return key[0], key[1]


def fold_in(key: tuple, data):
    """``jax.random.fold_in(key, data)`` on a word pair; ``data`` a non-negative integer (array).  The new
    key is computed once (:func:`~quadload_jax.numerics.computed_once`), not again by every draw that reads it."""
    k1, k2 = key
    return computed_once(threefry2x32(k1, k2, jnp.zeros_like(k1),
                                      jnp.asarray(data).astype(jnp.uint32) + jnp.zeros_like(k1)))


def split(key: tuple, n: int) -> list:
    """``jax.random.split(key, n)`` on a word pair: a list of ``n`` word pairs."""
    return [fold_in(key, j) for j in range(n)]


def _uniform(key: tuple, n: int, dtype, low, high) -> list:
    k1, k2 = key
    zero = jnp.zeros_like(k1)
    out = []
    f64 = np.dtype(dtype) == np.float64
    for j in range(n):
        b1, b2 = threefry2x32(k1, k2, zero, zero + np.uint32(j))
        if f64:
            bits = (b1.astype(jnp.uint64) << np.uint64(32)) | b2.astype(jnp.uint64)
            mant = (bits >> np.uint64(64 - 52)) | np.array(1.0, np.float64).view(np.uint64)
        else:
            bits = b1 ^ b2
            mant = (bits >> np.uint32(32 - 23)) | np.array(1.0, np.float32).view(np.uint32)
        floats = lax.bitcast_convert_type(mant, dtype) - jnp.asarray(1.0, dtype)
        out.append(jnp.maximum(jnp.asarray(low, dtype), floats * (jnp.asarray(high, dtype) - jnp.asarray(low, dtype))
                               + jnp.asarray(low, dtype)))
    return out


def normal(key: tuple, n: int, dtype) -> list:
    """``jax.random.normal(key, (n,), dtype)`` on a word pair (float32 or float64): a list of ``n`` scalars."""
    dtype = np.dtype(dtype)
    low = np.nextafter(np.array(-1.0, dtype), np.array(0.0, dtype), dtype=dtype)
    root2 = jnp.asarray(np.sqrt(2), dtype)
    return [root2 * lax.erf_inv(u) for u in _uniform(key, n, dtype, low, np.array(1.0, dtype))]
