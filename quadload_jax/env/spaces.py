"""A box of real vectors, the one space the environments use (gymnax's ``spaces.Box`` conventions, no gymnax)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np


class Box:
    """The box ``low <= x <= high`` of arrays of ``shape`` and ``dtype`` (bounds may be infinite).

    Attributes:
      low, high: NumPy arrays of ``shape`` (broadcast from scalars).
      shape: tuple.  dtype: NumPy dtype (float32 for the environments).
    """

    def __init__(self, low, high, shape, dtype=np.float32):
        self.shape = tuple(int(n) for n in shape)
        self.dtype = np.dtype(dtype)
        self.low = np.broadcast_to(np.asarray(low, self.dtype), self.shape).copy()
        self.high = np.broadcast_to(np.asarray(high, self.dtype), self.shape).copy()
        if np.any(self.low > self.high):
            raise ValueError("Box: low must not exceed high")

    def sample(self, key) -> jnp.ndarray:
        """A draw keyed by ``key`` (pure, jittable): uniform where both bounds are finite, a standard normal where
        neither is, the bound plus an exponential draw where one is."""
        k_u, k_n, k_e = jax.random.split(key, 3)
        low, high = jnp.asarray(self.low), jnp.asarray(self.high)
        lo_ok, hi_ok = np.isfinite(self.low), np.isfinite(self.high)
        both = jnp.asarray(lo_ok & hi_ok)
        u = jax.random.uniform(k_u, self.shape, self.dtype)
        uniform = jnp.where(both, low, 0.0) + u * jnp.where(both, high - low, 0.0)
        normal = jax.random.normal(k_n, self.shape, self.dtype)
        expo = jax.random.exponential(k_e, self.shape, self.dtype)
        one_sided = jnp.where(jnp.asarray(lo_ok), jnp.where(jnp.asarray(lo_ok), low, 0.0) + expo,
                              jnp.where(jnp.asarray(hi_ok), high, 0.0) - expo)
        out = jnp.where(both, uniform, jnp.where(jnp.asarray(lo_ok | hi_ok), one_sided, normal))
        return out.astype(self.dtype)

    def contains(self, x) -> jnp.ndarray:
        """Whether ``x`` has the box's shape and lies within its bounds (bool array ())."""
        x = jnp.asarray(x)
        if x.shape != self.shape:
            return jnp.asarray(False)
        return jnp.all((x >= self.low) & (x <= self.high))

    def __repr__(self) -> str:
        return f"Box(shape={self.shape}, dtype={self.dtype.name})"
