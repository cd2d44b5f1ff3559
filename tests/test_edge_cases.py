"""The numerically hard inputs: x = y, tiny separations, antipodes, rotations by π, float32."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

import rvplan as rv
from rvplan.manifolds.so3 import hat, rotation_exp, rotation_log

DTYPES = [jnp.float32, jnp.float64]


def all_finite(tree):
    return all(bool(jnp.all(jnp.isfinite(leaf))) for leaf in jax.tree.leaves(tree))


def angle_between(x, y):
    """Angle between two vectors in 50-digit decimal arithmetic (the exact reference)."""
    from decimal import Decimal, getcontext

    getcontext().prec = 50
    xd = [Decimal(float(a)) for a in np.asarray(x)]
    yd = [Decimal(float(a)) for a in np.asarray(y)]
    nx_, ny_ = sum(a * a for a in xd).sqrt(), sum(a * a for a in yd).sqrt()
    chord = sum((b / ny_ - a / nx_) ** 2 for a, b in zip(xd, yd)).sqrt()
    half = chord / 2  # 2 asin(c / 2) by its series: c is tiny here
    asin = half + half**3 / 6 + 3 * half**5 / 40 + 5 * half**7 / 112
    return float(2 * asin)


def sphere_point(dtype=jnp.float64):
    x = jnp.array([0.3, -0.5, 0.8, 0.1])
    return (x / jnp.linalg.norm(x)).astype(dtype)


# -- sphere -------------------------------------------------------------------------------


@pytest.mark.parametrize("sep", [1e-4, 1e-8, 1e-12, 1e-15])
def test_sphere_log_accurate_at_tiny_separations(sep):
    """|log_x y| matches a 50-digit reference to 1e-12 (pymanopt's arccos gives 2e-16 at 1e-8)."""
    M = rv.Sphere(3)
    x = sphere_point()
    y = M.exp(x, sep * M.tangent_basis(x)[0])
    exact = angle_between(x, y)
    assert exact == pytest.approx(sep, rel=1e-3)
    np.testing.assert_allclose(float(M.norm(x, M.log(x, y))), exact, rtol=1e-12)
    np.testing.assert_allclose(float(M.dist(x, y)), exact, rtol=1e-12)
    np.testing.assert_allclose(float(M.dist(y, x)), exact, rtol=1e-12)


@pytest.mark.parametrize("dtype", DTYPES)
def test_sphere_log_at_and_near_antipode(dtype):
    M = rv.Sphere(2)
    x = sphere_point()[:3] / jnp.linalg.norm(sphere_point()[:3])
    x = x.astype(dtype)
    v = M.log(x, -x)
    assert all_finite(v)
    np.testing.assert_allclose(float(M.norm(x, v)), np.pi, rtol=1e-6)
    assert bool(M.is_tangent(x, v, atol=1e-6))
    np.testing.assert_array_equal(np.asarray(M.log(x, -x)), np.asarray(v))  # deterministic
    np.testing.assert_allclose(np.asarray(M.exp(x, v)), -np.asarray(x), atol=1e-5 if dtype == jnp.float32 else 1e-12)
    # near the antipode the length is π − separation and the direction follows y
    for sep in [1e-3, 1e-6, 1e-9]:
        if dtype == jnp.float32 and sep < 1e-6:
            continue
        b = M.tangent_basis(x)
        y = M.exp(-x, sep * b[1])
        w = M.log(x, y)
        assert all_finite(w)
        np.testing.assert_allclose(float(M.norm(x, w)), np.pi - sep, rtol=1e-5 if dtype == jnp.float32 else 1e-9)
        np.testing.assert_allclose(np.asarray(M.exp(x, w)), np.asarray(y), atol=1e-5 if dtype == jnp.float32 else 1e-9)
    assert float(M.dist(x, -x)) == pytest.approx(np.pi, rel=1e-6)


@pytest.mark.parametrize(
    "name, dtype",
    [
        pytest.param(n, d, marks=pytest.mark.study) if n in ("so3", "product") and d == jnp.float32 else (n, d)
        for d in DTYPES
        for n in ["sphere", "so3", "hyperbolic", "se2", "product"]
    ],
)
def test_gradients_finite_at_edge_cases(name, dtype):
    """Reverse-mode gradients of dist, sqdist, log, exp, transport at x = y, 1e-12 apart, cut locus."""
    M = {
        "sphere": rv.Sphere(2),
        "so3": rv.SO3(),
        "hyperbolic": rv.Hyperbolic(2),
        "se2": rv.SE2(2.0, 0.5),
        "product": rv.Product([rv.Sphere(2), rv.SO3()]),
    }[name]
    x = M.random_point(jax.random.PRNGKey(0))
    x = jax.tree.map(lambda a: a.astype(dtype), x)
    b = M.tangent_basis(x)
    e0 = jax.tree.map(lambda a: a[0], b)
    others = [x, M.exp(x, jax.tree.map(lambda a: 1e-12 * a, e0)), M.exp(x, jax.tree.map(lambda a: 1e-6 * a, e0))]
    if name in ("sphere", "so3", "product"):  # cut locus: antipode / rotation by π
        others.append(M.exp(x, jax.tree.map(lambda a: np.pi * a, e0)))
        others.append(M.exp(x, jax.tree.map(lambda a: (np.pi - 1e-6) * a, e0)))
    scalar_fns = [
        lambda p, q: M.dist(p, q),
        lambda p, q: M.sqdist(p, q),
        lambda p, q: jnp.sum(jnp.stack([jnp.sum(a) for a in jax.tree.leaves(M.log(p, q))])),
        lambda p, q: jnp.sum(jnp.stack([jnp.sum(a) for a in jax.tree.leaves(M.transport(p, q, e0))])),
        lambda p, q: jnp.sum(jnp.stack([jnp.sum(a) for a in jax.tree.leaves(M.exp(p, M.log(p, q)))])),
    ]
    ys = jax.tree.map(lambda *a: jnp.stack(a), *others)
    for f in scalar_fns:
        value, grads = jax.jit(jax.vmap(jax.value_and_grad(f, argnums=(0, 1)), in_axes=(None, 0)))(x, ys)
        assert all_finite(value), f
        assert all_finite(grads), f
    # Hessian of the squared distance at x = y is the metric (2 g), needed by Newton
    hess = jax.jit(jax.hessian(lambda xi: M.sqdist(x, M.exp(x, M.from_coords(x, xi)))))(jnp.zeros(M.dim, dtype))
    np.testing.assert_allclose(np.asarray(hess), 2 * np.eye(M.dim), atol=1e-4 if dtype == jnp.float32 else 1e-10)
    # second derivatives of exp at v = 0 (the pull-back's Hessian) are finite
    far_hess = jax.jit(jax.hessian(lambda xi: M.sqdist(others[-1], M.exp(x, M.from_coords(x, xi)))))
    assert all_finite(far_hess(jnp.zeros(M.dim, dtype)))


@pytest.mark.parametrize("name", ["euclidean", "sphere", "so3", "hyperbolic", "se2"])
def test_float32_runs_without_nan(name):
    M = {
        "euclidean": rv.Euclidean(3),
        "sphere": rv.Sphere(2),
        "so3": rv.SO3(),
        "hyperbolic": rv.Hyperbolic(2),
        "se2": rv.SE2(),
    }[name]
    keys = jax.random.split(jax.random.PRNGKey(1), 64)
    x = jax.vmap(M.random_point)(keys).astype(jnp.float32)
    y = jax.vmap(M.random_point)(keys[::-1]).astype(jnp.float32)
    v = jax.vmap(M.log)(x, y)
    assert v.dtype == jnp.float32
    outs = [
        v,
        jax.vmap(M.exp)(x, v),
        jax.vmap(M.dist)(x, y),
        jax.vmap(M.dist)(x, x),
        jax.vmap(M.log)(x, x),
        jax.vmap(M.transport)(x, y, v),
        jax.vmap(M.tangent_basis)(x),
        jax.vmap(jax.grad(M.sqdist, argnums=1))(x, x),
        jax.vmap(jax.grad(M.sqdist, argnums=1))(x, y),
    ]
    for o in outs:
        assert o.dtype == jnp.float32
        assert all_finite(o)
    np.testing.assert_allclose(np.asarray(jax.vmap(M.exp)(x, v)), np.asarray(y), atol=2e-4)


# -- SO(3) --------------------------------------------------------------------------------


def test_so3_against_scipy():
    rng = np.random.default_rng(0)
    rotvecs = rng.normal(size=(200, 3))
    rotvecs *= (rng.uniform(0, np.pi, size=200) / np.linalg.norm(rotvecs, axis=1))[:, None]
    mats = Rotation.from_rotvec(rotvecs).as_matrix()
    ours = jax.vmap(rotation_exp)(jnp.asarray(rotvecs))
    np.testing.assert_allclose(np.asarray(ours), mats, atol=1e-13)
    back = jax.vmap(rotation_log)(jnp.asarray(mats))
    np.testing.assert_allclose(np.asarray(back), Rotation.from_matrix(mats).as_rotvec(), atol=1e-12)
    # the manifold's log is x · ω̂ with ω the rotation vector of xᵀy
    M = rv.SO3()
    x, y = jnp.asarray(mats[0]), jnp.asarray(mats[1])
    omega = Rotation.from_matrix(mats[0].T @ mats[1]).as_rotvec()
    np.testing.assert_allclose(np.asarray(M.log(x, y)), mats[0] @ np.asarray(hat(jnp.asarray(omega))), atol=1e-12)
    np.testing.assert_allclose(float(M.dist(x, y)), np.linalg.norm(omega), atol=1e-12)


@pytest.mark.parametrize("angle", [np.pi, np.pi - 1e-6, np.pi - 1e-9, np.pi - 1e-3, 1e-6, 1e-12, 0.0])
def test_so3_log_accurate_up_to_and_at_pi(angle):
    rng = np.random.default_rng(1)
    for _ in range(20):
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        r = Rotation.from_rotvec(angle * axis).as_matrix()
        w = np.asarray(rotation_log(jnp.asarray(r)))
        np.testing.assert_allclose(np.linalg.norm(w), angle, atol=1e-12)
        back = np.asarray(rotation_exp(jnp.asarray(w)))
        assert np.max(np.abs(back - r)) <= (1e-9 if angle > 3 else 1e-14)
        if angle < np.pi - 1e-7:  # unique minimiser: compare the vector itself
            np.testing.assert_allclose(w, angle * axis, atol=1e-9)
        assert all_finite(jax.grad(lambda m: jnp.sum(rotation_log(m)))(jnp.asarray(r)))


@pytest.mark.parametrize("dtype", DTYPES)
def test_so3_roundtrip_near_pi_both_precisions(dtype):
    M = rv.SO3()
    x = M.random_point(jax.random.PRNGKey(3)).astype(dtype)
    for angle in [np.pi, np.pi - 1e-6, np.pi - 1e-3]:
        v = angle * M.tangent_basis(x)[2]
        y = M.exp(x, v)
        v_back = M.log(x, y)
        assert all_finite(v_back)
        atol = 1e-3 if dtype == jnp.float32 else 1e-9
        np.testing.assert_allclose(np.asarray(M.exp(x, v_back)), np.asarray(y), atol=atol)
        np.testing.assert_allclose(float(M.norm(x, v_back)), angle, atol=atol)


# -- hyperbolic ---------------------------------------------------------------------------


def test_hyperbolic_distance_matches_closed_form():
    M = rv.Hyperbolic(2)
    keys = jax.random.split(jax.random.PRNGKey(5), 20)
    x = jax.vmap(M.random_point)(keys)
    y = jax.vmap(M.random_point)(keys[::-1])
    lorentz = -x[:, 0] * y[:, 0] + jnp.sum(x[:, 1:] * y[:, 1:], axis=1)
    np.testing.assert_allclose(
        np.asarray(jax.vmap(M.dist)(x, y)), np.arccosh(np.maximum(-np.asarray(lorentz), 1.0)), rtol=1e-9, atol=1e-7
    )
    sep = 1e-10
    p = x[0]
    q = M.exp(p, sep * M.tangent_basis(p)[0])
    np.testing.assert_allclose(float(M.dist(p, q)), sep, rtol=1e-5)
