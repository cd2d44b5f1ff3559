"""Hyperbolic space Hⁿ on the hyperboloid model (sectional curvature −1)."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from . import _numerics as nx
from .base import Manifold


def minkowski(u, v):
    """⟨u, v⟩_L = −u₀v₀ + Σ uᵢvᵢ."""
    return nx.sum_last(u * v) - 2.0 * u[..., 0] * v[..., 0]


class Hyperbolic(Manifold):
    """Hⁿ = {x ∈ ℝⁿ⁺¹ : ⟨x, x⟩_L = −1, x₀ > 0} with the induced Minkowski metric."""

    def __init__(self, n: int = 2):
        if int(n) != n or n < 1:
            raise ValueError(f"Hyperbolic: dimension n must be a positive integer, got {n!r}")
        self.n = int(n)
        self.dim = self.n
        self.point_shape = (self.n + 1,)

    def _params(self):
        return (self.n,)

    def _renormalise(self, y):
        # Put y back on the sheet: keep the spatial part, recompute y₀ = sqrt(1 + |ȳ|²).
        return y.at[0].set(jnp.sqrt(1.0 + jnp.dot(y[1:], y[1:])))

    def exp(self, x, v):
        t2 = jnp.maximum(minkowski(v, v), 0.0)
        y = nx.cosh_sqrt(t2) * x + nx.sinh_over_t(t2) * v
        return self._renormalise(y)

    def log(self, x, y):
        dxy = y - x
        w = dxy + minkowski(x, dxy) * x  # P_x(y), written with y − x
        s2 = jnp.maximum(minkowski(w, w), 0.0)  # sinh² d
        d_over_s = nx.guarded(s2, lambda a: jnp.arcsinh(jnp.sqrt(a)) / jnp.sqrt(a), nx.ASINH_OVER_S)
        return d_over_s * w

    def inner(self, x, u, v):
        return minkowski(u, v)

    def dist(self, x, y):
        dxy = y - x
        w = dxy + minkowski(x, dxy) * x
        return jnp.arcsinh(nx.safe_norm(jnp.maximum(minkowski(w, w), 0.0)))

    def proj(self, x, w):
        return w + minkowski(x, w) * x

    def transport(self, x, y, v):
        # Along x(t) = cosh t x + sinh t u: mirror image of the sphere's formula.
        big_l = self.log(x, y)
        t2 = jnp.maximum(minkowski(big_l, big_l), 0.0)
        lv = minkowski(big_l, v)
        return v + nx.cosh_minus_one_over_t2(t2) * lv * big_l + nx.sinh_over_t(t2) * lv * x

    def curvature(self, x, u, v, w):
        return -(minkowski(v, w) * u - minkowski(u, w) * v)

    def egrad_to_rgrad(self, x, g):
        return self.proj(x, g.at[0].multiply(-1.0))

    def tangent_basis(self, x):
        # The Lorentz boost taking the origin e₀ to x maps e₁..eₙ to an orthonormal basis.
        xbar = x[1:]
        spatial = jnp.eye(self.n, dtype=x.dtype) + jnp.outer(xbar, xbar) / (1.0 + x[0])
        return jnp.concatenate([xbar[:, None], spatial], axis=1)

    def random_point(self, key):
        xbar = jax.random.normal(key, (self.n,))
        return jnp.concatenate([jnp.sqrt(1.0 + jnp.dot(xbar, xbar))[None], xbar])

    def belongs(self, x, atol=1e-8):
        x = jnp.asarray(x)
        if x.shape != self.point_shape:
            return jnp.asarray(False)
        return jnp.all(jnp.isfinite(x)) & (x[0] > 0) & (jnp.abs(minkowski(x, x) + 1.0) <= atol)
