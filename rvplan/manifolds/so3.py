"""The rotation group SO(3) with the bi-invariant metric ½ tr(AᵀB).

Points are rotation matrices x; tangent vectors are ambient matrices ``x · ω̂`` (ω̂ the
skew matrix of the body angular velocity ω ∈ ℝ³), and ``‖x ω̂‖ = |ω|``. With this metric
geodesics are ``x · Exp(t ω̂)``, ``∇_X Y = ½[X, Y]`` on left-invariant fields, and
``R(X, Y)Z = −¼ [[X, Y], Z]``: sectional curvature ¼ on orthonormal pairs.

``log`` goes through the unit quaternion of ``xᵀy`` (Shepperd's branch on the largest
diagonal, so it is accurate at and near angle π) and an ``atan2`` for the angle.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from . import _numerics as nx
from .base import Manifold


def hat(w):
    """ω ∈ ℝ³ → skew matrix ω̂ with ω̂ a = ω × a."""
    z = jnp.zeros_like(w[0])
    return jnp.array(
        [[z, -w[2], w[1]], [w[2], z, -w[0]], [-w[1], w[0], z]],
    )


def vee(a):
    """Skew part of a 3×3 matrix as a vector (inverse of ``hat`` on skew matrices)."""
    return 0.5 * jnp.array([a[2, 1] - a[1, 2], a[0, 2] - a[2, 0], a[1, 0] - a[0, 1]])


def rotation_exp(w):
    """Rodrigues' formula Exp(ω̂) = I + (sin t / t) ω̂ + ((1 − cos t) / t²) ω̂²."""
    t2 = nx.sum_last(w * w)
    k = hat(w)
    return jnp.eye(3, dtype=w.dtype) + nx.sin_over_t(t2) * k + nx.one_minus_cos_over_t2(t2) * (k @ k)


def rotation_to_quaternion(r):
    """Unit quaternion (w, x, y, z), w ≥ 0, of a rotation matrix (Shepperd's method).

    The symmetric matrix Q = 4 q qᵀ is linear in r; its row of the largest diagonal entry
    (``1 + tr r`` or ``1 + 2 r_ii − tr r``), divided by twice that entry's square root, is
    q. The row is picked by a one-hot weight (constant under differentiation), so only one
    candidate is ever differentiated (four candidates and a select made the SO(3) Newton
    program 3× the sphere's), and a non-positive entry is replaced by a harmless 1 under
    the square root so that no NaN gradient appears.
    """
    tr = jnp.trace(r)
    d = jnp.diagonal(r)
    a, b, c = r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]
    e, f, g = r[0, 1] + r[1, 0], r[0, 2] + r[2, 0], r[1, 2] + r[2, 1]
    diag = jnp.stack([1.0 + tr, 1.0 + 2.0 * d[0] - tr, 1.0 + 2.0 * d[1] - tr, 1.0 + 2.0 * d[2] - tr])
    Q = jnp.stack(
        [
            jnp.stack([diag[0], a, b, c]),
            jnp.stack([a, diag[1], e, f]),
            jnp.stack([b, e, diag[2], g]),
            jnp.stack([c, f, g, diag[3]]),
        ]
    )
    sel = (jnp.arange(4) == jnp.argmax(diag)).astype(r.dtype)
    row, top = sel @ Q, sel @ diag
    q = row / (2.0 * jnp.sqrt(jnp.where(top > 0, top, jnp.ones_like(top))))
    q = q / jnp.sqrt(nx.sum_last(q * q))
    return jnp.where(q[0] < 0, -q, q)


