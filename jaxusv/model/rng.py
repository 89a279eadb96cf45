"""Counter-based standard normals for the wave noise (docs/MODEL.md §6: each trajectory its own key).

``normals(key, index, n)`` is a pure function of the trajectory's key and the hold
interval ``index``: Threefry-2x32 with 20 rounds (Salmon et al., "Parallel random
numbers: as easy as 1, 2, 3", SC 2011 -- the hash behind ``jax.random``) of the
counter (index, j) under the key's two 32-bit words gives the bits, Box-Muller turns
pairs of uniforms into pairs of independent standard normals.

Everything is element-wise integer and float arithmetic, so it compiles into the
rollout's step loop: no table of draws, no nested loop (``jax.random.normal`` on CPU
runs Threefry as a rolled 5-iteration loop and the inverse error function, and
drawing the waves that way costs more than the whole closed loop, see
benchmarks/README.md).  Resolution: float64 uniforms carry 53 random bits (two
hashes a uniform), so |z| reaches 8.5; float32 ones carry 24 (one hash a pair).
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from .elementary import sincos

_ROTATIONS = ((13, 15, 26, 6), (17, 29, 16, 24))
_PARITY = np.uint32(0x1BD11BDA)


def _rotl(x, r: int):
    return (x << np.uint32(r)) | (x >> np.uint32(32 - r))


def threefry2x32(k0, k1, x0, x1):
    """Threefry-2x32-20 of the counter (x0, x1) under the key (k0, k1); all uint32."""
    ks = (k0, k1, k0 ^ k1 ^ _PARITY)
    x0, x1 = x0 + ks[0], x1 + ks[1]
    for i in range(5):  # 5 x 4 rounds, a key injection after each 4
        for r in _ROTATIONS[i % 2]:
            x0 = x0 + x1
            x1 = _rotl(x1, r) ^ x0
        x0 = x0 + ks[(i + 1) % 3]
        x1 = x1 + ks[(i + 2) % 3] + np.uint32(i + 1)
    return x0, x1


def key_words(key):
    """The two uint32 words of a trajectory key (a typed ``jax.random`` key, raw (2,) data,
    or the pair itself)."""
    if isinstance(key, tuple):
        return key
    data = jax.random.key_data(key) if jnp.issubdtype(jnp.asarray(key).dtype, jax.dtypes.prng_key) else key
    data = jnp.asarray(data, jnp.uint32)
    return data[..., 0], data[..., 1]


def _uniform53(a, b, dtype):
    """[0, 1) from 27 bits of a and 26 of b (MT19937's genrand_res53)."""
    hi = (a >> np.uint32(5)).astype(dtype)
    lo = (b >> np.uint32(6)).astype(dtype)
    return (hi * 67108864.0 + lo) * (1.0 / 9007199254740992.0)


def _box_muller(u1, u2):
    """Two independent N(0, 1) from u1 in (0, 1], u2 in [0, 1)."""
    radius = jnp.sqrt(-2.0 * jnp.log(u1))
    angle = (2.0 * np.pi) * u2
    s, c = sincos(angle)
    return radius * c, radius * s


def normals(key, index, n: int, dtype=jnp.float64) -> tuple:
    """``n`` (even) independent standard normals of counter ``index`` under ``key``, a tuple."""
    if n % 2:
        raise ValueError(f"n must be even, got {n}")
    k0, k1 = key_words(key)
    i = jnp.asarray(index).astype(jnp.uint32)
    # Every hash of the draw at once, counters (i, 0..m-1) as one (m,) array: one copy of the
    # rounds in the program, not one per hash (the same bits).
    wide = jnp.dtype(dtype) == jnp.float64
    m = n if wide else n // 2
    hx, hy = threefry2x32(k0, k1, jnp.full((m,), i, jnp.uint32), jnp.arange(m, dtype=jnp.uint32))
    out = []
    for j in range(n // 2):
        if wide:
            a, b, c, d = hx[2 * j], hy[2 * j], hx[2 * j + 1], hy[2 * j + 1]
            u1, u2 = 1.0 - _uniform53(a, b, dtype), _uniform53(c, d, dtype)
        else:
            a, b = hx[j], hy[j]
            scale = np.float32(2.0 ** -24)
            u1 = 1.0 - (a >> np.uint32(8)).astype(dtype) * scale
            u2 = (b >> np.uint32(8)).astype(dtype) * scale
        out.extend(_box_muller(u1, u2))
    return tuple(out)
