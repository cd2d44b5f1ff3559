"""The written-out float64 functions of ``rvplan.manifolds._numerics`` (``atan2``, ``sin_cos``,
``inv_sqrt``): their accuracy against NumPy's (the C library's), their special values, their
derivatives, and that the sphere's maps compile without XLA's element-at-a-time float64 ops."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import rvplan as rv
from rvplan.manifolds import _numerics as nx


def _ulps(got, ref):
    """|got − ref| in units of the spacing of doubles at ref (the smallest one at 0)."""
    got, ref = np.asarray(got, np.float64), np.asarray(ref, np.float64)
    return np.abs(got - ref) / np.spacing(np.maximum(np.abs(ref), np.finfo(np.float64).tiny))


def _same(a, b):
    """Equal values with equal signs of zero, NaN where NaN."""
    a, b = np.asarray(a), np.asarray(b)
    return np.array_equal(a, b, equal_nan=True) and np.array_equal(np.signbit(a), np.signbit(b))


def test_atan2_is_within_an_ulp_or_two_of_the_c_librarys_in_every_octant():
    rng = np.random.default_rng(0)
    n = 40_000
    y = rng.normal(size=n) * 10.0 ** rng.uniform(-12, 12, n)
    x = rng.normal(size=n) * 10.0 ** rng.uniform(-12, 12, n)
    # the reductions' boundaries: |y| = |x| tan(π/8), |y| = |x|, and nearby
    t = np.tan(np.pi / 8)
    for r in (t, np.nextafter(t, 0), np.nextafter(t, 1), 1.0, np.nextafter(1.0, 0), np.nextafter(1.0, 2)):
        for sy in (1, -1):
            for sx in (1, -1):
                y, x = np.append(y, sy * r * 3.7), np.append(x, sx * 3.7)
                y, x = np.append(y, sx * 3.7), np.append(x, sy * r * 3.7)
    got = np.asarray(jax.jit(nx.atan2)(y, x))
    assert got.dtype == np.float64
    assert _ulps(got, np.arctan2(y, x)).max() <= 2.0


def test_atan2_special_values_are_the_c_librarys():
    z, inf = 0.0, np.inf
    y = [z, -z, z, -z, 1.0, -1.0, 1.0, -1.0, inf, -inf, inf, -inf, inf, 2.0, -2.0, z, np.nan, 1.0, 5e-324, 1e308]
    x = [z, z, -z, -z, z, -z, inf, -inf, inf, -inf, -inf, inf, 3.0, -inf, inf, 1.0, 1.0, np.nan, 1e308, 5e-324]
    y, x = np.array(y), np.array(x)
    assert _same(jax.jit(nx.atan2)(y, x), np.arctan2(y, x))


def test_atan2_derivatives_are_the_exact_ones_and_finite_at_the_origin():
    rng = np.random.default_rng(1)
    y, x = rng.normal(size=(2, 64))
    ours = jax.vmap(jax.grad(nx.atan2, argnums=(0, 1)))(y, x)
    xla = jax.vmap(jax.grad(jnp.arctan2, argnums=(0, 1)))(y, x)
    np.testing.assert_allclose(ours, xla, rtol=1e-14, atol=0)
    hess = jax.vmap(jax.hessian(nx.atan2, argnums=(0, 1)))(y, x)
    hess_xla = jax.vmap(jax.hessian(jnp.arctan2, argnums=(0, 1)))(y, x)
    np.testing.assert_allclose(np.asarray(hess), np.asarray(hess_xla), rtol=1e-12, atol=1e-14)
    assert np.all(np.asarray(jax.grad(nx.atan2, argnums=(0, 1))(0.0, 0.0)) == 0.0)


@pytest.mark.parametrize("scale", [1e-300, 1e-8, 1.0, 10.0, 1e4, 1e8])
def test_sin_cos_are_within_an_ulp_or_two_of_the_c_librarys(scale):
    rng = np.random.default_rng(2)
    t = rng.uniform(-1, 1, 20_000) * scale
    # around multiples of π/4 (the quadrants' and the polynomials' edges)
    k = np.arange(-64, 65) * (np.pi / 4)
    t = np.concatenate([t, k, np.nextafter(k, np.inf), np.nextafter(k, -np.inf)]) if scale == 10.0 else t
    s, c = map(np.asarray, jax.jit(nx.sin_cos)(t))
    # relative to the result's spacing, or to 1's where the result is near a zero (the
    # reduction's absolute error, as the C library's)
    for got, ref in ((s, np.sin(t)), (c, np.cos(t))):
        err = np.abs(got - ref) / np.maximum(np.spacing(np.abs(ref)), np.spacing(1.0) * (scale >= 1.0))
        assert err.max() <= 2.0, (scale, err.max())


def test_sin_cos_special_values_and_derivatives():
    t = jnp.array([0.0, -0.0, np.inf, -np.inf, np.nan])
    s, c = jax.jit(nx.sin_cos)(t)
    assert _same(s, np.array([0.0, -0.0, np.nan, np.nan, np.nan]))
    assert _same(c, np.array([1.0, 1.0, np.nan, np.nan, np.nan]))
    ts = jnp.linspace(-7.0, 7.0, 33)
    np.testing.assert_allclose(jax.vmap(jax.grad(nx.sin))(ts), np.cos(ts), rtol=0, atol=2e-16)
    np.testing.assert_allclose(jax.vmap(jax.hessian(nx.cos))(ts), -np.cos(ts), rtol=0, atol=2e-16)


def test_inv_sqrt_and_its_derivative():
    a = np.concatenate([10.0 ** np.linspace(-300, 300, 601), np.random.default_rng(3).uniform(0.1, 10, 1000)])
    got = np.asarray(jax.jit(nx.inv_sqrt)(a))
    assert _ulps(got, 1.0 / np.sqrt(a)).max() <= 2.0
    d = jax.vmap(jax.grad(nx.inv_sqrt))(jnp.asarray(a[-100:]))
    np.testing.assert_allclose(d, -0.5 * a[-100:] ** -1.5, rtol=4e-16)


def test_float32_keeps_xlas_functions():
    y, x = jnp.float32(0.3), jnp.float32(-0.7)
    assert nx.atan2(y, x).dtype == jnp.float32 and nx.atan2(y, x) == jnp.arctan2(y, x)
    s, c = nx.sin_cos(jnp.float32(2.0))
    assert s.dtype == jnp.float32 and s == jnp.sin(jnp.float32(2.0)) and c == jnp.cos(jnp.float32(2.0))


def test_the_spheres_maps_compile_without_elementwise_scalar_calls():
    """XLA:CPU evaluates float64 rsqrt, atan2, sine and cosine an element at a time (one call
    each: 5-18 ns against ~1 ns for a vectorised product); the sphere's exp, log, retraction,
    distance and its geodesic's velocity in the segment test are written without them (an
    ``x / sqrt(a)`` anywhere, which XLA rewrites into ``x * rsqrt(a)``, fails this)."""
    from rvplan.clearance import _velocity

    M = rv.Sphere(2)
    x = jnp.tile(jnp.array([0.0, 0.6, 0.8]), (16, 1))
    v = jnp.tile(jnp.array([0.3, 0.0, 0.0]), (16, 1))
    maps = {
        "exp": (jax.vmap(M.exp), (x, v)),
        "log": (jax.vmap(M.log), (x, x[::-1])),
        "retraction": (jax.vmap(M.retraction), (x, v)),
        "dist": (jax.vmap(M.dist), (x, x[::-1])),
        "velocity": (lambda x, v: _velocity(x, v, 0.5), (x, v)),
    }
    for name, (f, args) in maps.items():
        text = jax.jit(f).lower(*args).compile().as_text()
        for op in ("rsqrt(", "atan2(", "sine(", "cosine("):
            assert f" {op}" not in text, (name, op)
