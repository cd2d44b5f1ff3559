"""The manifold protocol every space of rvplan implements.

Conventions (DESIGN.md §1):

* every method acts on *one* point; batch with ``jax.vmap``;
* tangent vectors are stored in the manifold's ambient representation (``point_shape``);
* ``curvature(x, u, v, w)`` is ``R(u, v) w`` with
  ``R(X, Y) Z = ∇_X ∇_Y Z − ∇_Y ∇_X Z − ∇_[X,Y] Z``, so that the sectional curvature is
  ``⟨R(u, v) v, u⟩ / (|u|²|v|² − ⟨u, v⟩²)`` (``+1`` on the unit sphere);
* no method returns NaN, or a NaN gradient, for valid input: coincident points, tiny
  separations and cut-locus inputs (antipodes, rotations by π) included.

Manifolds are immutable and hashable. They are registered as pytrees *without leaves*, so
they pass through ``jit`` as static structure: a new manifold parameter (SE(2)'s mass, say)
compiles a new program, new point values never do.
"""

from __future__ import annotations

import abc

import jax
import jax.numpy as jnp

from ._numerics import safe_norm


def pair_blocks(gx, gy, cxx, cxy, cyy):
    """A pair term's gradient (2, m) and Hessian (2, m, 2, m) from its parts: the gradients
    at x and y (m,) and the Hessian blocks xx, xy, yy (m, m)."""
    top = jnp.stack([cxx, cxy], axis=1)
    bottom = jnp.stack([cxy.T, cyy], axis=1)
    return jnp.stack([gx, gy]), jnp.stack([top, bottom])


#: The three inner products of a window's nodes x₀, x₁, x₂ that J_h's window on the sphere
#: depends on, as pairs of nodes: ⟨x₁, x₀⟩, ⟨x₁, x₂⟩, ⟨x₀, x₂⟩.
GRAM_PAIRS = ((1, 0), (1, 2), (0, 2))
#: the Hessian's blocks (i, j), j <= i, of a window in the order ``window_derivatives(lower=True)`` stacks them
LOWER = ((0, 0), (1, 1), (2, 2), (1, 0), (2, 1), (2, 0))


def gram_window_derivatives(F1, F2, X, D, TX, dot, lower=False):
    """Gradient (3, m) and Hessian (3, m, 3, m) at z = 0 of F(p₀, p₁, p₂), p_k = ⟨x_a(z_a),
    x_b(z_b)⟩ for the pairs (a, b) of ``GRAM_PAIRS``, by the chain rule.

    F1 (3,), F2 (3, 3): F's derivatives; X (3, *ps) the nodes, D (3, m, *ps) their first
    derivatives in their coordinates (ambient), ``TX(a, b)`` the (m, m) product ⟨T_a, x_b⟩ of
    node a's second derivatives with node b; ``dot`` the ambient inner product over the
    trailing point axes. The nodes stay on a sphere of the inner product (⟨x, x⟩ constant),
    so ⟨D_a, x_a⟩ = 0 and ∇_{z_a} p_k is taken as ⟨D_a, x_b − x_a⟩ (no cancellation for close
    nodes). The blocks below the diagonal are composed and those above are their transposes;
    ``lower``: the Hessian as the (6, m, m) stack of the blocks of ``LOWER`` only, which is all
    the banded Hessian reads (issue 19's stop 49: the three blocks above were written into the
    windows' stack, XLA:CPU's largest fusion of the Hessian, and never read; warm solves 0.95-0.98
    of the time at N = 64-1,024).

    Tried and not kept: the contraction written for the two nodes of each pair only (here a
    third of the terms of ``G`` are zeros, multiplied through): the windows alone 0.069 ->
    0.049 ms and gradient + Hessian 0.144 -> 0.139 ms inside a kernel (the paper's example at
    N = 128), but the whole Newton solve inside one kernel 1.07-1.09× (paper) and 1.10×
    (passing) the time, and warm solves 1.05-1.10× (three processes): in the solver's program
    XLA fused it otherwise (277 kernels against 274). Nor every entry a scalar of its own (the
    contraction as elementwise products and sums over Python lists, the zeros left out, the
    Hessian stacked at the end; issue 19's stop 47): one agent's 127 windows alone 43 -> 39 µs
    inside a kernel in a slow hour, but warm solves of the paper's example and the passing one
    at N = 128 1.18× and 1.16× as long (whole setting, one core, alternating in one process).
    """
    m = D.shape[1]
    zero = jnp.zeros((m,), F1.dtype)
    G = []  # G[k][i] = ∇_{z_i} p_k
    for a, b in GRAM_PAIRS:
        row = [zero, zero, zero]
        row[a] = dot(D[a], X[b] - X[a])
        row[b] = dot(D[b], X[a] - X[b])
        G.append(jnp.stack(row))
    G = jnp.stack(G)  # (3 pairs, 3 nodes, m)
    grad = jnp.sum(F1[:, None, None] * G, axis=0)
    # Σ_kl F_kl ∇p_k ∇p_lᵀ (products and sums: tiny dots under vmap are separate kernels)
    FG = jnp.sum(F2[:, :, None, None] * G[None], axis=1)  # (k, i, m): Σ_l F_kl ∇_{z_i} p_l
    blocks = {(i, j): jnp.sum(G[:, i, :, None] * FG[:, j, None, :], axis=0) for i in range(3) for j in range(i + 1)}
    # + Σ_k F_k ∇²p_k: ⟨T_a, x_b⟩ on the diagonal blocks, ⟨D_a, D_bᵀ⟩ below them
    for k, (a, b) in enumerate(GRAM_PAIRS):
        blocks[a, a] = blocks[a, a] + F1[k] * TX(a, b)
        blocks[b, b] = blocks[b, b] + F1[k] * TX(b, a)
        lo, hi = max(a, b), min(a, b)
        blocks[lo, hi] = blocks[lo, hi] + F1[k] * dot(D[lo][:, None], D[hi][None])
    if lower:  # the blocks (i, j), j <= i, of ``LOWER`` only: (6, m, m)
        return grad, jnp.stack([blocks[ij] for ij in LOWER])
    rows = [[blocks[i, j] if j <= i else blocks[j, i].T for j in range(3)] for i in range(3)]
    return grad, jnp.stack([jnp.stack(row, axis=1) for row in rows])


