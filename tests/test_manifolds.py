"""Property tests of every manifold: axioms, curvature identities, autodiff, batching."""

import decimal

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import rvplan as rv

MANIFOLDS = {
    "euclidean": rv.Euclidean(3),
    "sphere2": rv.Sphere(2),
    "sphere4": rv.Sphere(4),
    "so3": rv.SO3(),
    "se2": rv.SE2(mass=2.0, inertia=0.5),
    "hyperbolic": rv.Hyperbolic(3),
    "product": rv.Product([rv.Sphere(2), rv.SO3(), rv.Euclidean(2)]),
}
SECTIONAL = {"euclidean": 0.0, "sphere2": 1.0, "sphere4": 1.0, "so3": 0.25, "se2": 0.0, "hyperbolic": -1.0}
# Radius inside which log ∘ exp = id (injectivity radius, or a size where the maps stay
# well conditioned: hyperboloid coordinates grow like e^r).
RADIUS = {"euclidean": 5.0, "sphere2": 3.0, "sphere4": 3.0, "so3": 3.0, "se2": 5.0, "hyperbolic": 3.0, "product": 3.0}
BATCH_SHAPES = [(), (3,), (2, 3)]

seeds = st.integers(0, 2**31 - 1)
batches = st.sampled_from(BATCH_SHAPES)


def maxabs(a, b):
    return max(float(jnp.max(jnp.abs(u - v))) for u, v in zip(jax.tree.leaves(a), jax.tree.leaves(b)))


def batched(fn, shape):
    """vmap ``fn`` over leading axes ``shape`` of all its arguments."""
    for _ in shape:
        fn = jax.vmap(fn)
    return fn


_COMPILED = {}


def compiled(check, name, shape):
    """``jit(vmap^k(check(M)))``, built once per (check, manifold, batch shape)."""
    key = (check.__name__, name, shape)
    if key not in _COMPILED:
        _COMPILED[key] = jax.jit(batched(check(MANIFOLDS[name]), shape))
    return _COMPILED[key]


def tree_maxabs(a, b):
    """Traceable max |a − b| over all leaves."""
    return jnp.max(jnp.stack([jnp.max(jnp.abs(u - v)) for u, v in zip(jax.tree.leaves(a), jax.tree.leaves(b))]))


def sample(M, key, shape, n_points=2, n_tangents=0, radius=1.0):
    """Random points and tangent vectors (at the first point), batched over ``shape``."""
    size = int(np.prod(shape)) if shape else 1
    keys = jax.random.split(key, (n_points + n_tangents) * size).reshape(n_points + n_tangents, size, 2)
    pts = [jax.vmap(M.random_point)(k) for k in keys[:n_points]]
    tans = []
    for k in keys[n_points:]:
        v = jax.vmap(M.random_tangent)(k, pts[0])
        nrm = jax.vmap(M.norm)(pts[0], v)
        scale = radius * jax.random.uniform(k[0], (size,), minval=0.05, maxval=1.0) / nrm
        tans.append(jax.tree.map(lambda a: a * scale.reshape((-1,) + (1,) * (a.ndim - 1)), v))

    def reshape(t):
        return jax.tree.map(lambda a: a.reshape(tuple(shape) + a.shape[1:]), t)

    return [reshape(p) for p in pts], [reshape(t) for t in tans]


@pytest.mark.parametrize("name", sorted(MANIFOLDS))
@settings(max_examples=6)
@given(seed=seeds, shape=batches)
def test_exp_log_inverse(name, seed, shape):
    M = MANIFOLDS[name]
    (x, y), (v,) = sample(M, jax.random.PRNGKey(seed), shape, 2, 1, radius=RADIUS[name])
    y_back = compiled(exp_log, name, shape)(x, y)
    assert maxabs(y, y_back) < 1e-10
    v_back = compiled(log_exp, name, shape)(x, v)
    assert maxabs(v, v_back) < 1e-9


def exp_log(M):
    return lambda a, b: M.exp(a, M.log(a, b))


def log_exp(M):
    return lambda a, w: M.log(a, M.exp(a, w))


