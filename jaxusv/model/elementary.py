"""sin/cos and atan2 that vectorise on CPU, for the step loop.

The polynomial versions are chosen when the function is traced, by JAX's default
backend: on CPU float64 uses them, elsewhere and in float32 the library functions are
used.  (``lax.platform_dependent`` would defer the choice to lowering, but it puts a
``cond`` with both branches at every call into the traced program -- thousands in a
rollout -- which makes tracing, reverse mode above all, and compiling markedly slower.)
A program traced under one default backend and run on another gets the other variant:
as accurate, only slower or faster there.

XLA's CPU backend evaluates float64 ``sin``, ``cos`` and ``atan2`` one element at a
time, each at tens of times the cost of a multiply-add, so in the rollout's step they
cost more than the rest of the arithmetic together (benchmarks/README.md).
Written with polynomials and selects, they compile into the step's fused loops:

* :func:`sincos`: Cody-Waite reduction by pi/2 (three-part constant, exact for
  |x| < 2^19 pi/2 ~ 8e5 rad) and fdlibm's minimax kernels on [-pi/4, pi/4]; within
  2 ulp of ``numpy`` (``tests/test_elementary.py``).  Beyond |x| ~ 8e5 accuracy
  degrades; angles in this model stay far below.
* :func:`atan2`: fdlibm's ``atan`` of the ratio with |ratio| <= 1, plus the quadrant
  (``jnp.arctan`` is no faster than ``atan2`` here).

Both carry their exact derivatives (``jax.custom_jvp``), so ``jax.jvp``/``grad`` see
cos / -sin and (x dy - y dx) / (x^2 + y^2), not the polynomials' derivatives.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

# pi/2 in three parts (fdlibm's pio2_1, pio2_2, pio2_3): the first has 33 bits, so
# k * _PIO2_1 is exact for |k| < 2^20.
_PIO2_1 = 1.57079632673412561417e+00
_PIO2_2 = 6.07710050630396597660e-11
_PIO2_3 = 2.02226624879595063154e-21
_TWO_OVER_PI = 6.36619772367581382433e-01
# fdlibm __kernel_sin / __kernel_cos minimax coefficients on [-pi/4, pi/4].
_S = (-1.66666666666666324348e-01, 8.33333333332248946124e-03, -1.98412698298579493134e-04,
      2.75573137070700676789e-06, -2.50507602534068634195e-08, 1.58969099521155010221e-10)
_C = (4.16666666666666019037e-02, -1.38888888888741095749e-03, 2.48015872894767294178e-05,
      -2.75573143513906633035e-07, 2.08757232129817482790e-09, -1.13596475577881948265e-11)


def _cpu() -> bool:
    """Whether programs traced now run on CPU (JAX's default backend)."""
    return jax.default_backend() == "cpu"


def _horner(z, coefs):
    acc = coefs[-1]
    for c in coefs[-2::-1]:
        acc = c + z * acc
    return acc


def _sincos(x):
    x = jnp.asarray(x)  # older JAX hands custom_jvp rules raw Python floats
    if jnp.dtype(x.dtype) != jnp.float64:  # float32 transcendentals vectorise already
        return jnp.sin(x), jnp.cos(x)
    # the polynomials pay on CPU only; other backends have vectorised float64 sin/cos
    return _sincos_poly(x) if _cpu() else (jnp.sin(x), jnp.cos(x))


def _sincos_poly(x):
    k = jnp.round(x * _TWO_OVER_PI)
    r = ((x - k * _PIO2_1) - k * _PIO2_2) - k * _PIO2_3  # x - k pi/2, in [-pi/4, pi/4]
    z = r * r
    s = r + r * z * _horner(z, _S)
    c = 1.0 - 0.5 * z + z * z * _horner(z, _C)
    q = k.astype(jnp.int32)  # quadrant: x = q pi/2 + r (two's complement: negative q works)
    odd = (q & 1) == 1
    sin = jnp.where(odd, c, s)  # sin(r + pi/2) = cos r, cos(r + pi/2) = -sin r
    cos = jnp.where(odd, s, c)
    return jnp.where((q & 2) == 2, -sin, sin), jnp.where(((q + 1) & 2) == 2, -cos, cos)


@jax.custom_jvp
def sincos(x):
    """(sin x, cos x)."""
    return _sincos(x)


@sincos.defjvp
def _sincos_jvp(primals, tangents):
    (x,), (dx,) = primals, tangents
    s, c = sincos(x)
    return (s, c), (c * dx, -s * dx)


# fdlibm s_atan.c: atan(hi) + atan(lo) at the reduction points 0.5 and 1, and the
# odd minimax polynomial on |t| <= 7/16.
_ATAN_HI = (4.63647609000806093515e-01, 7.85398163397448278999e-01)
_ATAN_LO = (2.26987774529616870924e-17, 3.06161699786838301793e-17)
_AT_EVEN = (3.33333333333329318027e-01, 1.42857142725034663711e-01, 9.09088713343650656196e-02,
            6.66107313738753120669e-02, 4.97687799461593236017e-02, 1.62858201153657823623e-02)
_AT_ODD = (-1.99999999998764832476e-01, -1.11111104054623557880e-01, -7.69187620504482999495e-02,
           -5.83357013379057348645e-02, -3.65315727442169155270e-02)


def _atan_unit(t):
    """atan(t) for |t| <= 1: reduced to |t'| <= 7/16 around 0, 0.5 or 1 (fdlibm)."""
    a = jnp.abs(t)
    mid, high = a >= 0.4375, a >= 0.6875
    num = jnp.where(high, a - 1.0, jnp.where(mid, 2.0 * a - 1.0, a))
    den = jnp.where(high, a + 1.0, jnp.where(mid, 2.0 + a, 1.0))
    r = num / den
    z = r * r
    w = z * z
    poly = r * (z * _horner(w, _AT_EVEN) + w * _horner(w, _AT_ODD))
    hi = jnp.where(high, _ATAN_HI[1], _ATAN_HI[0])
    lo = jnp.where(high, _ATAN_LO[1], _ATAN_LO[0])
    res = jnp.where(mid, hi - ((poly - lo) - r), a - poly)
    return jnp.where(t < 0, -res, res)


def _atan2(y, x):
    if jnp.dtype(jnp.result_type(y, x)) != jnp.float64:
        return jnp.arctan2(y, x)
    return _atan2_poly(y, x) if _cpu() else jnp.arctan2(y, x)


def _atan2_poly(y, x):
    swap = jnp.abs(y) > jnp.abs(x)
    num = jnp.where(swap, x, y)
    den = jnp.where(swap, y, x)
    a = _atan_unit(num / jnp.where(den == 0, 1.0, den))  # |ratio| <= 1; 0/0 -> 0
    half_pi = np.pi / 2
    a = jnp.where(swap, jnp.where(y > 0, half_pi, -half_pi) - a, a)
    # not swapped and x < 0: the ratio's angle is off by pi
    return jnp.where(~swap & (x < 0), a + jnp.where(y >= 0, np.pi, -np.pi), a)


@jax.custom_jvp
def atan2(y, x):
    """The angle of (x, y) in [-pi, pi], as ``jnp.arctan2`` (atan2(0, 0) = 0)."""
    return _atan2(y, x)


@atan2.defjvp
def _atan2_jvp(primals, tangents):
    (y, x), (dy, dx) = primals, tangents
    return atan2(y, x), (x * dy - y * dx) / (x * x + y * y)


def wrap_angle(a):
    """Wrap to (-pi, pi]: a + 2 pi floor((pi - a) / 2 pi) (several times cheaper than ``jnp.mod``)."""
    two_pi = 2.0 * np.pi
    return a + two_pi * jnp.floor((np.pi - a) * (1.0 / two_pi))
