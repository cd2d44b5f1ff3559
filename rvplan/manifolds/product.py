"""Product manifolds M₁ × M₂ × … with the metric Σ wᵢ⟨·,·⟩ᵢ; points and tangents are tuples.

``Product`` is the space as users see it (tuples of the factors' points). The planner
computes with arrays of one shape, so it works on ``FlatProduct``, the same manifold with
every point and tangent vector packed into one flat vector (the factors' ambient entries
one after the other); ``Product.pack`` and ``Product.unpack`` convert, with any leading
batch axes. Constant weights scale each factor's metric: geodesics, the Levi-Civita
connection, parallel transport and the (1, 3) curvature tensor are the factors' own; the
inner product, distances, the gradient and the orthonormal bases carry the weights.

``SE3(mass, inertia)`` is ℝ³ × SO(3) with mass·‖v‖² + inertia·⟨W, W⟩_SO(3): a rigid body
with isotropic inertia, the three-dimensional analogue of the paper's SE(2).
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp

from .base import Manifold
from .euclidean import Euclidean
from .so3 import SO3


class Product(Manifold):
    """Riemannian product of manifolds; every operation acts factor by factor.

    Args:
      factors: the manifolds M₁, M₂, ….
      weights: positive constants wᵢ of the metric Σ wᵢ⟨·,·⟩ᵢ (default all 1).
    """

    def __init__(self, factors, weights=None):
        factors = tuple(factors)
        if not factors or not all(isinstance(f, Manifold) for f in factors):
            raise ValueError("Product: factors must be a non-empty list of manifolds")
        if any(isinstance(f, Product) for f in factors):
            raise ValueError("Product: factors must not be products themselves (list their factors)")
        weights = (1.0,) * len(factors) if weights is None else tuple(float(w) for w in weights)
        if len(weights) != len(factors) or not all(math.isfinite(w) and w > 0 for w in weights):
            raise ValueError(f"Product: need one finite weight > 0 per factor, got {weights}")
        self.factors = factors
        self.weights = weights
        self.dim = sum(f.dim for f in factors)
        self.point_shape = tuple(f.point_shape for f in factors)

    def _params(self):
        return (self.factors, self.weights)

    def __repr__(self):
        w = "" if all(w == 1.0 for w in self.weights) else f", weights={self.weights}"
        return f"Product([{', '.join(repr(f) for f in self.factors)}]{w})"

    def _each(self, method, *args):
        return tuple(getattr(f, method)(*a) for f, *a in zip(self.factors, *args))

    def exp(self, x, v):
        return self._each("exp", x, v)

    def retraction(self, x, v):
        return self._each("retraction", x, v)

    def log(self, x, y):
        return self._each("log", x, y)

    def inner(self, x, u, v):
        return sum(w * i for w, i in zip(self.weights, self._each("inner", x, u, v)))

    def sqdist(self, x, y):
        return sum(w * d for w, d in zip(self.weights, self._each("sqdist", x, y)))

    def proj(self, x, w):
        return self._each("proj", x, w)

    def transport(self, x, y, v):
        return self._each("transport", x, y, v)

    def curvature(self, x, u, v, w):
        return self._each("curvature", x, u, v, w)

    def egrad_to_rgrad(self, x, g):
        return tuple(r / w for w, r in zip(self.weights, self._each("egrad_to_rgrad", x, g)))

    def tangent_basis(self, x):
        # Block-diagonal: factor i's basis vectors (scaled to unit length in the weighted
        # metric) are zero in every other factor.
        out, offset = [], 0
        for f, w, xi in zip(self.factors, self.weights, x):
            b = f.tangent_basis(xi) / math.sqrt(w)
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

    # -- the flat view the planner computes with ------------------------------------------
    @property
    def sizes(self) -> tuple:
        """Entries of each factor's points in the flat vector."""
        return tuple(math.prod(s) for s in self.point_shape)

    def pack(self, x):
        """A tuple of factor arrays (each (*batch, *factor_shape)) as one array (*batch, D)."""
        if not isinstance(x, (tuple, list)) or len(x) != len(self.factors):
            raise ValueError(f"{self!r}: expected a tuple of {len(self.factors)} arrays, one per factor")
        x = [jnp.asarray(xi) for xi in x]
        batch = x[0].shape[: x[0].ndim - len(self.point_shape[0])]
        for xi, s in zip(x, self.point_shape):
            if xi.shape != batch + tuple(s):
                raise ValueError(f"{self!r}: expected factor shapes {self.point_shape} after {batch}, got "
                                 f"{tuple(a.shape for a in x)}")  # fmt: skip
        return jnp.concatenate([xi.reshape(batch + (-1,)) for xi in x], axis=-1)

    def unpack(self, flat):
        """The inverse of ``pack``: (*batch, D) → a tuple of (*batch, *factor_shape)."""
        flat = jnp.asarray(flat)
        out, offset = [], 0
        for size, shape in zip(self.sizes, self.point_shape):
            out.append(flat[..., offset : offset + size].reshape(flat.shape[:-1] + tuple(shape)))
            offset += size
        return tuple(out)

    def flat(self) -> FlatProduct:
        return FlatProduct(self)