@pytest.mark.parametrize("name", sorted(MANIFOLDS))
@settings(max_examples=6)
@given(seed=seeds, shape=batches)
def test_dist_is_norm_of_log_and_symmetric(name, seed, shape):
    M = MANIFOLDS[name]
    (x, y), _ = sample(M, jax.random.PRNGKey(seed), shape)
    d, d_rev, nlog, sq = compiled(distances, name, shape)(x, y)
    np.testing.assert_allclose(d, nlog, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(d, d_rev, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(sq, d**2, rtol=1e-10, atol=1e-12)
    assert bool(jnp.all(d >= 0))


def distances(M):
    return lambda a, b: (M.dist(a, b), M.dist(b, a), M.norm(a, M.log(a, b)), M.sqdist(a, b))


@pytest.mark.parametrize("name", sorted(MANIFOLDS))
@settings(max_examples=6)
@given(seed=seeds, shape=batches)
def test_transport_is_isometry_onto_target_tangent_space(name, seed, shape):
    M = MANIFOLDS[name]
    (x, y), (u, v) = sample(M, jax.random.PRNGKey(seed), shape, 2, 2)

    d_inner, d_norm, t_err = compiled(transport_errors, name, shape)(x, y, u, v)
    assert float(jnp.max(jnp.abs(d_inner))) < 1e-10
    assert float(jnp.max(jnp.abs(d_norm))) < 1e-10
    assert float(jnp.max(t_err)) < 1e-10


def transport_errors(M):
    def check(a, b, p, q):
        tp, tq = M.transport(a, b, p), M.transport(a, b, q)
        return M.inner(a, p, q) - M.inner(b, tp, tq), M.norm(a, p) - M.norm(b, tp), tree_maxabs(tp, M.proj(b, tp))

    return check


@pytest.mark.parametrize("name", sorted(MANIFOLDS))
def test_transport_moves_geodesic_velocity_to_geodesic_velocity(name):
    """Transport of log_x y is −log_y x (the geodesic's own velocity is parallel)."""
    M = MANIFOLDS[name]
    for seed in range(5):
        (x, y), _ = sample(M, jax.random.PRNGKey(seed), ())
        v = M.transport(x, y, M.log(x, y))
        minus = jax.tree.map(lambda a: -a, M.log(y, x))
        assert maxabs(v, minus) < 1e-10


@pytest.mark.parametrize("name", sorted(MANIFOLDS))
@settings(max_examples=6)
@given(seed=seeds, shape=batches)
def test_proj_idempotent_and_tangent(name, seed, shape):
    M = MANIFOLDS[name]
    (x,), _ = sample(M, jax.random.PRNGKey(seed), shape, 1)
    w = jax.tree.map(lambda a: jax.random.normal(jax.random.PRNGKey(seed + 1), a.shape), x)
    p, pp, tangent = compiled(projections, name, shape)(x, w)
    assert maxabs(p, pp) < 1e-12
    assert bool(jnp.all(tangent))


def projections(M):
    def check(a, w):
        p = M.proj(a, w)
        return p, M.proj(a, p), M.is_tangent(a, p)

    return check


@pytest.mark.parametrize("name", sorted(MANIFOLDS))
@settings(max_examples=5)
@given(seed=seeds)
def test_tangent_basis_orthonormal(name, seed):
    M = MANIFOLDS[name]
    (x,), _ = sample(M, jax.random.PRNGKey(seed), (), 1)
    basis = M.tangent_basis(x)
    gram = jax.vmap(lambda a: jax.vmap(lambda b: M.inner(x, a, b))(basis))(basis)
    np.testing.assert_allclose(gram, np.eye(M.dim), atol=1e-12)
    assert bool(jnp.all(jax.vmap(lambda b: M.is_tangent(x, b))(basis)))
    # coordinates round-trip
    xi = jax.random.normal(jax.random.PRNGKey(seed + 7), (M.dim,))
    np.testing.assert_allclose(M.to_coords(x, M.from_coords(x, xi)), xi, atol=1e-12)


@pytest.mark.parametrize("name", sorted(MANIFOLDS))
@settings(max_examples=5)
@given(seed=seeds)
def test_curvature_identities(name, seed):
    M = MANIFOLDS[name]
    (x,), (u, v, w, z) = sample(M, jax.random.PRNGKey(seed), (), 1, 4)
    R = M.curvature
    neg = jax.tree.map(lambda a: -a, R(x, v, u, w))
    assert maxabs(R(x, u, v, w), neg) < 1e-12  # antisymmetry
    bianchi = jax.tree.map(lambda a, b, c: a + b + c, R(x, u, v, w), R(x, v, w, u), R(x, w, u, v))
    assert maxabs(bianchi, jax.tree.map(jnp.zeros_like, bianchi)) < 1e-12
    pair = M.inner(x, R(x, u, v, w), z) - M.inner(x, R(x, w, z, u), v)
    assert abs(float(pair)) < 1e-12
    assert M.is_tangent(x, R(x, u, v, w), atol=1e-12)


@pytest.mark.parametrize("name", sorted(SECTIONAL))
def test_sectional_curvature(name):
    M = MANIFOLDS[name]
    for seed in range(10):
        (x,), (u, v) = sample(M, jax.random.PRNGKey(seed), (), 1, 2)
        np.testing.assert_allclose(M.sectional_curvature(x, u, v), SECTIONAL[name], atol=1e-10)


def test_sectional_curvature_of_products_lies_between_factors():
    M = rv.Product([rv.Sphere(2), rv.Euclidean(1)])
    x = (jnp.array([0.0, 0.0, 1.0]), jnp.array([0.3]))
    on_sphere = (jnp.array([1.0, 0.0, 0.0]), jnp.array([0.0]))
    on_sphere2 = (jnp.array([0.0, 1.0, 0.0]), jnp.array([0.0]))
    mixed = (jnp.array([0.0, 0.0, 0.0]), jnp.array([1.0]))
    np.testing.assert_allclose(M.sectional_curvature(x, on_sphere, on_sphere2), 1.0)
    np.testing.assert_allclose(M.sectional_curvature(x, on_sphere, mixed), 0.0)


@pytest.mark.parametrize("name", sorted(MANIFOLDS))
@settings(max_examples=5)
@given(seed=seeds)
def test_egrad_to_rgrad_represents_the_differential(name, seed):
    """⟨rgrad f, v⟩ = d/dt f(exp(x, t v)) at t = 0, for f an ambient quadratic."""
    M = MANIFOLDS[name]
    (x,), (v,) = sample(M, jax.random.PRNGKey(seed), (), 1, 1)
    a = jax.tree.map(lambda p: jax.random.normal(jax.random.PRNGKey(seed + 3), p.shape), x)

    def f(p):
        return sum(jnp.sum(ai * pi) + 0.5 * jnp.sum(pi**2) for ai, pi in zip(jax.tree.leaves(a), jax.tree.leaves(p)))

    rgrad = M.egrad_to_rgrad(x, jax.grad(f)(x))
    along = jax.jvp(lambda t: f(M.exp(x, jax.tree.map(lambda q: t * q, v))), (0.0,), (1.0,))[1]
    np.testing.assert_allclose(M.inner(x, rgrad, v), along, rtol=1e-10, atol=1e-12)


@pytest.mark.parametrize("name", sorted(MANIFOLDS))
@settings(max_examples=5)
@given(seed=seeds)
def test_autodiff_matches_finite_differences(name, seed):
    """Directional derivatives of exp, log and sqdist by jvp against central differences."""
    M = MANIFOLDS[name]
    (x, y), (v, u) = sample(M, jax.random.PRNGKey(seed), (), 2, 2)

    def along(t):  # a smooth curve through y
        return M.exp(y, jax.tree.map(lambda q: t * q, u))

    def exp_t(t):
        return M.exp(x, jax.tree.map(lambda q, r: q + t * r, v, M.proj(x, u) if name != "product" else u))

    for fn in (lambda t: M.log(x, along(t)), lambda t: M.sqdist(x, along(t)), exp_t):
        jvp = jax.jvp(fn, (0.0,), (1.0,))[1]
        eps = 1e-6
        fd = jax.tree.map(lambda a, b: (a - b) / (2 * eps), fn(eps), fn(-eps))
        scale = max(1.0, max(float(jnp.max(jnp.abs(leaf))) for leaf in jax.tree.leaves(jvp)))
        assert maxabs(jvp, fd) < 1e-6 * scale


def test_jit_and_vmap_compile_once():
    traces = []
    M = rv.Sphere(2)

    @jax.jit
    def step(x, y):
        traces.append(1)
        return jax.vmap(M.log)(x, y)

    for seed in range(4):
        (x, y), _ = sample(M, jax.random.PRNGKey(seed), (5,))
        step(x, y)
    assert len(traces) == 1


def test_manifolds_are_static_hashable_and_comparable():
    assert rv.SE2(1.0, 2.0) == rv.SE2(1.0, 2.0)
    assert rv.SE2(1.0, 2.0) != rv.SE2(1.0, 3.0)
    assert hash(rv.Sphere(2)) == hash(rv.Sphere(2))
    assert rv.Product([rv.Sphere(2), rv.SO3()]) == rv.Product([rv.Sphere(2), rv.SO3()])
    assert jax.tree.leaves(rv.Sphere(2)) == []


@pytest.mark.parametrize(
    "make", [lambda: rv.Euclidean(0), lambda: rv.Sphere(0), lambda: rv.Hyperbolic(-1), lambda: rv.SE2(-1.0)]
)
def test_bad_parameters_raise(make):
    with pytest.raises(ValueError):
        make()


def test_belongs_rejects_wrong_points():
    assert not rv.Sphere(2).belongs(jnp.array([1.0, 1.0, 0.0]))
    assert not rv.Sphere(2).belongs(jnp.array([1.0, 0.0]))
    assert not rv.SO3().belongs(-jnp.eye(3))  # det = −1
    assert not rv.Hyperbolic(2).belongs(jnp.array([-1.0, 0.0, 0.0]))  # lower sheet
    assert not rv.Euclidean(2).belongs(jnp.array([jnp.nan, 0.0]))
    assert rv.Product([rv.Sphere(2), rv.Euclidean(1)]).belongs((jnp.array([0.0, 0.0, 1.0]), jnp.array([2.0])))


@pytest.mark.parametrize("name", ["sphere2", "sphere4", "euclidean", "se2"])
def test_closed_form_pair_distance_derivatives_match_autodiff(name):
    """``sqdist_derivatives`` (closed forms on flat spaces and spheres) against autodiff of
    the squared distance through the retraction, at distances that take every branch: the
    series near 0 (1e-7 … 1e-3), the exact formula, and close to the antipode."""
    M = MANIFOLDS[name]
    generic = jax.jit(lambda *a: rv.Manifold.sqdist_derivatives(M, *a))
    closed = jax.jit(M.sqdist_derivatives)
    key = jax.random.PRNGKey(7)
    for r in (0.0, 1e-7, 1e-5, 1e-3, 0.011, 0.3, 1.5, 3.1):
        key, k1, k2 = jax.random.split(key, 3)
        x = M.random_point(k1)
        v = M.random_tangent(k2, x)
        y = M.exp(x, r * v / M.norm(x, v))
        args = (x, M.tangent_basis(x), y, M.tangent_basis(y))
        (g, H), (g_ref, H_ref) = closed(*args), generic(*args)
        scale = 1.0 + float(jnp.max(jnp.abs(H_ref)))
        assert g.shape == (2, M.dim) and H.shape == (2, M.dim, 2, M.dim)
        log = M.log(x, y)
        assert abs(float(M.sqdist(x, y) - M.inner(x, log, log))) <= 1e-14 * (1.0 + r * r)
        assert maxabs(g, g_ref) <= 1e-12 * scale and maxabs(H, H_ref) <= 1e-11 * scale, (name, r)


def test_se2_collision_gap_derivatives_are_those_of_the_plane_distance():
    M = MANIFOLDS["se2"]
    col = rv.Collision(sigma=1.0, radius=0.2)
    x, y = jnp.array([0.3, -1.0, 2.0]), jnp.array([1.1, 0.4, -0.5])
    bx, by = M.tangent_basis(x), M.tangent_basis(y)

    def gap(z):
        a = M.retraction(x, jnp.tensordot(z[0], bx, axes=1))
        return col.gap(M, a, M.retraction(y, jnp.tensordot(z[1], by, axes=1)))

    g, H = col.gap_derivatives(M, x, bx, y, by)
    z = jnp.zeros((2, 3))
    assert maxabs(g, jax.grad(gap)(z)) <= 1e-14 and maxabs(H, jax.hessian(gap)(z)) <= 1e-14
    assert float(jnp.max(jnp.abs(g[:, 2]))) == 0.0  # the heading does not enter


@pytest.mark.parametrize("n", [2, 3, 5])
def test_the_antipodes_fallback_direction_is_the_projected_smallest_axis(n):
    # written out entry by entry up to S³ (sum_last's lengths), by argmin above: both must be
    # the unit tangent (e_k − x_k x)/|…| of the first smallest |x_k|, ties included
    M = rv.Sphere(n)
    X = np.array(jax.random.normal(jax.random.key(n), (64, n + 1)))
    X[0] = np.eye(n + 1)[0]  # ties among the zeros: the first one
    X[1] = 1.0  # all equal
    X[2, 1] = 0.0
    X /= np.linalg.norm(X, axis=-1, keepdims=True)
    got = np.asarray(jax.jit(jax.vmap(M._default_direction))(jnp.asarray(X)))
    k = np.argmin(np.abs(X), axis=-1)
    want = np.eye(n + 1)[k] - X[np.arange(len(X)), k][:, None] * X
    want /= np.linalg.norm(want, axis=-1, keepdims=True)
    np.testing.assert_allclose(got, want, atol=1e-15)
    np.testing.assert_allclose(np.sum(got * X, -1), 0.0, atol=1e-15)


def _ratios_to_50_digits(theta):
    """θ / sin θ, r' = −(1 − cos θ r) / sin²θ and r'' = (r + 3 cos θ r') / sin²θ at the float θ
    (|θ| ≤ 0.3), in 50-digit decimal arithmetic (sin and cos from their Taylor series): the
    exact forms without their float64 cancellation."""
    with decimal.localcontext() as ctx:
        ctx.prec = 50
        t = decimal.Decimal(float(theta))  # exact
        sin, cos, term_s, term_c = decimal.Decimal(0), decimal.Decimal(0), t, decimal.Decimal(1)
        for k in range(25):  # t^50 / 50! < 1e-90
            sin, cos = sin + term_s, cos + term_c
            term_s = -term_s * t * t / ((2 * k + 2) * (2 * k + 3))
            term_c = -term_c * t * t / ((2 * k + 1) * (2 * k + 2))
        r = t / sin
        d = -(1 - cos * r) / (sin * sin)
        return float(r), float(d), float((r + 3 * cos * d) / (sin * sin))


def test_sphere_window_ratios_series_agree_with_the_exact_forms():
    # θ / sin θ and its c-derivatives r', r'' (the windows' Hessian) from their series where
    # sin²θ < SHORT: the 4-term series to rounding at θ < 0.005 (its truncation ~1e-18 there),
    # the exact forms r' = −(1 − c r) / s, r'' = (r + 3 c r') / s evaluated to 50 digits
    # (``_ratios_to_50_digits``) for 0.1 ≤ θ < the switch, and both float64 forms on either
    # side of the switch (θ ≥ 0.19, where their cancellation is small: r's rounding δ grows to
    # ~3δ / s in r' and ~9δ / s² in r'', 1.1e-11 at θ = 0.1, 2e-12 at the switch).
    from rvplan.manifolds import sphere as sph

    def at(theta):
        return jnp.sin(theta) ** 2, jnp.cos(theta)

    small = jnp.asarray(np.geomspace(1e-8, 5e-3, 50))
    series = sph._short_ratios(*at(small))
    four = sph.Sphere._theta_over_sin(*at(small), series=False)  # the 4-term series there
    for a, b in zip(series, four):
        np.testing.assert_allclose(a, b, rtol=2e-15)
    switch = np.arcsin(np.sqrt(sph.SHORT)) * (1 - 1e-9)
    wide = np.linspace(0.1, switch, 50)
    reference = np.array([_ratios_to_50_digits(t) for t in wide]).T
    for a, b, tol in zip(sph._short_ratios(*at(jnp.asarray(wide))), reference, (1e-15, 1e-15, 2e-14)):
        np.testing.assert_allclose(a, b, rtol=tol)
    near_switch = jnp.asarray(np.linspace(0.19, switch, 20))
    exact = sph.Sphere._theta_over_sin(*at(near_switch), series=False)
    for a, b, tol in zip(sph._short_ratios(*at(near_switch)), exact, (1e-15, 1e-13, 1e-11)):
        np.testing.assert_allclose(a, b, rtol=tol)
    wide = jnp.asarray(wide)
    # the elementwise choice and the windows' array-wide branch give the same ratios
    both = jnp.concatenate([small, wide, jnp.asarray([0.3, 1.0, 2.5])])
    chosen = sph.Sphere._theta_over_sin(*at(both))
    M = rv.Sphere(2)
    x1 = jnp.array([0.0, 0.0, 1.0])
    X = jnp.stack(
        [
            jnp.stack([jnp.array([jnp.sin(t), 0.0, jnp.cos(t)]), x1, jnp.array([0.0, jnp.sin(t), jnp.cos(t)])])
            for t in both
        ]
    )
    for part in (slice(0, 100), slice(None)):  # all short (the series' branch), and not
        _, ratios = jax.jit(lambda X: M.window_scalars(0.1, 0.5, X))(X[part])
        for a, b in zip(ratios[:3], chosen):
            np.testing.assert_allclose(a, b[part], rtol=1e-15)