def rotation_log(r):
    """Rotation vector ω with Exp(ω̂) = r and |ω| ≤ π."""
    q = rotation_to_quaternion(r)
    qw, qv = q[0], q[1:]
    n2 = nx.sum_last(qv * qv)
    # |ω| = 2 atan2(|q_v|, q_w); ω = (|ω| / |q_v|) q_v. Near the identity q_w ≈ 1 and the
    # ratio is (2 / q_w) · atan(z)/z with z = |q_v| / q_w.
    safe_w = jnp.where(qw > 0.5, qw, jnp.ones_like(qw))
    ratio_near = (
        2.0 / safe_w * nx.guarded(n2 / safe_w**2, lambda z2: jnp.arctan(jnp.sqrt(z2)) / jnp.sqrt(z2), nx.ATAN_OVER_Z)
    )
    far = qw <= 0.5  # angle ≥ 2π/3: |q_v| ≥ √3/2, no singularity
    safe_n = jnp.sqrt(jnp.where(far, n2, jnp.ones_like(n2)))
    ratio_far = 2.0 * jnp.arctan2(safe_n, qw) / safe_n
    return jnp.where(far, ratio_far, ratio_near) * qv


class SO3(Manifold):
    """Rotations of ℝ³; points (3, 3), tangents ``x · ω̂`` (3, 3), metric ½ tr(AᵀB)."""

    dim = 3
    point_shape = (3, 3)

    def exp(self, x, v):
        return x @ rotation_exp(vee(x.T @ v))

    def retraction(self, x, v):
        # Cayley: (I − A)⁻¹(I + A) = I + 2(A + A²)/(1 + |a|²), A = ω̂/2, agrees with
        # Exp(ω̂) = I + ω̂ + ω̂²/2 + O(|ω|³) to second order, and has no branches.
        a = 0.5 * vee(x.T @ v)
        k = hat(a)
        return x @ (jnp.eye(3, dtype=x.dtype) + 2.0 / (1.0 + jnp.dot(a, a)) * (k + k @ k))

    def log(self, x, y):
        return x @ hat(rotation_log(x.T @ y))

    def dist(self, x, y):
        w = rotation_log(x.T @ y)
        return nx.safe_norm(nx.sum_last(w * w))

    def inner(self, x, u, v):
        return 0.5 * jnp.sum(u * v)

    def proj(self, x, w):
        a = x.T @ w
        return x @ (0.5 * (a - a.T))

    def transport(self, x, y, v):
        # Along x Exp(t ξ̂) the body vector of a parallel field is Exp(−t ξ̂ / 2) ω.
        xi = rotation_log(x.T @ y)
        omega = vee(x.T @ v)
        return y @ hat(rotation_exp(-0.5 * xi) @ omega)

    def curvature(self, x, u, v, w):
        a, b, c = vee(x.T @ u), vee(x.T @ v), vee(x.T @ w)
        return x @ hat(-0.25 * jnp.cross(jnp.cross(a, b), c))

    def egrad_to_rgrad(self, x, g):
        # ⟨r, v⟩ = ½ tr(rᵀv) must equal tr(gᵀv): r = 2 · P_x(g).
        return 2.0 * self.proj(x, g)

    def tangent_basis(self, x):
        eye = jnp.eye(3, dtype=x.dtype)
        return jax.vmap(lambda e: x @ hat(e))(eye)

    def random_point(self, key):
        q = jax.random.normal(key, (4,))
        q = q / jnp.linalg.norm(q)
        w, a, b, c = q
        return jnp.array(
            [
                [1 - 2 * (b * b + c * c), 2 * (a * b - c * w), 2 * (a * c + b * w)],
                [2 * (a * b + c * w), 1 - 2 * (a * a + c * c), 2 * (b * c - a * w)],
                [2 * (a * c - b * w), 2 * (b * c + a * w), 1 - 2 * (a * a + b * b)],
            ]
        )

    def belongs(self, x, atol=1e-8):
        x = jnp.asarray(x)
        if x.shape != self.point_shape:
            return jnp.asarray(False)
        ortho = jnp.max(jnp.abs(x.T @ x - jnp.eye(3, dtype=x.dtype))) <= atol
        return jnp.all(jnp.isfinite(x)) & ortho & (jnp.linalg.det(x) > 0)
