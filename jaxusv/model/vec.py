"""Small vectors as tuples of scalars: the layout of every vector inside the rollout.

A vector here is a tuple of scalar arrays -- ``eta = (x, y, psi)``, ``nu = (u, v, r)``,
``theta_hat`` of 8 -- and the physics is written component by component on them, as
the paper's equations are.  Functions that take vectors only index them, so they
accept (n,) arrays as well; they return tuples.

Why not (3,) arrays: under ``jax.vmap`` a (3,) vector becomes a (batch, 3) array with
the 3 innermost, and every ``nu[1]``, ``jnp.stack`` and ``J @ v`` a strided slice, a
concatenate or a tiny batched dot -- about 230 kernels a step that XLA's CPU backend
could not fuse.  With tuples each component becomes one contiguous (batch,) array
and the whole RK4 step compiles to element-wise loop fusions (benchmarks/README.md).
"""
from __future__ import annotations

import jax
import jax.numpy as jnp


def of(x, n: int | None = None) -> tuple:
    """The components of an (n,) array or of a sequence, as a tuple."""
    if isinstance(x, tuple):
        return x
    n = len(x) if n is None else n
    return tuple(x[i] for i in range(n))


def stack(v) -> jnp.ndarray:
    """A tuple of scalars (or of (batch,) arrays) as one array, components last."""
    return jnp.stack(v, axis=-1)


def add(a, b) -> tuple:
    return tuple(ai + bi for ai, bi in zip(a, b))


def sub(a, b) -> tuple:
    return tuple(ai - bi for ai, bi in zip(a, b))




@jax.tree_util.register_pytree_node_class
class Vec:
    """A small vector of scalar components with element-wise ``+``, ``-``, ``*`` and unary ``-``,
    so laws read as the paper writes them (``-Jz - beta * r_e + Phi_theta + g``).

    The other operand may be a Vec, a tuple, an (n,) array (a diagonal gain, indexed per
    component) or a scalar.  Each operator emits exactly the per-component scalar ops a
    hand-written tuple expression would, so the compiled step is unchanged.  Not a tuple
    subclass on purpose: ``+`` on tuples concatenates.
    """

    __slots__ = ("c",)

    def __init__(self, components):
        self.c = tuple(components)

    def tree_flatten(self):
        return self.c, None

    @classmethod
    def tree_unflatten(cls, aux, children):
        return cls(children)

    def __len__(self):
        return len(self.c)

    def __iter__(self):
        return iter(self.c)

    def __getitem__(self, i):
        return self.c[i]

    def _other(self, x) -> tuple:
        if isinstance(x, Vec):
            return x.c
        if isinstance(x, (tuple, list)) or getattr(x, "ndim", 0) == 1:
            return tuple(x[i] for i in range(len(self.c)))
        return (x,) * len(self.c)

    def __add__(self, x):
        return Vec(a + b for a, b in zip(self.c, self._other(x)))

    def __radd__(self, x):
        return Vec(b + a for a, b in zip(self.c, self._other(x)))

    def __sub__(self, x):
        return Vec(a - b for a, b in zip(self.c, self._other(x)))

    def __rsub__(self, x):
        return Vec(b - a for a, b in zip(self.c, self._other(x)))

    def __mul__(self, x):
        return Vec(a * b for a, b in zip(self.c, self._other(x)))

    def __rmul__(self, x):
        return Vec(b * a for a, b in zip(self.c, self._other(x)))

    def __neg__(self):
        return Vec(-a for a in self.c)

    def __repr__(self):
        return f"Vec{self.c!r}"
