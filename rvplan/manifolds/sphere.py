"""The unit sphere Sⁿ ⊂ ℝⁿ⁺¹ with the induced metric (sectional curvature +1)."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from . import _numerics as nx
from .base import Manifold, gram_window_derivatives, pair_blocks

#: 2 (1 − cos θ · θ / sin θ) / sin²θ in powers of sin²θ
_PHI2 = (2.0 / 3, 4.0 / 15, 16.0 / 105, 32.0 / 315)

#: d²(θ / sin θ) / d(cos θ)² in powers of sin²θ
_R2 = (4.0 / 15, 6.0 / 35, 5.0 / 42, 35.0 / 396)

#: sin²θ below which (with cos θ > 0, θ < 0.201) every side of an array of windows takes θ / sin θ
#: and its c-derivatives from the series below (``Sphere.window_scalars``): no arc tangent, no
#: division, and no cancellation in 1 − c r. The windows of the paper's and the passing example
#: at N ≥ 64 are all shorter (N = 32: 9°, 6°).
SHORT = 0.04


def _series(terms):
    """θ / sin θ = Σ a_k s^k (s = sin²θ, cos θ > 0), a_k = (2k)! / (4^k (k!)² (2k + 1)), and the
    coefficients of its first two s-derivatives: (a_k), ((k + 1) a_{k+1}), ((k + 2)(k + 1) a_{k+2})."""
    a = [1.0]
    for k in range(1, terms + 2):
        a.append(a[-1] * (2 * k - 1) ** 2 / ((2 * k) * (2 * k + 1)))
    return (
        tuple(a[:terms]),
        tuple((k + 1) * a[k + 1] for k in range(terms)),
        tuple((k + 2) * (k + 1) * a[k + 2] for k in range(terms - 1)),
    )


#: 15 terms: the last, a_14 s^14 ≤ 1.5e-21 at s = SHORT (the second derivative's ≤ 4e-17)
_SHORT_SERIES = _series(15)


def _short_ratios(s2, c):
    """θ / sin θ and its first two derivatives in c = cos θ from their series in s = sin²θ
    (s < ``SHORT``, c > 0): r = R(s), r' = −2c R'(s), r'' = −2R'(s) + 4c² R''(s)."""
    R0, R1, R2 = (nx.poly(s2, coeffs) for coeffs in _SHORT_SERIES)
    return R0, -2.0 * c * R1, 4.0 * c * c * R2 - 2.0 * R1


def projected(x, y):
    """P_x y (written with y − x: no cancellation for y near x) and its squared norm sin²θ."""
    dxy = y - x
    w = dxy - _dot(x, dxy) * x
    return w, _dot(w, w)


def antipodal(s2, c):
    """Whether y is x's antipode to rounding, from sin²θ = |P_x y|² and cos θ = ⟨x, y⟩: there
    ``Sphere.log`` takes its fallback direction (``_default_direction``)."""
    return (s2 < nx.tiny_threshold(s2.dtype)) & (c <= 0)


def _dot(u, v):
    # An elementwise product and a sum, not ``jnp.dot``: under vmap and autodiff a dot of
    # short vectors becomes a batched dot_general, a separate kernel on CPU; products and
    # sums fuse with the surrounding elementwise work (measured 3× fewer kernels in J_h's
    # Hessian); the sum written out term by term (``sum_last``) for the same reason.
    return nx.sum_last(u * v)


