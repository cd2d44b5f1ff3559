"""``rvplan.manifolds._numerics.inv_sqrt`` (1/√a as √a / a): its accuracy, its derivative, and that the
sphere's maps compile without XLA's element-at-a-time float64 ``rsqrt``."""

import jax
import jax.numpy as jnp
import numpy as np

import rvplan as rv
from rvplan.manifolds import _numerics as nx


def test_inv_sqrt_is_within_two_ulp_and_its_derivative_exact():
    a = np.concatenate([10.0 ** np.linspace(-300, 300, 601), np.random.default_rng(3).uniform(0.1, 10, 1000)])
    got = np.asarray(jax.jit(nx.inv_sqrt)(a))
    ref = 1.0 / np.sqrt(a)
    assert got.dtype == np.float64
    assert np.max(np.abs(got - ref) / np.spacing(ref)) <= 2.0
    b = jnp.asarray(a[-100:])
    np.testing.assert_allclose(jax.vmap(jax.grad(nx.inv_sqrt))(b), -0.5 * b**-1.5, rtol=4e-16)
    np.testing.assert_allclose(jax.vmap(jax.hessian(nx.inv_sqrt))(b), 0.75 * b**-2.5, rtol=1e-15)
    f32 = nx.inv_sqrt(jnp.float32(2.0))
    assert f32.dtype == jnp.float32 and np.isclose(f32, 2.0**-0.5, rtol=1e-7)


def test_the_spheres_maps_compile_without_rsqrt():
    """XLA rewrites every ``x / sqrt(a)`` into ``x * rsqrt(a)``, and XLA:CPU evaluates float64
    ``rsqrt`` an element at a time (5.3 ns against ~1): the sphere's exp, log, retraction and
    the cap's clearance derivatives and segment tests are written without it (``inv_sqrt``).
    Fails with an ``x / sqrt(a)`` in any of them (``Sphere.exp``'s renormalisation, tried)."""
    M = rv.Sphere(2)
    cap = rv.Cap(center=jnp.array([0.0, 0.0, 1.0]), radius=0.3, tau=1e-3)
    x = jnp.tile(jnp.array([0.0, 0.6, 0.8]), (16, 1))
    y = jnp.tile(jnp.array([0.6, 0.0, 0.8]), (16, 1))
    v = jnp.tile(jnp.array([0.3, 0.0, 0.0]), (16, 1))
    B = jax.vmap(M.tangent_basis)(x)

    def derivatives(x, B):
        D, T = M.retraction_derivatives(x, B)
        return cap.clearance_derivatives(M, x, B, D, T)

    maps = {
        "exp": (jax.vmap(M.exp), (x, v)),
        "log": (jax.vmap(M.log), (x, y)),
        "retraction": (jax.vmap(M.retraction), (x, v)),
        "cap derivatives": (jax.vmap(derivatives), (x, B)),
        "cap segments": (jax.vmap(lambda x, y: cap.segment_clear(M, x, y, 0.0)), (x, y)),
        "cap segment minimum": (jax.vmap(lambda x, y: cap.segment_minimum(M, x, y)), (x, y)),
    }
    for name, (f, args) in maps.items():
        assert " rsqrt(" not in jax.jit(f).lower(*args).compile().as_text(), name
