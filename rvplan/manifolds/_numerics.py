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
    divide by √a again). The sphere's maps and the cap's clearance use it: warm Newton solves
    of the paper's example and the passing one at N = 128 0.91-0.97× as long (four
    processes, one core, the whole setting; the small-loops setting even), and none of the
    solver's program's 26 ``rsqrt`` left in its loop. 0 gives NaN (0 / 0), not ∞.

    Tried and not kept: float64 ``atan2``, ``sin`` and ``cos``, which XLA:CPU also evaluates an
    element at a time (17.6, 11.5, 11.2 ns an element), written out (Cephes' rational
    arctangent and sine / cosine polynomials, selects of floats: 2.6 and 2.3 ns an element,
    within 1 ulp): warm solves a further 2-3 % faster (atan2 only outside the Hessian's sites:
    inside them XLA fused it into its consumers, the gradient + Hessian 1.10-1.18× slower),
    but the first ``rv.solve`` of the paper's example at N = 64 in a fresh process 14.6 → 19.5 s
    (medians of 9-10; sine and cosine alone +1 s): more instructions in every fusion that
    holds them, in every program."""
    return jnp.sqrt(a) / a


@inv_sqrt.defjvp
def _inv_sqrt_jvp(primals, tangents):
    (a,), (da,) = primals, tangents
    r = inv_sqrt(a)
    return r, (-0.5 * r / a) * da


def sin_over_t(t2):
    return guarded(t2, lambda a: jnp.sin(jnp.sqrt(a)) * inv_sqrt(a), SIN_OVER_T)


def cos_sqrt(t2):
    return guarded(t2, lambda a: jnp.cos(jnp.sqrt(a)), COS)


def one_minus_cos_over_t2(t2):
    # 2 sin^2(t/2) / t^2 avoids the cancellation of 1 - cos t for moderate t.
    return guarded(t2, lambda a: 2.0 * jnp.sin(0.5 * jnp.sqrt(a)) ** 2 / a, ONE_MINUS_COS_OVER_T2)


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