class Sphere(Manifold):
    """Unit sphere Sⁿ; points are unit vectors of ℝⁿ⁺¹, tangents are ambient vectors ⟂ x."""

    closed_form_windows = True

    def __init__(self, n: int = 2):
        if int(n) != n or n < 1:
            raise ValueError(f"Sphere: dimension n must be a positive integer, got {n!r}")
        self.n = int(n)
        self.dim = self.n
        self.point_shape = (self.n + 1,)

    def _params(self):
        return (self.n,)

    def exp(self, x, v):
        t2 = _dot(v, v)
        y = nx.cos_sqrt(t2) * x + nx.sin_over_t(t2) * v
        # |y| = 1 exactly for tangent v; renormalising removes rounding drift over many
        # steps and changes no derivative along tangent directions.
        return y * nx.inv_sqrt(_dot(y, y))

    def retraction(self, x, v):
        # (x + v)/|x + v| = x + v − ½|v|² x + O(|v|³): second order, like exp.
        y = x + v
        return y * nx.inv_sqrt(_dot(y, y))

    def _default_direction(self, x):
        """Unit tangent at x used at the antipode, where every direction is minimising: the
        coordinate axis e_k of the smallest |x_k| (the first of equals), projected. Written
        out entry by entry for S² and S³ (an argmin and an indexed read are kernels of their
        own, and every log evaluates this fallback)."""
        if x.shape[-1] > nx.UNROLLED_SUM:
            k = jnp.argmin(jnp.abs(x))
            e = (jnp.arange(x.shape[-1]) == k).astype(x.dtype)  # one-hot without a scatter
            xk = x[k]
        else:
            a = [jnp.abs(x[..., i]) for i in range(x.shape[-1])]
            k, best = jnp.zeros(a[0].shape, jnp.int32), a[0]
            for i in range(1, len(a)):
                k, best = jnp.where(a[i] < best, i, k), jnp.minimum(a[i], best)
            e = (jnp.arange(x.shape[-1]) == k[..., None]).astype(x.dtype)
            xk = nx.sum_last(e * x)
        d = e - xk * x  # |d|² = 1 − x_k² ≥ n / (n + 1) > 0
        return d * nx.inv_sqrt(_dot(d, d))

    def log(self, x, y):
        # P_x(y) written with y − x: no cancellation when y is close to x.
        w, s2, c, near, far, safe, theta_over_s = self._angle_parts(x, y)
        v = theta_over_s * w
        # log is not differentiable at the antipode; the fallback direction is a constant
        # (stop_gradient spares autodiff from differentiating it everywhere else).
        return jnp.where(far, jnp.pi * jax.lax.stop_gradient(self._default_direction(x)), v)

    def sqdist(self, x, y):
        # ‖log_x y‖² = (θ / sin θ)² sin²θ, without forming the tangent vector or the
        # antipode's fallback direction (a collision term evaluates it for every listed pair)
        _, s2, c, _, far, _, r = self._angle_parts(x, y)
        return jnp.where(far, jnp.asarray(jnp.pi**2, s2.dtype), r * r * s2)

    def _angle_parts(self, x, y, theta2=None):
        """P_x y (written with y − x: accurate for y near x), sin²θ = |P_x y|², cos θ, and
        ``_ratio``'s masks, safe sin²θ and θ / sin θ (``theta2``: ``_ratio``'s)."""
        w, s2 = projected(x, y)
        c = _dot(x, y)
        return (w, s2, c, *self._ratio(s2, c, theta2))

    @staticmethod
    def _ratio(s2, c, theta2=None):
        """θ / sin θ from sin²θ and cos θ, guarded: the series near θ = 0, finite at the
        antipode (where the caller chooses). Returns the series mask, the antipode mask, sin²θ
        with 1 where either holds (safe to divide by) and the ratio. ``theta2``: θ² where the
        caller has it (``sqdist``'s), which spares the arctangent."""
        near = (s2 < nx.series_threshold(s2.dtype)) & (c > 0)
        far = antipodal(s2, c)
        safe = jnp.where(near | far, jnp.ones_like(s2), s2)
        theta = jnp.arctan2(jnp.sqrt(safe), c) if theta2 is None else jnp.sqrt(theta2)
        r = jnp.where(near, nx.poly(s2, nx.ASIN_OVER_S), theta * nx.inv_sqrt(safe))
        return near, far, safe, r

    def retraction_derivatives(self, x, basis):
        # (x + v)/|x + v| = x + v − ½|v|² x + O(|v|³), the basis orthonormal
        eye = jnp.eye(basis.shape[0], dtype=basis.dtype)
        return basis, -eye[:, :, None] * x

    def window_scalars(self, h, kappa, X):
        # ‖a‖² / (2h³) + κ/(2h) θ₀², a = log_{x₁} x₀ + log_{x₁} x₂ (= r₀ w₀ + r₂ w₂ but at an
        # antipode, where ``log``'s fallback direction is taken), and the ratios r, r', r'' of
        # both sides: all of the derivatives' transcendental work. Where every side of the
        # array is short (``SHORT``) the ratios come from their series, in one branch for the
        # whole array (an elementwise choice would evaluate both): the paper's example's
        # trial J_h at N = 128 0.0355 -> 0.0282 ms inside a kernel.
        lead = X.shape[:-2]
        flat = X.reshape((-1, *X.shape[-2:]))

        def sides(x):  # one window's projections, sin²θ and cos θ of both sides
            (w0, s0), (w2, s2) = projected(x[1], x[0]), projected(x[1], x[2])
            return w0, s0, w2, s2, _dot(x[1], x[0]), _dot(x[1], x[2])

        w0, s0, w2, s2, c0, c2 = jax.vmap(sides)(flat)
        short = jnp.all((s0 < SHORT) & (s2 < SHORT) & (c0 > 0) & (c2 > 0))
        ratios = jax.lax.cond(
            short,
            lambda: (*_short_ratios(s0, c0), *_short_ratios(s2, c2)),
            lambda: (*self._theta_over_sin(s0, c0), *self._theta_over_sin(s2, c2)),
        )

        def value(x, w0, s0, w2, s2, c0, c2, r0, r2):
            far0, far2 = antipodal(s0, c0), antipodal(s2, c2)
            fallback = jnp.pi * self._default_direction(x[1])
            a = jnp.where(far0, fallback, r0 * w0) + jnp.where(far2, fallback, r2 * w2)
            theta0_sq = jnp.where(far0, jnp.pi**2, r0 * r0 * s0)
            return _dot(a, a) / (2.0 * h**3) + (kappa / (2.0 * h)) * theta0_sq

        F = jax.vmap(value)(flat, w0, s0, w2, s2, c0, c2, ratios[0], ratios[3])
        return F.reshape(lead), tuple(r.reshape(lead) for r in ratios)

    def window_derivatives(self, h, kappa, X, D, T, free=None, scalars=None, lower=False):
        # On the sphere log_{x₁} x_j = r(c_j) (x_j − c_j x₁), c_j = ⟨x₁, x_j⟩, r = θ/sin θ, and
        # θ² = φ(c) with φ' = −2r: the window is a function of its nodes' inner products,
        #   F = A (φ(c₀) + φ(c₂) + 2 r₀ r₂ q) + K φ(c₀),  q = e − c₀c₂, e = ⟨x₀, x₂⟩,
        # A = 1/(2h³), K = κ/(2h); its first and second derivatives in (c₀, c₂, e) are
        # written below and composed with the inner products' (``gram_window_derivatives``)
        # into the Hessian; the gradient is written from the vectors (below).
        # q = ⟨P x₀, P x₂⟩ (P the projection onto T_{x₁}) and sin²θ are computed without
        # cancellation.
        x0, x1, x2 = X
        (w0, s0), (w2, s2) = projected(x1, x0), projected(x1, x2)
        c0, c2 = _dot(x1, x0), _dot(x1, x2)
        q = _dot(w0, w2)
        if scalars is None:
            scalars = (*self._theta_over_sin(s0, c0), *self._theta_over_sin(s2, c2))
        r0, d0, dd0, r2, d2, dd2 = scalars
        A, K = 1.0 / (2.0 * h**3), kappa / (2.0 * h)
        F1 = jnp.stack([
            A * (-2.0 * r0 + 2.0 * d0 * r2 * q - 2.0 * r0 * r2 * c2) - 2.0 * K * r0,
            A * (-2.0 * r2 + 2.0 * r0 * d2 * q - 2.0 * r0 * r2 * c0),
            2.0 * A * r0 * r2,
        ])  # fmt: skip
        f00 = A * (-2.0 * d0 + 2.0 * dd0 * r2 * q - 4.0 * d0 * r2 * c2) - 2.0 * K * d0
        f22 = A * (-2.0 * d2 + 2.0 * r0 * dd2 * q - 4.0 * r0 * d2 * c0)
        f02 = 2.0 * A * (d0 * d2 * q - d0 * r2 * c0 - r0 * d2 * c2 - r0 * r2)
        f0e, f2e = 2.0 * A * d0 * r2, 2.0 * A * r0 * d2
        F2 = jnp.stack([
            jnp.stack([f00, f02, f0e]),
            jnp.stack([f02, f22, f2e]),
            jnp.stack([f0e, f2e, jnp.zeros_like(f0e)]),
        ])  # fmt: skip
        # F's derivatives computed once per window: without the barrier XLA:CPU fuses their
        # whole chain (the guarded ratios, their series) into the Hessian's contraction and
        # evaluates it again for each of its 36 entries (``_numerics.once``)
        F1, F2 = nx.once((F1, F2))
        if T is None:  # the retraction's T_a = −I x_a (masked): ⟨T_a, x_b⟩ = −⟨x_a, x_b⟩ I
            eye = jnp.eye(D.shape[1], dtype=D.dtype)
            e = _dot(x0, x2)
            gram = {(1, 0): c0, (0, 1): c0, (1, 2): c2, (2, 1): c2, (0, 2): e, (2, 0): e}
            TX = lambda a, b: -(free[a] * gram[a, b]) * eye  # noqa: E731
        else:
            TX = lambda a, b: _dot(T[a], X[b])  # noqa: E731
        _, H = gram_window_derivatives(F1, F2, X, D, TX, _dot, lower)
        # The gradient from the vectors: a = log_{x₁} x₀ + log_{x₁} x₂ = r₀ w₀ + r₂ w₂ first
        # (accurate: O(θ²) to eps θ), then ⟨a, ∂a/∂z⟩ / h³ with ∂L_j/∂z = r' ∇c_j w_j + r ∂x_j
        # − r c_j ∂x₁ (+ multiples of x₁, ⟂ a): the rounding of a enters the nodes through the
        # (1, −2, 1) stencil, as in autodiff's, not node by node (which keeps Newton's steps at
        # large N far above the rounding floor); the κ term K φ(c₀) by its c-derivative.
        a = r0 * w0 + r2 * w2
        aw0, aw2 = _dot(a, w0), _dot(a, w2)
        aD = _dot(D, a)  # (3, m): ⟨∂x_i, a⟩
        dc0_0, dc0_1 = _dot(D[0], x1 - x0), _dot(D[1], x0 - x1)  # ∇c₀ at z₀, z₁
        dc2_2, dc2_1 = _dot(D[2], x1 - x2), _dot(D[1], x2 - x1)
        g0 = (d0 * dc0_0 * aw0 + r0 * aD[0]) / h**3 - 2.0 * K * r0 * dc0_0
        g2 = (d2 * dc2_2 * aw2 + r2 * aD[2]) / h**3
        g1 = (d0 * dc0_1 * aw0 + d2 * dc2_1 * aw2 - (r0 * c0 + r2 * c2) * aD[1]) / h**3 - 2.0 * K * r0 * dc0_1
        return jnp.stack([g0, g1, g2]), H

    def start_derivatives(self, h, x0, v0, x1, D, T, kappa=0.0):
        # ‖log_{x₀} x₁ − h v₀‖² = φ(c) − 2h r(c) ⟨x₁ − c x₀, v₀⟩ + h²‖v₀‖², c = ⟨x₀, x₁⟩: a
        # function S(c, g) of c and g = ⟨x₁, v₀⟩ (the term is S / h³ + K φ(c), K = κ/(2h)),
        # composed as the windows.
        w, s2 = projected(x0, x1)  # P_{x₀} x₁, without cancellation
        c = _dot(x0, x1)
        p = _dot(w, v0)  # g − c ⟨x₀, v₀⟩
        k = _dot(x0, v0)
        r, d, dd = self._theta_over_sin(s2, c, series=False)
        a, K = 1.0 / h**3, kappa / (2.0 * h)
        fc = a * (-2.0 * r - 2.0 * h * (d * p - r * k)) - 2.0 * K * r
        fg = a * (-2.0 * h * r)
        fcc = a * (-2.0 * d - 2.0 * h * (dd * p - 2.0 * d * k)) - 2.0 * K * d
        fcg = a * (-2.0 * h * d)
        dc, dg = _dot(D, x0 - x1), _dot(D, v0)  # ⟨D, x₁⟩ = 0
        grad = fc * dc + fg * dg
        cross = fcg * dc[:, None] * dg[None]
        hess = fc * _dot(T, x0) + fg * _dot(T, v0) + fcc * dc[:, None] * dc[None] + cross + cross.T
        return grad, hess

    @classmethod
    def _theta_over_sin(cls, s2, c, series=True):
        """r = θ / sin θ (``_ratio``) and its first two derivatives in c = cos θ, from sin²θ
        and cos θ: r' = −(1 − c r) / sin²θ, r'' = (r + 3 c r') / sin²θ (series in sin²θ near
        θ = 0; finite at the antipode)."""
        near, _, safe, r = cls._ratio(s2, c)
        if not series:
            d = jnp.where(near, -0.5 * nx.poly(s2, _PHI2), -(1.0 - c * r) / safe)
            return r, d, jnp.where(near, nx.poly(s2, _R2), (r + 3.0 * c * d) / safe)
        d = -(1.0 - c * r) / safe
        dd = (r + 3.0 * c * d) / safe
        # where short, their series (``SHORT``): 1 − c r cancels, to eps / sin²θ relative in r'
        # and eps / sin⁴θ in r'' (4e-8 at θ = 0.012, where the 4-term series of θ < 0.011
        # ended: against 6e-16 from these)
        short = (s2 < SHORT) & (c > 0)
        R0, R1, R2 = _short_ratios(s2, c)
        return jnp.where(short, R0, r), jnp.where(short, R1, d), jnp.where(short, R2, dd)

    def sqdist_derivatives(self, x, bx, y, by, sqdist=None):
        # θ² = φ(c), c = ⟨a, b⟩ of the retracted points a = x + bxᵀ z₀ − ½|z₀|² x + O(3), b alike:
        # ∇c = (bx y, by x), ∇²c = [[−c I, bx byᵀ], [by bxᵀ, −c I]], φ' = −2 θ/sin θ and
        # φ'' = 2 (1 − c θ/sin θ) / sin²θ, both smooth in sin²θ (series near θ = 0). With θ²
        # given (``sqdist``) θ/sin θ is √θ² / sin θ: no arctangent (XLA:CPU's float64 atan2
        # runs an element at a time, 17.6 ns).
        _, s2, c, near, _, safe, r = self._angle_parts(x, y, sqdist)  # at the antipode: finite values
        dtype = s2.dtype
        p1 = -2.0 * r
        p2 = jnp.where(near, nx.poly(s2, _PHI2), 2.0 * (1.0 - c * r) / safe)
        dcx, dcy = _dot(bx, y), _dot(by, x)
        cxy = _dot(bx[:, None, :], by[None])
        eye = jnp.eye(self.n, dtype=dtype)
        cxx = p2 * dcx[:, None] * dcx[None] - p1 * c * eye
        cyy = p2 * dcy[:, None] * dcy[None] - p1 * c * eye
        return pair_blocks(p1 * dcx, p1 * dcy, cxx, p2 * dcx[:, None] * dcy[None] + p1 * cxy, cyy)

    def dist(self, x, y):
        return jnp.arctan2(nx.safe_norm(projected(x, y)[1]), _dot(x, y))

    def inner(self, x, u, v):
        return _dot(u, v)

    def proj(self, x, w):
        return w - _dot(x, w) * x

    def transport(self, x, y, v):
        # Along x(t) = cos t x + sin t u, u = log_x(y)/θ: the u-component of v rotates into
        # the plane (x, u), the rest is unchanged. Written with L = log_x(y) = θ u so that
        # every coefficient is smooth in θ² (identity at θ = 0).
        big_l = self.log(x, y)
        t2 = _dot(big_l, big_l)
        lv = _dot(big_l, v)
        return v - nx.one_minus_cos_over_t2(t2) * lv * big_l - nx.sin_over_t(t2) * lv * x

    def curvature(self, x, u, v, w):
        return _dot(v, w) * u - _dot(u, w) * v

    def egrad_to_rgrad(self, x, g):
        return self.proj(x, g)

    def tangent_basis(self, x):
        # The Householder reflection H with H x = ∓e_n; its other rows span x⟂.
        n = self.n
        sign = jnp.where(x[n] >= 0, 1.0, -1.0).astype(x.dtype)
        u = nx.put(x, n, sign, add=True)
        h = jnp.eye(n + 1, dtype=x.dtype) - 2.0 * jnp.outer(u, u) / _dot(u, u)
        return h[:n]

    def random_point(self, key):
        x = jax.random.normal(key, self.point_shape)
        return x / jnp.linalg.norm(x)

    def belongs(self, x, atol=1e-8):
        x = jnp.asarray(x)
        if x.shape != self.point_shape:
            return jnp.asarray(False)
        return jnp.all(jnp.isfinite(x)) & (jnp.abs(_dot(x, x) - 1.0) <= atol)
