"""Product manifolds M₁ × M₂ × … with the sum metric; points and tangents are tuples."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from .base import Manifold


class Product(Manifold):
    """Riemannian product of manifolds; every operation acts factor by factor."""

    def __init__(self, factors):
        factors = tuple(factors)
        if not factors or not all(isinstance(f, Manifold) for f in factors):
            raise ValueError("Product: factors must be a non-empty list of manifolds")
        self.factors = factors
        self.dim = sum(f.dim for f in factors)
        self.point_shape = tuple(f.point_shape for f in factors)

    def _params(self):
        return self.factors

    def __repr__(self):
        return f"Product([{', '.join(repr(f) for f in self.factors)}])"

    def _each(self, method, *args):
        return tuple(getattr(f, method)(*a) for f, *a in zip(self.factors, *args))

    def exp(self, x, v):
        return self._each("exp", x, v)

    def log(self, x, y):
        return self._each("log", x, y)

    def inner(self, x, u, v):
        return sum(self._each("inner", x, u, v))

    def sqdist(self, x, y):
        return sum(self._each("sqdist", x, y))

    def proj(self, x, w):
        return self._each("proj", x, w)

    def transport(self, x, y, v):
        return self._each("transport", x, y, v)

    def curvature(self, x, u, v, w):
        return self._each("curvature", x, u, v, w)

    def egrad_to_rgrad(self, x, g):
        return self._each("egrad_to_rgrad", x, g)

    def tangent_basis(self, x):
        # Block-diagonal: factor i's basis vectors are zero in every other factor.
        out, offset = [], 0
        for f, xi in zip(self.factors, x):
            b = f.tangent_basis(xi)
            full = jnp.zeros((self.dim,) + f.point_shape, dtype=b.dtype)
            out.append(full.at[offset : offset + f.dim].set(b))
            offset += f.dim
        return tuple(out)

    def random_point(self, key):
        keys = jax.random.split(key, len(self.factors))
        return tuple(f.random_point(k) for f, k in zip(self.factors, keys))

    def random_tangent(self, key, x):
        keys = jax.random.split(key, len(self.factors))
        return tuple(f.random_tangent(k, xi) for f, k, xi in zip(self.factors, keys, x))

    def is_tangent(self, x, v, atol=1e-8):
        return jnp.all(jnp.stack(self._each("is_tangent", x, v, (atol,) * len(x))))

    def belongs(self, x, atol=1e-8):
        if not isinstance(x, (tuple, list)) or len(x) != len(self.factors):
            return jnp.asarray(False)
        return jnp.all(jnp.stack([f.belongs(xi, atol) for f, xi in zip(self.factors, x)]))
