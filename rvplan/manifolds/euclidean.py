"""Flat spaces: ℝ^d with a constant diagonal metric."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from . import _numerics as nx
from .base import LOWER, Manifold, pair_blocks


def _rows(b, u):
    """b (m, d) applied to u (d,): (m,), as products and sums (these fuse; tiny dots do not)."""
    return nx.sum_last(b * u)


def quadratic_pair_derivatives(x, bx, y, by, w):
    """``Manifold.sqdist_derivatives`` of Σ w (x − y)² on a flat space (retraction x + v)."""
    d = w * (x - y)
    wx, wy = bx * w, by * w
    cxx = 2.0 * nx.sum_last(wx[:, None, :] * bx[None])
    cxy = -2.0 * nx.sum_last(wx[:, None, :] * by[None])
    cyy = 2.0 * nx.sum_last(wy[:, None, :] * by[None])
    return pair_blocks(2.0 * _rows(bx, d), -2.0 * _rows(by, d), cxx, cxy, cyy)


class _Flat(Manifold):
    """ℝ^d with the metric ``diag(weights)``; geodesics are straight lines."""

    closed_form_windows = True

    def __init__(self, weights):
        self._weights = tuple(float(w) for w in weights)
        if any(not w > 0 for w in self._weights):
            raise ValueError(f"{type(self).__name__}: metric weights must be > 0, got {self._weights}")
        self.dim = len(self._weights)
        self.point_shape = (self.dim,)

    def _w(self, x):
        return jnp.asarray(self._weights, dtype=jnp.asarray(x).dtype)

    def exp(self, x, v):
        return x + v

    def log(self, x, y):
        return y - x

    def inner(self, x, u, v):
        return jnp.sum(self._w(u) * u * v)

    def proj(self, x, w):
        return w

    def transport(self, x, y, v):
        return v

    def curvature(self, x, u, v, w):
        return jnp.zeros_like(w)

    def egrad_to_rgrad(self, x, g):
        return g / self._w(g)

    def sqdist_derivatives(self, x, bx, y, by, sqdist=None):
        return quadratic_pair_derivatives(x, bx, y, by, self._w(x))

    def retraction_derivatives(self, x, basis):
        return basis, jnp.zeros((basis.shape[0],) + basis.shape, basis.dtype)

    def start_derivatives(self, h, x0, v0, x1, D, T, kappa=0.0):
        # ‖x₁ − x₀ − h v₀‖²_w / h³ + κ/(2h) ‖x₁ − x₀‖²_w
        w = self._w(x1)
        u = w * ((2.0 / h**3) * (x1 - x0 - h * v0) + (kappa / h) * (x1 - x0))
        grad = nx.sum_last(D * u)
        c = 2.0 / h**3 + kappa / h
        hess = c * nx.sum_last(D[:, None, :] * (w * D)[None]) + nx.sum_last(T * u)
        return grad, hess

    def window_scalars(self, h, kappa, X):
        w = self._w(X)
        b = X[..., 0, :] - X[..., 1, :]
        a = b + (X[..., 2, :] - X[..., 1, :])
        return nx.sum_last(w * a * a) / (2.0 * h**3) + (kappa / (2.0 * h)) * nx.sum_last(w * b * b), None

    def window_derivatives(self, h, kappa, X, D, T, free=None, scalars=None, lower=False):
        # The window is a quadratic form in the nodes: |a|²_w / (2h³) + κ |b|²_w / (2h) with
        # a = (x₀ − x₁) + (x₂ − x₁), b = x₀ − x₁; its ambient gradient at node i is
        # w (α_i a / h³ + κ β_i b / h), α = (1, −2, 1), β = (1, −1, 0), its Hessian
        # C ⊗ diag(w), C = α αᵀ / h³ + κ β βᵀ / h; composed with the nodes' derivatives.
        w = self._w(X)
        b = X[0] - X[1]
        a = b + (X[2] - X[1])
        alpha = jnp.asarray([1.0, -2.0, 1.0], X.dtype)
        beta = jnp.asarray([1.0, -1.0, 0.0], X.dtype)
        ambient = w * (alpha[:, None] * a / h**3 + (kappa / h) * beta[:, None] * b)  # (3, d)
        grad = nx.sum_last(D * ambient[:, None, :])
        C = alpha[:, None] * alpha[None] / h**3 + (kappa / h) * beta[:, None] * beta[None]
        # T None: the retraction's own, zero (straight lines); else a node on a curved end set
        curved = None if T is None else nx.sum_last(T * ambient[:, None, None, :])  # (i, m, m)
        if lower:  # the blocks of ``LOWER`` only: (6, m, m)
            blocks = []
            for i, j in LOWER:
                block = C[i, j] * nx.sum_last(D[i][:, None, :] * (w * D[j])[None])
                blocks.append(block + curved[i] if curved is not None and i == j else block)
            return grad, jnp.stack(blocks)
        DwD = nx.sum_last(D[:, :, None, None, :] * (w * D)[None, None])  # (i, m, j, m)
        H = C[:, None, :, None] * DwD
        if curved is not None:
            H = H + jnp.eye(3, dtype=X.dtype)[:, None, :, None] * curved[:, :, None, :]
        return grad, H

    def tangent_basis(self, x):
        dtype = jnp.asarray(x).dtype
        return jnp.diag(1.0 / jnp.sqrt(self._w(x))).astype(dtype)

    def random_point(self, key):
        return jax.random.normal(key, self.point_shape)

    def belongs(self, x, atol=1e-8):
        x = jnp.asarray(x)
        return (x.shape == self.point_shape) & jnp.all(jnp.isfinite(x))


class Euclidean(_Flat):
    """Euclidean space ℝ^d with the standard metric."""

    def __init__(self, d: int):
        if int(d) != d or d < 1:
            raise ValueError(f"Euclidean: dimension d must be a positive integer, got {d!r}")
        super().__init__((1.0,) * int(d))
        self.position_size = self.dim

    def _params(self):
        return (self.dim,)


class SE2(_Flat):
    """Planar rigid body (x, y, θ) with kinetic-energy metric diag(m, m, J).

    As in the paper, the configuration space is treated as flat ℝ² × ℝ with θ *unwrapped*:
    ``log`` is the plain difference, so a body that turns by 3π has turned by 3π. Obstacles
    and collisions act on the position (x, y) only.
    """

    def __init__(self, mass: float = 1.0, inertia: float = 1.0):
        if not (mass > 0 and inertia > 0):
            raise ValueError(f"SE2: mass and inertia must be > 0, got mass={mass}, inertia={inertia}")
        super().__init__((mass, mass, inertia))
        self.position_size = 2
        self.mass = float(mass)
        self.inertia = float(inertia)

    def _params(self):
        return (self.mass, self.inertia)

    def __repr__(self):
        return f"SE2(mass={self.mass!r}, inertia={self.inertia!r})"