class Manifold(abc.ABC):
    """Abstract Riemannian manifold (single-point API)."""

    #: intrinsic dimension m
    dim: int
    #: shape of one point (and of one tangent vector) in its ambient representation
    point_shape: tuple
    #: whether ``window_derivatives`` is written out (else J_h's windows are differentiated
    #: by autodiff through ``retraction`` and ``log``)
    closed_form_windows: bool = False
    #: the number of leading entries of a point that are a Euclidean position, moved on
    #: straight lines at constant speed by the geodesics (ℝ^d: d, SE(2): 2, SE(3): 3), or
    #: None: obstacles like ``Disk`` and collisions act on that position
    position_size: int | None = None

    def __init_subclass__(cls, **kwargs):
        super().__init_subclass__(**kwargs)
        jax.tree_util.register_pytree_node(cls, lambda m: ((), m), lambda m, _: m)

    # -- parameters, equality and hashing -------------------------------------------------
    def _params(self) -> tuple:
        """The values that define the manifold (used for ``==`` and ``hash``)."""
        return ()

    def __eq__(self, other):
        return type(self) is type(other) and self._params() == other._params()

    def __hash__(self):
        return hash((type(self).__name__, self._params()))

    def __repr__(self):
        args = ", ".join(repr(p) for p in self._params())
        return f"{type(self).__name__}({args})"

    # -- the maps --------------------------------------------------------------------------
    @abc.abstractmethod
    def exp(self, x, v):
        """Riemannian exponential: the point reached at time 1 by the geodesic x, v."""

    @abc.abstractmethod
    def log(self, x, y):
        """Inverse of ``exp``: the initial velocity of the minimising geodesic from x to y.

        At the cut locus (where several minimisers exist) a deterministic one is chosen.
        """

    @abc.abstractmethod
    def inner(self, x, u, v):
        """Metric ``g_x(u, v)`` of two tangent vectors at x."""

    @abc.abstractmethod
    def proj(self, x, w):
        """Orthogonal projection of an ambient vector w onto T_x M."""

    @abc.abstractmethod
    def transport(self, x, y, v):
        """Parallel transport of v ∈ T_x M to T_y M along the minimising geodesic."""

    @abc.abstractmethod
    def curvature(self, x, u, v, w):
        """Riemann tensor ``R(u, v) w`` at x (convention in the module docstring)."""

    @abc.abstractmethod
    def egrad_to_rgrad(self, x, g):
        """Riemannian gradient from the Euclidean (ambient) gradient g of an extension."""

    @abc.abstractmethod
    def tangent_basis(self, x):
        """Orthonormal basis of T_x M, stacked: array of shape ``(dim, *point_shape)``."""

    @abc.abstractmethod
    def random_point(self, key):
        """A random point (not necessarily uniform; well spread)."""

    @abc.abstractmethod
    def belongs(self, x, atol=1e-8):
        """Whether x is a point of M up to ``atol``."""

    # -- derived operations ---------------------------------------------------------------
    def retraction(self, x, v):
        """A second-order retraction (agrees with ``exp`` to second order in v).

        Pull-backs through it have the same gradient and Hessian at v = 0 as through
        ``exp``; spaces override it with something cheaper to differentiate.
        """
        return self.exp(x, v)

    def norm(self, x, v):
        """‖v‖_x, with a zero gradient (never NaN) at v = 0."""
        return safe_norm(self.inner(x, v, v))

    def sqdist(self, x, y):
        """Squared geodesic distance, smooth at x = y (use it inside energies)."""
        v = self.log(x, y)
        return self.inner(x, v, v)

    def sqdist_derivatives(self, x, bx, y, by, sqdist=None):
        """Gradient (2, m) and Hessian (2, m, 2, m) at z = 0 of
        d(R(x, Σ z₀ₖ bxₖ), R(y, Σ z₁ₖ byₖ))² (bx, by: orthonormal tangent bases (m, *ps) at x
        and y, R the retraction): a pair term's derivatives in its nodes' tangent
        coordinates (Newton–CG). Autodiff here; flat spaces and the sphere write it out.
        ``sqdist``: d(x, y)² where the caller has it (a closed form may reuse it), or None."""

        def f(z):
            a = self.retraction(x, jnp.tensordot(z[0], bx, axes=1))
            return self.sqdist(a, self.retraction(y, jnp.tensordot(z[1], by, axes=1)))

        z = jnp.zeros((2, self.dim), jnp.result_type(x, bx, y, by))
        return jax.grad(f)(z), jax.jacfwd(jax.grad(f))(z)

    def retraction_derivatives(self, x, basis):
        """First (m, *ps) and second (m, m, *ps) derivatives at z = 0 of R(x, Σ z_k b_k)
        (ambient; ``basis`` (m, *ps)). Autodiff here; the sphere and flat spaces write it out."""

        def f(z):
            return self.retraction(x, jnp.tensordot(z, basis, axes=1))

        z = jnp.zeros(basis.shape[0], jnp.result_type(x, basis))
        return jnp.moveaxis(jax.jacfwd(f)(z), -1, 0), jnp.moveaxis(jax.hessian(f)(z), (-2, -1), (0, 1))

    def window_scalars(self, h, kappa, X):
        """Windows of J_h (one agent's each, ``window_derivatives``') at their nodes X (…, 3, *ps),
        every leading axis a window, and the scalars their derivatives reuse there
        (``window_derivatives(..., scalars=)``, one window's slice each; None: none). A Newton
        trial scored by the values passes the scalars to its linearisation where it is taken.
        Only where ``closed_form_windows``."""
        raise NotImplementedError(f"{type(self).__name__} differentiates J_h's windows by autodiff")

    def window_derivatives(self, h, kappa, X, D, T, free=None, scalars=None, lower=False):
        """Gradient (3, m) and Hessian (3, m, 3, m) at z = 0 of one agent's window of J_h,
        h ½‖(log_{x₁} x₂ + log_{x₁} x₀)/h²‖² + κ/(2h) d(x₀, x₁)², in coordinates z (3, m) of
        its nodes x_i(z_i), given by the nodes X (3, *ps) and their first and second
        derivatives D (3, m, *ps), T (3, m, m, *ps) at z = 0 (``retraction_derivatives``; a
        fixed node has zeros). ``T`` None: the retraction's own, masked like D by ``free``
        (3,) of 0s and 1s, written without forming them. ``scalars``: ``window_scalars``' at
        X, or None (computed here). ``lower``: the Hessian as its blocks (i, j) of ``LOWER``
        only, (6, m, m) (what the Newton system reads). Only where ``closed_form_windows``:
        the sphere and flat spaces."""
        raise NotImplementedError(f"{type(self).__name__} differentiates J_h's windows by autodiff")

    def start_derivatives(self, h, x0, v0, x1, D, T, kappa=0.0):
        """Gradient (m,) and Hessian (m, m) at z = 0 of ‖log_{x₀} x₁ − h v₀‖² / h³ +
        κ/(2h) d(x₀, x₁)² (x₀, v₀ fixed) in coordinates z of x₁(z), given x₁ and its
        derivatives D (m, *ps), T (m, m, *ps): one agent's start term (h/2) ½‖a₀‖² (κ = 0),
        and its end window with a fixed end (x₀ = x_N, v₀ = −v_N, x₁ = x_{N−1}). Only where
        ``closed_form_windows``."""
        raise NotImplementedError(f"{type(self).__name__} differentiates J_h's start term by autodiff")

    def dist(self, x, y):
        """Geodesic distance ``‖log_x y‖``."""
        return self.norm(x, self.log(x, y))

    def random_tangent(self, key, x):
        """A random tangent vector at x (Gaussian ambient vector, projected)."""
        w = jax.random.normal(key, self.point_shape, dtype=jnp.asarray(x).dtype)
        return self.proj(x, w)

    def is_tangent(self, x, v, atol=1e-8):
        """Whether v is a tangent vector at x up to ``atol``."""
        return jnp.max(jnp.abs(jnp.asarray(v) - self.proj(x, v))) <= atol

    def to_coords(self, x, v):
        """Coordinates of v ∈ T_x M in ``tangent_basis(x)``: array (dim,)."""
        basis = self.tangent_basis(x)
        return jax.vmap(lambda b: self.inner(x, b, v))(basis)

    def from_coords(self, x, xi):
        """The tangent vector with coordinates xi in ``tangent_basis(x)``."""
        basis = self.tangent_basis(x)
        return jax.tree.map(lambda b: jnp.tensordot(xi, b, axes=1), basis)

    def sectional_curvature(self, x, u, v):
        """Sectional curvature of the plane spanned by u, v at x."""
        num = self.inner(x, self.curvature(x, u, v, v), u)
        den = self.inner(x, u, u) * self.inner(x, v, v) - self.inner(x, u, v) ** 2
        return num / den