class SE3(Product):
    """ℝ³ × SO(3) with the metric mass·‖v‖² + inertia·⟨W, W⟩_SO(3) (a rigid body with
    isotropic inertia); points (p (3,), R (3, 3)), tangents (v (3,), R Ω̂)."""

    def __init__(self, mass: float = 1.0, inertia: float = 1.0):
        super().__init__([Euclidean(3), SO3()], weights=(mass, inertia))
        self.mass, self.inertia = self.weights

    def _params(self):
        return (self.mass, self.inertia)

    def __repr__(self):
        return f"SE3(mass={self.mass}, inertia={self.inertia})"


class FlatProduct(Manifold):
    """A ``Product`` with points and tangent vectors packed into flat vectors (D,): the
    manifold the planner computes with (``Product.pack``/``unpack`` convert)."""

    def __init__(self, product: Product):
        self.product = product
        self.dim = product.dim
        self.point_shape = (sum(product.sizes),)
        first = product.factors[0]
        #: the leading entries that are a position (a Euclidean first factor, moved on
        #: straight lines by the product's geodesics): obstacles and collisions act on them
        self.position_size = first.dim if isinstance(first, Euclidean) else None

    def _params(self):
        return (self.product,)

    def __repr__(self):
        return repr(self.product)

    def _call(self, method, *args, points=True):
        out = getattr(self.product, method)(*(self.product.unpack(a) for a in args))
        return self.product.pack(out) if points else out

    def exp(self, x, v):
        return self._call("exp", x, v)

    def retraction(self, x, v):
        return self._call("retraction", x, v)

    def log(self, x, y):
        return self._call("log", x, y)

    def inner(self, x, u, v):
        return self._call("inner", x, u, v, points=False)

    def sqdist(self, x, y):
        return self._call("sqdist", x, y, points=False)

    def proj(self, x, w):
        return self._call("proj", x, w)

    def transport(self, x, y, v):
        return self._call("transport", x, y, v)

    def curvature(self, x, u, v, w):
        return self._call("curvature", x, u, v, w)

    def egrad_to_rgrad(self, x, g):
        return self._call("egrad_to_rgrad", x, g)

    def tangent_basis(self, x):
        return self.product.pack(self.product.tangent_basis(self.product.unpack(x)))

    def random_point(self, key):
        return self.product.pack(self.product.random_point(key))

    def random_tangent(self, key, x):
        return self.product.pack(self.product.random_tangent(key, self.product.unpack(x)))

    def is_tangent(self, x, v, atol=1e-8):
        return self.product.is_tangent(self.product.unpack(x), self.product.unpack(v), atol)

    def belongs(self, x, atol=1e-8):
        x = jnp.asarray(x)
        if x.shape != self.point_shape:
            return jnp.asarray(False)
        return self.product.belongs(self.product.unpack(x), atol)

    def factor_part(self, x, i):
        """Factor i's point (or tangent) of a flat x (*batch, D)."""
        return self.product.unpack(x)[i]
