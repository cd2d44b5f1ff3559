"""End sets and barrier potentials, unit by unit."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import rvplan as rv
from rvplan.potentials import c2_cutoff

SETS = [
    ("latitude", rv.Sphere(2), rv.Latitude(np.pi / 3)),
    ("levelset-sphere", rv.Sphere(2), rv.LevelSet(rv.Sphere(2), lambda x: x[0] + 0.5 * x[1] - 0.3)),
    ("circle-se2", rv.SE2(2.0, 0.5), rv.Circle(jnp.array([1.0, -1.0]), 2.0)),
    ("circle-r2", rv.Euclidean(2), rv.Circle(jnp.array([0.5, 0.0]), 1.5)),
    ("levelset-so3", rv.SO3(), rv.LevelSet(rv.SO3(), lambda R: R[2, 2] - 0.5)),
]


@pytest.mark.parametrize("name, M, S", SETS, ids=[s[0] for s in SETS])
def test_end_set_projection_tangents_and_retraction(name, M, S):
    for seed in range(3):
        x = M.random_point(jax.random.PRNGKey(seed))
        p = S.project(M, x, iterations=30)
        assert float(S.violation(M, p)) < 1e-10
        assert bool(M.belongs(p, atol=1e-10))
        B = S.tangent_basis(M, p)
        assert B.shape[0] == S.dim(M) == M.dim - 1
        gram = jax.vmap(lambda a: jax.vmap(lambda b: M.inner(p, a, b))(B))(B)
        np.testing.assert_allclose(gram, np.eye(S.dim(M)), atol=1e-10)
        # basis vectors are tangent to S: the constraint does not change to first order
        for b in B:
            d = jax.jvp(lambda t: S.constraint(M, M.exp(p, t * b)), (0.0,), (1.0,))[1]
            assert abs(float(jnp.sum(d))) < 1e-10
            np.testing.assert_allclose(np.asarray(S.tangent_proj(M, p, b)), np.asarray(b), atol=1e-10)
        # the normal is removed by the projector, and so is any non-tangent ambient part
        v = M.random_tangent(jax.random.PRNGKey(seed + 10), p)
        w = S.tangent_proj(M, p, v)
        coords = jax.vmap(lambda b: M.inner(p, b, w))(B)
        np.testing.assert_allclose(np.asarray(jnp.tensordot(coords, B, axes=1)), np.asarray(w), atol=1e-10)
        q = S.retract(M, p, 0.2 * jnp.ones(S.dim(M)))
        assert float(S.violation(M, q)) < 1e-10
        assert float(M.dist(p, q)) > 0.05


def test_closed_form_projections_match_the_generic_gauss_newton():
    M = rv.Sphere(2)
    lat = rv.Latitude(1.0)
    generic = rv.LevelSet(M, lambda x: x[2] - jnp.cos(1.0))
    for seed in range(4):
        x = M.random_point(jax.random.PRNGKey(seed))
        np.testing.assert_allclose(np.asarray(lat.project(M, x)), np.asarray(generic.project(M, x, 40)), atol=1e-9)


def test_levelset_on_the_wrong_manifold_is_refused():
    S = rv.LevelSet(rv.Sphere(2), lambda x: x[2])
    with pytest.raises(ValueError, match="end_set"):
        S.check_manifold(rv.Sphere(3))


def test_barriers_are_one_sided_with_finite_gradients():
    M = rv.Sphere(2)
    cap = rv.Cap(jnp.array([0.0, 0.0, 1.0]), np.pi / 4, tau=1.0)
    inside = jnp.array([0.0, jnp.sin(0.5), jnp.cos(0.5)])
    outside = jnp.array([0.0, jnp.sin(1.0), jnp.cos(1.0)])
    at_centre = jnp.array([0.0, 0.0, 1.0])
    assert float(cap.value(M, inside)) == np.inf
    assert float(cap.value(M, at_centre)) == np.inf
    # the paper's τ/(θ − r)² outside
    np.testing.assert_allclose(float(cap.value(M, outside)), 1.0 / (1.0 - np.pi / 4) ** 2, rtol=1e-12)
    for x in (inside, outside, at_centre):
        g = jax.grad(lambda p: cap.value(M, p))(x)
        assert bool(jnp.all(jnp.isfinite(g)))
    se2 = rv.SE2(2.0, 0.5)
    disk = rv.Disk(jnp.array([1.0, 0.0]), 0.5, tau=0.1, agent_radius=0.2)
    assert float(disk.value(se2, jnp.array([1.3, 0.0, 5.0]))) == np.inf
    # positions only: the angle does not matter
    a = disk.value(se2, jnp.array([2.0, 0.5, 0.0]))
    b = disk.value(se2, jnp.array([2.0, 0.5, 3.0]))
    np.testing.assert_allclose(float(a), float(b))
    np.testing.assert_allclose(float(a), 0.1 / (1.25 - 0.49), rtol=1e-12)
    ob = rv.Obstacle(barrier=lambda x: x[0] - 1.0, tau=0.5)
    assert float(ob.value(rv.Euclidean(2), jnp.array([0.5, 0.0]))) == np.inf
    np.testing.assert_allclose(float(ob.value(rv.Euclidean(2), jnp.array([3.0, 0.0]))), 0.25)


def test_collision_potential_paper_forms_and_gradient():
    """σ/(‖q_i − q_j‖² − 4d²) on SE(2): gradient −2σ(q_i − q_j)/(…)² (erratum 3), positions only."""
    se2 = rv.SE2(3.0, 0.7)
    col = rv.Collision(sigma=0.4, radius=0.1)
    x, y = jnp.array([0.0, 0.0, 1.0]), jnp.array([1.0, 0.5, -2.0])
    s = 1.25 - 0.04
    np.testing.assert_allclose(float(col.value(se2, x, y)), 0.4 / s, rtol=1e-12)
    g = jax.grad(lambda p: col.value(se2, p, y))(x)
    np.testing.assert_allclose(np.asarray(g[:2]), -2 * 0.4 * np.asarray(x[:2] - y[:2]) / s**2, rtol=1e-12)
    assert float(g[2]) == 0.0
    assert float(col.value(se2, x, jnp.array([0.1, 0.1, 0.0]))) == np.inf  # overlapping discs
    M = rv.Sphere(2)
    half = rv.Collision(sigma=0.5)  # paper's sphere example ½ / d², geodesic d
    p, q = jnp.array([1.0, 0.0, 0.0]), jnp.array([0.0, 1.0, 0.0])
    np.testing.assert_allclose(float(half.value(M, p, q)), 0.5 / (np.pi / 2) ** 2, rtol=1e-12)


def test_cutoff_potential_is_c2_and_zero_beyond_the_influence_distance():
    def f(s):
        return 0.5 / s

    rho0 = 2.0
    val = jax.vmap(lambda r: c2_cutoff(f, r, rho0))
    d1 = jax.vmap(jax.grad(lambda r: c2_cutoff(f, r, rho0)))
    d2 = jax.vmap(jax.grad(jax.grad(lambda r: c2_cutoff(f, r, rho0))))
    below, above = jnp.array([rho0 - 1e-7]), jnp.array([rho0 + 1e-7])
    for fn in (val, d1, d2):
        np.testing.assert_allclose(np.asarray(fn(below)), 0.0, atol=1e-5)
        np.testing.assert_allclose(np.asarray(fn(above)), 0.0, atol=0)
    assert float(val(jnp.array([0.5]))[0]) > 0.0
    M = rv.Sphere(2)
    col = rv.Collision(sigma=0.5, cutoff=1.0)
    far = (jnp.array([1.0, 0.0, 0.0]), jnp.array([0.0, 1.0, 0.0]))
    assert float(col.value(M, *far)) == 0.0
    near = (jnp.array([1.0, 0.0, 0.0]), jnp.array([jnp.cos(0.3), jnp.sin(0.3), 0.0]))
    assert 0.0 < float(col.value(M, *near)) < 0.5 / 0.09
