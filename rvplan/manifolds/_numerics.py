"""Numerically safe building blocks shared by the manifolds.

Every closed-form map on a curved space contains a ratio such as ``sin(t) / t`` or
``atan2(s, c) / s`` that is 0/0 at the origin. Evaluating it naively gives NaN values, and,
even when the value is patched with ``jnp.where``, NaN *gradients*: reverse mode
differentiates both branches of a ``where`` and multiplies the unselected branch's
infinite derivative by zero. The cure (jaxlie's) is the double ``where``: the argument fed
to the exact formula is replaced by a harmless constant wherever the series branch is
taken, so neither branch ever sees a singular input.

All ratios here are written as functions of the *squared* norm ``t2 = t**2``. They are
smooth in ``t2``, so first and second derivatives are exact at ``t = 0`` (the Hessian of
``exp`` at ``v = 0`` is what a Newton pull-back needs), and no ``sqrt`` is ever taken of 0.

Threshold. A series truncated after the ``t2**3`` term has a relative error of order
``t2**4``; switching at ``t2 < eps**(1/4)`` makes that error ``O(eps)``, while the exact
formula above the threshold loses at most ``eps / t2 <= eps**(3/4)`` in its first
derivative (float64: 2e-12; float32: 6e-6). Each dtype gets its own threshold.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np


def series_threshold(dtype) -> float:
    """Squared-argument threshold below which the Taylor branch is used."""
    return float(jnp.finfo(dtype).eps) ** 0.25


def tiny_threshold(dtype) -> float:
    """Squared length below which a vector is numerically zero (rounding noise)."""
    return (10.0 * float(jnp.finfo(dtype).eps)) ** 2


def float_dtype(*xs):
    """The floating dtype computations on ``xs`` run in (float32 for integer input)."""
    dtype = jnp.result_type(*xs)
    return dtype if jnp.issubdtype(dtype, jnp.floating) else jnp.result_type(float)


def poly(t2, coeffs):
    """Horner evaluation of sum_k coeffs[k] * t2**k."""
    out = jnp.zeros_like(t2) + coeffs[-1]
    for c in coeffs[-2::-1]:
        out = out * t2 + c
    return out


def guarded(t2, exact, coeffs, threshold=None):
    """``exact(t2)`` away from 0 and its Taylor series ``coeffs`` (in powers of t2) near 0.

    ``exact`` is only ever called on arguments ``>= threshold``, so it may divide by
    ``sqrt(t2)`` freely; values and derivatives of all orders stay finite.
    """
    if threshold is None:
        threshold = series_threshold(t2.dtype)
    small = t2 < threshold
    safe = jnp.where(small, jnp.ones_like(t2), t2)
    return jnp.where(small, poly(t2, coeffs), exact(safe))


# Series of the ratios used by the manifolds, in powers of t2 = t**2.
SIN_OVER_T = (1.0, -1.0 / 6, 1.0 / 120, -1.0 / 5040)  # sin(t) / t
COS = (1.0, -1.0 / 2, 1.0 / 24, -1.0 / 720)  # cos(t)
ONE_MINUS_COS_OVER_T2 = (1.0 / 2, -1.0 / 24, 1.0 / 720, -1.0 / 40320)  # (1 - cos t) / t^2
SINH_OVER_T = (1.0, 1.0 / 6, 1.0 / 120, 1.0 / 5040)  # sinh(t) / t
COSH = (1.0, 1.0 / 2, 1.0 / 24, 1.0 / 720)  # cosh(t)
COSH_MINUS_ONE_OVER_T2 = (1.0 / 2, 1.0 / 24, 1.0 / 720, 1.0 / 40320)  # (cosh t - 1) / t^2
ASIN_OVER_S = (1.0, 1.0 / 6, 3.0 / 40, 5.0 / 112)  # asin(s) / s
ASINH_OVER_S = (1.0, -1.0 / 6, 3.0 / 40, -5.0 / 112)  # asinh(s) / s
ATAN_OVER_Z = (1.0, -1.0 / 3, 1.0 / 5, -1.0 / 7)  # atan(z) / z, in powers of z^2


@jax.custom_jvp
def inv_sqrt(a):
    """1 / √a, written √a / a (a > 0; the caller guards 0).

    XLA's algebraic simplifier turns every ``x / sqrt(a)`` into ``x * rsqrt(a)``, and
    XLA:CPU's float64 ``rsqrt`` is not vectorised: 5.3 ns an element against 1.0 for √a / a
    (4096 elements inside a kernel, this machine, jax 0.10.2), whose two roundings keep it
    within 1.5 ulp. Its derivative is written in the same form (autodiff's of √a / a would
    divide by √a again)."""
    return jnp.sqrt(a) / a


@inv_sqrt.defjvp
def _inv_sqrt_jvp(primals, tangents):
    (a,), (da,) = primals, tangents
    r = inv_sqrt(a)
    return r, (-0.5 * r / a) * da


# Written-out float64 arctangent and sine / cosine. XLA:CPU evaluates float64 ``atan2``,
# ``sin`` and ``cos`` an element at a time (17.6, 11.5 and 11.2 ns an element inside a kernel on
# this machine, jax 0.10.2, against 2.4 for ``exp`` and 2.6 for ``log``, which it vectorises);
# written with selects, products and divisions they vectorise like the rest of a fusion. Cephes'
# (S. L. Moshier's) approximations: the arctangent's rational function of degree 4/5 on
# [0, 0.66] (peak relative error 2.6e-18), sine and cosine's polynomials on [−π/4, π/4].
# float32 and other dtypes keep XLA's own functions.
_ATAN_P = (-8.750608600031904122785e-1, -1.615753718733365076637e1, -7.500855792314704667340e1,
           -1.228866684490136173410e2, -6.485021904942025371773e1)  # fmt: skip
_ATAN_Q = (2.485846490142306297962e1, 1.650270098316988542046e2, 4.328810604912902668951e2,
           4.853903996359136964868e2, 1.945506571482613964425e2)  # fmt: skip
#: π/4 in two parts: the nearest double (three trailing zero bits: j · it is exact for j ≤ 4) and
#: the rest (mpmath, 200 bits)
_QUARTER = (0.7853981633974483, 3.061616997868383e-17)
_SIN = (1.58962301576546568060e-10, -2.50507477628578072866e-8, 2.75573136213857245213e-6,
        -1.98412698295895385996e-4, 8.33333333332211858878e-3, -1.66666666666666307295e-1)  # fmt: skip
_COS = (-1.13585365213876817300e-11, 2.08757008419747316778e-9, -2.75573141792967388112e-7,
        2.48015872888517045348e-5, -1.38888888888730564116e-3, 4.16666666666665929218e-2)  # fmt: skip
#: π/2 in three parts, the first two of 24 and 26 significant bits: n · part is exact for n < 2²⁹
_HALF_PI = (1.57079625129699707031e0, 7.54978941586159635335e-8, 5.39030285815811905290e-15)


def _written_out(*xs) -> bool:
    return jnp.result_type(*xs) == jnp.float64


def _horner(z, coeffs):
    out = coeffs[0] * z + coeffs[1]
    for c in coeffs[2:]:
        out = out * z + c
    return out


@jax.custom_jvp
def atan2(y, x):
    """``jnp.arctan2(y, x)``, written out in float64 (within 1 ulp of the exact angle, as XLA's;
    the same values at zeros of either sign, where one argument is infinite and where both
    are; NaN where either is): with mn, mx = min, max(|x|, |y|), the angle is j π/4 ± atan(u)
    for a whole j from 0 to 4, u = mn / mx or, above tan(π/8), (mn − mx) / (mx + mn); j π/4 in
    two parts, so that the result takes one rounding after the arctangent's own. Selects of
    floats only (an integer octant, ``jnp.select`` or NaN tests kept XLA:CPU from vectorising
    it: 10.4 against 2.6 ns an element). Its derivative (x dy − y dx) / (x² + y²) (0 at the
    origin)."""
    if not _written_out(y, x):
        return jnp.arctan2(y, x)
    ay, ax = jnp.abs(y), jnp.abs(x)
    swap = ay > ax
    mx, mn = jnp.where(swap, ay, ax), jnp.where(swap, ax, ay)
    big = mn > 0.41421356237309503 * mx  # tan(π/8)
    same = (mn == mx) & (mx > 0)  # atan(1), both infinite too
    num, den = jnp.where(big, mn - mx, mn), jnp.where(big, mx + mn, mx)
    none = same | (mx == 0)  # u = 0
    u = jnp.where(none, 0.0, num / jnp.where(none, 1.0, den))
    z = u * u
    a = u + u * z * (_horner(z, _ATAN_P) / _horner(z, (1.0, *_ATAN_Q)))
    b = jnp.where(big | same, 1.0, 0.0)
    left = jnp.signbit(x)
    # θ = j π/4 + s a: j = b, 2 − b, 4 − b, 2 + b (the octants of x ≥ 0 and x < 0, |y| ≤ |x| or not)
    j = jnp.where(left, jnp.where(swap, 2.0 + b, 4.0 - b), jnp.where(swap, 2.0 - b, b))
    s = jnp.where(left != swap, -1.0, 1.0)
    return jnp.copysign(j * _QUARTER[0] + (j * _QUARTER[1] + s * a), y)


@atan2.defjvp
def _atan2_jvp(primals, tangents):
    (y, x), (dy, dx) = primals, tangents
    r2 = x * x + y * y
    d = (x * dy - y * dx) / jnp.where(r2 == 0, 1.0, r2)
    return atan2(y, x), jnp.where(r2 == 0, 0.0, d)


def sin_cos(t):
    """``(jnp.sin(t), jnp.cos(t))``, written out in float64: t − n π/2 (n the nearest whole
    number to 2t/π, π/2 in three parts) in [−π/4, π/4], its sine and cosine from their
    polynomials, swapped and signed by n mod 4. Within 1-2 ulp of XLA's for |t| < 2²⁹ π/2;
    beyond, n · π/2 rounds, by the order of t's own rounding. Differentiable (the same
    functions of t again)."""
    if not _written_out(t):
        return jnp.sin(t), jnp.cos(t)
    return _sin_cos(t)


@jax.custom_jvp
def _sin_cos(t):
    n = jnp.round(t * (2.0 / np.pi))
    r = ((t - n * _HALF_PI[0]) - n * _HALF_PI[1]) - n * _HALF_PI[2]
    z = r * r
    s = r + r * z * _horner(z, _SIN)
    c = 1.0 - 0.5 * z + z * z * _horner(z, _COS)
    q = n - 4.0 * jnp.floor(0.25 * n)  # n mod 4
    odd = (q == 1.0) | (q == 3.0)
    sin, cos = jnp.where(odd, c, s), jnp.where(odd, s, c)
    sin = jnp.where(q >= 2.0, -sin, sin)
    cos = jnp.where((q == 1.0) | (q == 2.0), -cos, cos)
    sin = jnp.where(t == 0, t, sin)  # sin(−0) = −0
    bad = ~jnp.isfinite(t)
    return jnp.where(bad, jnp.nan, sin), jnp.where(bad, jnp.nan, cos)


@_sin_cos.defjvp
def _sin_cos_jvp(primals, tangents):
    (t,), (dt,) = primals, tangents
    s, c = _sin_cos(t)
    return (s, c), (c * dt, -s * dt)


def sin(t):
    return sin_cos(t)[0]


def cos(t):
    return sin_cos(t)[1]


def sin_over_t(t2):
    return guarded(t2, lambda a: sin(jnp.sqrt(a)) * inv_sqrt(a), SIN_OVER_T)


def cos_sqrt(t2):
    return guarded(t2, lambda a: cos(jnp.sqrt(a)), COS)


def one_minus_cos_over_t2(t2):
    # 2 sin^2(t/2) / t^2 avoids the cancellation of 1 - cos t for moderate t.
    return guarded(t2, lambda a: 2.0 * sin(0.5 * jnp.sqrt(a)) ** 2 / a, ONE_MINUS_COS_OVER_T2)


def sinh_over_t(t2):
    return guarded(t2, lambda a: jnp.sinh(jnp.sqrt(a)) * inv_sqrt(a), SINH_OVER_T)


def cosh_sqrt(t2):
    return guarded(t2, lambda a: jnp.cosh(jnp.sqrt(a)), COSH)


def cosh_minus_one_over_t2(t2):
    return guarded(t2, lambda a: 2.0 * jnp.sinh(0.5 * jnp.sqrt(a)) ** 2 / a, COSH_MINUS_ONE_OVER_T2)


def safe_norm(v2):
    """sqrt of a squared norm with a zero (not NaN) gradient at 0."""
    zero = v2 <= 0
    return jnp.where(zero, jnp.zeros_like(v2), jnp.sqrt(jnp.where(zero, jnp.ones_like(v2), v2)))


#: last axes up to this long are summed term by term (``sum_last``)
UNROLLED_SUM = 4


def sum_last(a):
    """``jnp.sum(a, axis=-1)``, written out term by term where the last axis is short
    (≤ ``UNROLLED_SUM``: points and tangents of S² and S³, positions of ℝ³): elementwise
    additions fuse with the work around them into one XLA:CPU kernel, where a reduction over
    3 entries is a kernel of its own (under vmap every inner product of a segment test was
    one). Summed in the same order as the reduction."""
    k = a.shape[-1]
    if k > UNROLLED_SUM or k == 0:
        return jnp.sum(a, axis=-1)
    # one split and one squeeze rather than a slice and a squeeze per entry: the same kernel,
    # a shorter trace (every product of S² and S³ points goes through here)
    parts = jax.lax.split(a, (1,) * k, axis=a.ndim - 1)
    total = parts[0]
    for part in parts[1:]:
        total = total + part
    return jax.lax.squeeze(total, (a.ndim - 1,))


def once(tree):
    """``tree`` as it is, computed once where it is used many times: an optimisation barrier.

    XLA:CPU fuses an elementwise producer into each of its consumers and evaluates it again
    for every element the consumer writes: values that many entries of a small Hessian share
    (a window's derivatives in its inner products, whose chains hold the guarded ratios and
    their series) are then recomputed entry by entry. Behind ``jax.lax.optimization_barrier``
    they stay a kernel's output that the consumers read (the compiled program holds no
    barrier: XLA expands it before fusion, and the boundary remains). The values, and
    autodiff and vmap through them, are unchanged; the rounding may differ in the last bit
    (another fusion, another order of LLVM's contractions). Measured on the sphere windows'
    (F1, F2) (``Sphere.window_derivatives``): the Hessian contraction's kernel 278 -> 155
    instructions per entry, warm Newton solves of the paper's example and the passing one at
    N = 128 (whole-loop kernel) 15-28 % faster in one process against the code without it.
    Barriers on the windows' shared scalars, their gradient vectors, the inner products'
    gradients, the potentials' derivatives, the start and end terms, before the bands'
    assembly, and in the written-out factorisation measured nothing (several left the
    compiled program as it was)."""
    return jax.lax.optimization_barrier(tree)


def put(x, index, value, add=False):
    """``x.at[index].set(value)`` (``add``: ``.at[index].add(value)``) for a static ``index``
    of ints and step-1 slices, written as a pad and a select (a sum) against a static box.

    Why: under ``vmap`` an ``.at[]`` update with a static index becomes a scatter
    (``dynamic_update_slice``'s batching rule), and XLA:CPU's legacy kernel emitters, which
    rvplan compiles with (``rvplan._programs.CPU_OPTIONS``), expand every scatter into a while
    loop over its updates: kernels of their own at compile time, a loop at run time. A pad
    and a select fuse with the work around them. Entries outside the box are ``x``'s (an
    added −0.0 becomes +0.0)."""
    shape = x.shape
    index = index if isinstance(index, tuple) else (index,)
    index = index + (slice(None),) * (len(shape) - len(index))
    box, pads, ints = [], [], []
    for d, (ix, size) in enumerate(zip(index, shape)):
        if isinstance(ix, slice):
            start, stop, step = ix.indices(size)
            if step != 1:
                raise ValueError(f"put: only step-1 slices, got {ix}")
            stop = max(start, stop)
        else:
            start = int(ix) + (size if int(ix) < 0 else 0)
            if not 0 <= start < size:
                raise ValueError(f"put: index {ix} out of range for size {size}")
            stop = start + 1
            ints.append(d)
        box.append(stop - start)
        pads.append((start, size - stop))
    v = jnp.broadcast_to(jnp.asarray(value, x.dtype), [b for d, b in enumerate(box) if d not in ints])
    v = jax.lax.pad(jnp.expand_dims(v, ints) if ints else v, jnp.zeros((), x.dtype), [(lo, hi, 0) for lo, hi in pads])
    if add:
        return x + v
    inside = np.zeros(shape, bool)
    inside[tuple(slice(lo, size - hi) for (lo, hi), size in zip(pads, shape))] = True
    return jnp.where(inside, v, x)
