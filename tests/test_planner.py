"""The planner: exact solutions at O(h²), Hessian, boundary cases, Newton's rate, L-BFGS."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from exact import fitted_order, geodesic_problem, harmonic_problem, latitude_problem

import rvplan as rv
from rvplan import starts
from rvplan.energy import agent_start, agent_window, energy_of_path
from rvplan.examples import sphere_example
from rvplan.manifolds.base import LOWER
from rvplan.solvers import tangent as tg
from rvplan.solvers.linalg import banded_to_dense
from rvplan.starts import feasible_start, geodesic_start


def path_error(sol, exact):
    M = sol.problem.manifold
    return float(jnp.max(jax.vmap(M.dist)(sol.path[0], exact(sol.times))))


def measured_order(make, steps):
    errors = []
    for N in steps:
        prob, exact = make(N)
        sol = rv.solve(prob)
        assert sol.converged, (N, sol.status)
        errors.append(path_error(sol, exact))
    return fitted_order(steps, errors), errors


@pytest.mark.parametrize(
    "manifold",
    [
        rv.Sphere(2),
        pytest.param(rv.SO3(), marks=pytest.mark.study),
        rv.SE2(mass=2.0, inertia=0.3),
        pytest.param(rv.Hyperbolic(2), marks=pytest.mark.study),
        rv.Euclidean(3),
    ],
    ids=repr,
)
def test_reparametrised_geodesics_converge_at_second_order(manifold):
    # SO(3) at N = 12, 24, 48: the programs test_verify's SO(3) minimiser shares (compile time)
    steps = [12, 24, 48] if isinstance(manifold, rv.SO3) else [16, 32, 64]
    for kappa in (0.0, 2.0):
        order, errors = measured_order(lambda N, k=kappa: geodesic_problem(manifold, k, N), steps)
        assert abs(order - 2.0) < 0.3, (kappa, errors)


def test_latitude_circle_converges_at_second_order():
    """The π/4 latitude circle (κ = 0, V = 0) is a Riemannian cubic but not a geodesic."""
    order, errors = measured_order(latitude_problem, [16, 32, 64, 128])
    assert abs(order - 2.0) < 0.3, errors
    assert errors[-1] < 1e-5


@pytest.mark.study
def test_latitude_circle_held_by_a_height_potential():
    """Derived exact solution with a potential: any colatitude φ, κ > 0, V = c z."""
    order, errors = measured_order(
        lambda N: latitude_problem(N, phi=1.2, omega=2.0, T=1.5, kappa=0.5, with_potential=True), [16, 32, 64]
    )
    assert abs(order - 2.0) < 0.3, errors
    # without the potential the same data give a different curve
    prob, exact = latitude_problem(32, phi=1.2, omega=2.0, T=1.5, kappa=0.5, with_potential=False)
    assert path_error(rv.solve(prob), exact) > 1e-2


def test_harmonic_se2_converges_at_second_order():
    """Derived exact solution with a potential on SE(2): metric weights m, J in the gradient."""
    order, errors = measured_order(harmonic_problem, [16, 32, 64])
    assert abs(order - 2.0) < 0.3, errors


@pytest.mark.study  # moved out of the quick tier (its 8-minute aim)
def test_case_4_with_an_end_alone_converges_to_its_natural_cubic():
    """``end`` alone is case 4 with S = {end}: x(T) fixed, ẋ(T) free, and the natural condition
    D_tẋ(T) = 0. In ℝ² with κ = 0, V = 0 the minimiser is the cubic with x(0), ẋ(0), x(T) and
    ẍ(T) = 0: x = x0 + v0 t + a t² + b t³, a = −3 b T, b = (x0 + v0 T − p) / (2 T³)."""
    x0, v0, p, T = np.array([0.0, 0.0]), np.array([1.0, -0.5]), np.array([2.0, 1.0]), 2.0
    b = (x0 + v0 * T - p) / (2 * T**3)
    a = -3 * b * T

    def make(N):
        agent = rv.Agent(start=jnp.asarray(x0), start_velocity=jnp.asarray(v0), end=jnp.asarray(p))
        prob = rv.Problem(rv.Euclidean(2), [agent], horizon=T, steps=N)
        assert prob.case == 4
        return prob, lambda t: x0 + np.outer(t, v0) + np.outer(t**2, a) + np.outer(t**3, b)

    order, errors = measured_order(make, [16, 32, 64])
    assert abs(order - 2.0) < 0.3, errors
    sol = rv.solve(make(64)[0])
    np.testing.assert_allclose(np.asarray(sol.path[0, -1]), p, atol=1e-14)
    assert rv.residual(sol).boundary["end_acceleration"] < 1e-2


# -- structure of the Newton system -------------------------------------------------------


def two_agents_on_sphere(case, N=10, **options):
    M = rv.Sphere(2)
    agents = []
    for phi in (0.0, np.pi):
        x0 = jnp.array([np.sin(1.2) * np.cos(phi), np.sin(1.2) * np.sin(phi), np.cos(1.2)])
        v0 = 0.3 * M.proj(x0, jnp.array([-np.sin(phi), np.cos(phi), 0.0]))
        end = jnp.array(
            [np.sin(np.pi / 4) * np.cos(phi + 2.5), np.sin(np.pi / 4) * np.sin(phi + 2.5), np.cos(np.pi / 4)]
        )
        S = rv.Latitude(np.pi / 4)
        kw = {
            1: dict(end=end, end_set=S),
            2: dict(end=end, end_velocity=jnp.zeros(3)),
            3: dict(end_set=S),
            4: dict(end_set=S, free_end_velocity=True),
        }[case]
        agents.append(rv.Agent(start=x0, start_velocity=v0, **kw))
    return rv.Problem(
        M,
        agents,
        horizon=2.0,
        steps=N,
        kappa=0.5,
        obstacles=[rv.Cap(jnp.array([0.0, 0.0, 1.0]), 0.3, 0.01)],
        collision=rv.Collision(sigma=0.5),
        **options,
    )


@jax.jit
def _perturbed(prob, it, noise):
    fr = tg.frame(prob, it)
    return tg.retract(prob, it, fr, tg.used_mask(prob, fr, noise.dtype).reshape(noise.shape) * noise)


def perturbed_start(prob, seed=0, size=0.05, start=feasible_start):
    """``start``'s path (the feasible start's by default) moved by Gaussian noise of scale
    ``size`` in its free coordinates (one program: op by op its few dozen operations were
    each compiled, a third of a test's time)."""
    shape = (prob.steps + 1, prob.n_agents, prob.manifold.dim)
    return _perturbed(prob, start(prob), size * jax.random.normal(jax.random.PRNGKey(seed), shape))


@pytest.mark.parametrize("case", [1, pytest.param(3, marks=pytest.mark.study)])
def test_banded_hessian_matches_finite_differences_and_dense_autodiff(case):
    prob = two_agents_on_sphere(case, N=6)
    it = perturbed_start(prob, seed=case)
    fr = tg.frame(prob, it)
    g, bands, used = jax.jit(tg.gradient_and_hessian)(prob, it, fr)
    shape = (prob.steps + 1, prob.n_agents, prob.manifold.dim)

    def f(z):
        return tg.energy_at(prob, tg.retract(prob, it, fr, z.reshape(shape)))

    z0 = jnp.zeros(int(np.prod(shape)))
    u = np.asarray(used).ravel().astype(bool)
    H = np.asarray(banded_to_dense(*bands))[u][:, u]
    grad = jax.jit(jax.grad(f))
    np.testing.assert_allclose(np.asarray(g).ravel(), np.asarray(grad(z0)) * u, atol=1e-9)
    # central differences of the gradient, column by column (independent of the assembly)
    eps = 1e-6
    for j in np.flatnonzero(u):
        e = np.zeros(z0.shape)
        e[j] = eps
        fd = (np.asarray(grad(z0 + e)) - np.asarray(grad(z0 - e)))[u] / (2 * eps)
        np.testing.assert_allclose(H[:, list(np.flatnonzero(u)).index(j)], fd, atol=1e-5 * np.abs(H).max())
    if case == 3:  # the dense autodiff Hessian agrees to rounding
        H_dense = np.asarray(jax.jit(jax.hessian(f))(z0))[u][:, u]
        np.testing.assert_allclose(H, H_dense, atol=1e-9 * np.abs(H_dense).max())


def test_window_values_are_J_h_and_their_scalars_the_hessians():
    # The Newton trials are scored by ``window_values`` (the windows written out) and their
    # linearisation reuses its scalars (the windows', the nodes' clearances and pair
    # distances): J_h to rounding in every case, with a V(X, t), on SE(2), and with a segment
    # of exactly antipodal nodes (log's fallback direction); the same gradient and bands as
    # without the scalars, with caps and pairs on S² (also a moving cap and three agents) and
    # disks and pairs on SE(2).
    sphere = [two_agents_on_sphere(case, N=6) for case in (1, 2, 3, 4)]
    timed = two_agents_on_sphere(1, N=6, potential=lambda X, t: 0.2 * t * jnp.sum(X[:, 2]))
    from rvplan.examples import ring_example, se2_example

    plane = se2_example(steps=6)  # SE(2): a flat space with a weighted metric, disks
    # three agents (three pairs, a collision cut-off) beside a moving cap
    cap = rv.Cap(jnp.array([0.0, 0.0, 1.0]), 0.3, 0.01, velocity=jnp.array([0.2, 0.0, 0.0]))
    three = ring_example(n_agents=3, steps=6).replace(
        obstacles=[cap], collision=rv.Collision(sigma=0.01, radius=0.05, cutoff=1.0)
    )

    def checks(p, i, bands):  # one program per problem: J_h both ways, the bands with and without the scalars
        values, scalars = tg.window_values(p, i)
        if not bands:
            return values, tg.energy_at(p, i), scalars, None, None
        fr = tg.frame(p, i)
        plain = tg.gradient_and_hessian(p, i, fr)
        return values, tg.energy_at(p, i), scalars, tg.gradient_and_hessian(p, i, fr, scalars=scalars), plain

    checks = jax.jit(checks, static_argnums=2)
    # the bands: the end node fixed, on S (the windows' two forms), three agents, SE(2)
    banded = (sphere[0], sphere[2], three, plane)
    for k, prob in enumerate([*sphere, timed, plane, three]):
        # (the geodesic start where it is clear: the feasible start's search compiles a program
        # for each problem; SE(2)'s geodesics cross its disks)
        it = perturbed_start(prob, seed=k, size=0.02, start=feasible_start if prob is plane else geodesic_start)
        paths = [it.path]
        if isinstance(prob.manifold, rv.Sphere):  # node 3 of agent 0 at the antipode of node 2
            paths.append(it.path.at[0, 3].set(-it.path[0, 2]))
        for path in paths:
            J, J_h, scalars, with_scalars, plain = checks(prob, it._replace(path=path), any(prob is p for p in banded))
            assert np.isfinite(float(J_h))
            np.testing.assert_allclose(float(J), float(J_h), rtol=1e-13, err_msg=f"problem {k}")
            assert (scalars.nodes is None) == (prob is timed)  # a user V: autodiff, no node scalars
            if plain is not None:  # the same gradient and bands with and without the scalars
                scale = float(jnp.max(jnp.abs(plain[1][0])))
                for a, b in zip(jax.tree.leaves(with_scalars), jax.tree.leaves(plain)):
                    np.testing.assert_allclose(a, b, atol=1e-13 * scale, err_msg=f"problem {k}")


def _window_by_autodiff(M, h, kappa, X, B, free):
    """One window's gradient and Hessian by autodiff through the retraction and log."""

    def f(z):
        Y = [M.retraction(X[i], jnp.tensordot(free[i] * z[i], B[i], axes=1)) for i in range(3)]
        return agent_window(M, h, kappa, *Y)

    return tg.grad_and_hessian(f, jnp.zeros((3, M.dim)))


@pytest.mark.parametrize(
    "manifold",
    [rv.Sphere(2), pytest.param(rv.Sphere(3), marks=pytest.mark.study), rv.Euclidean(3), rv.SE2(mass=2.0, inertia=0.3)],
    ids=repr,
)
def test_closed_form_windows_and_start_agree_with_autodiff(manifold):
    # Node spacings in the series branch of θ/sin θ (1e-3), near its threshold, typical, and
    # wide (2.5 rad on the sphere); node 0 fixed (window 1) or free.
    M, rng = manifold, np.random.default_rng(7)
    h, kappa = 0.05, 0.7

    @jax.jit
    def both(X, B, free, v0):  # the closed forms and autodiff's, in one program for every spacing
        D, T = jax.vmap(M.retraction_derivatives)(X, B)
        D, T = D * free[:, None, None], T * free[:, None, None, None]

        def start(z):  # the start term a₀ (x₀ = X[0] fixed with a velocity v₀, x₁ = X[1] moving)
            x1 = M.retraction(X[1], jnp.tensordot(z, B[1], axes=1))
            return agent_start(M, h, X[0], v0, x1) + kappa / (2 * h) * M.sqdist(X[0], x1)

        return (
            M.window_derivatives(h, kappa, X, D, T),
            # the retraction's own second derivatives written out (T None, masked by free)
            M.window_derivatives(h, kappa, X, D, None, free),
            _window_by_autodiff(M, h, kappa, X, B, free),
            # the blocks below the diagonal only, as the Newton system reads them (``LOWER``)
            M.window_derivatives(h, kappa, X, D, T, lower=True)[1],
            M.window_derivatives(h, kappa, X, D, None, free, lower=True)[1],
            # (and the end window of a fixed end: the same form with a κ term)
            M.start_derivatives(h, X[0], v0, X[1], D[1], T[1], kappa),
            tg.grad_and_hessian(start, jnp.zeros(M.dim)),
        )

    for spacing in (1e-3, 1.2e-2, 0.3, 2.5):
        for fixed_start in (False, True):
            x1 = M.random_point(jax.random.PRNGKey(int(rng.integers(1 << 30))))
            X = [None, x1, None]
            for i in (0, 2):
                v = M.random_tangent(jax.random.PRNGKey(int(rng.integers(1 << 30))), x1)
                X[i] = M.exp(x1, spacing * v / M.norm(x1, v))
            X = jnp.stack(X)
            B = jax.vmap(M.tangent_basis)(X)
            free = jnp.array([0.0 if fixed_start else 1.0, 1.0, 1.0])
            v0 = 0.8 * M.random_tangent(jax.random.PRNGKey(int(rng.integers(1 << 30))), X[0])
            (g, H), (g_t, H_t), (g_ad, H_ad), L, L_t, (g_s, H_s), (g_s_ad, H_s_ad) = both(X, B, free, v0)
            scale = float(jnp.max(jnp.abs(H_ad)))
            lower_ad = jnp.stack([H_ad[i, :, j, :] for i, j in LOWER])
            np.testing.assert_allclose(L, lower_ad, atol=1e-10 * scale, err_msg=f"lower, {spacing}")
            np.testing.assert_allclose(L_t, lower_ad, atol=1e-10 * scale, err_msg=f"lower, T None, {spacing}")
            np.testing.assert_allclose(g, g_ad, atol=1e-10 * scale, err_msg=f"{spacing}")
            np.testing.assert_allclose(H, H_ad, atol=1e-10 * scale, err_msg=f"{spacing}")
            np.testing.assert_allclose(H, jnp.moveaxis(H, (0, 1), (2, 3)), atol=1e-12 * scale)
            np.testing.assert_allclose(g_t, g_ad, atol=1e-10 * scale, err_msg=f"T None, {spacing}")
            np.testing.assert_allclose(H_t, H_ad, atol=1e-10 * scale, err_msg=f"T None, {spacing}")
            scale = float(jnp.max(jnp.abs(H_s_ad)))
            np.testing.assert_allclose(g_s, g_s_ad, atol=1e-10 * scale, err_msg=f"start, {spacing}")
            np.testing.assert_allclose(H_s, H_s_ad, atol=1e-10 * scale, err_msg=f"start, {spacing}")


@pytest.mark.study  # moved out of the quick tier (its 8-minute aim)
def test_closed_form_windows_of_free_and_fixed_ends_agree_with_autodiff():
    # Every window of a problem as the Newton system forms it: an end node free on S (cases
    # 3, 4) enters through its projection's derivatives, a fixed end (cases 1, 2) with zeros.
    # On the plane the end set is a circle (its curvature is the only second derivative of a
    # node in a flat space). (The whole banded system is checked against dense autodiff in
    # test_banded_hessian_matches_finite_differences_and_dense_autodiff.)
    circle = rv.Circle(jnp.array([0.5, 0.5]), 1.0)

    def plane(**kw):
        agent = rv.Agent(start=jnp.array([-2.0, -1.0]), start_velocity=jnp.array([2.0, 1.5]), **kw)
        return rv.Problem(rv.Euclidean(2), [agent], horizon=2.0, steps=8, kappa=1.0)

    def iterate(prob, seed):  # nodes scattered about a line (no solve: small programs only)
        M, N = prob.manifold, prob.steps
        t = np.linspace(0.0, 1.0, N + 1)[:, None]
        rng = np.random.default_rng(seed)
        paths = []
        for i in range(prob.n_agents):
            x0 = np.asarray(prob.start[i])
            nodes = x0 + t * (np.roll(x0, 1) - x0) + 0.05 * rng.normal(size=(N + 1, x0.size))
            if isinstance(M, rv.Sphere):
                nodes /= np.linalg.norm(nodes, axis=-1, keepdims=True)
            nodes[0] = x0
            if prob.case in (1, 2):
                nodes[N] = np.asarray(prob.end[i])
            else:  # the end node on S
                nodes[N] = np.asarray(jax.tree.map(lambda a: a[i], prob.end_set).project(M, jnp.asarray(nodes[N])))
            paths.append(nodes)
        return tg.Iterate(jnp.asarray(np.stack(paths)), jnp.zeros_like(prob.start))

    problems = [two_agents_on_sphere(4, N=8), plane(end_set=circle), plane(end=jnp.array([1.5, 0.5]), end_set=circle)]
    # a fixed end with a nonzero end velocity (case 2): the whole system, end window included
    fixed = two_agents_on_sphere(2, N=8)
    fixed = fixed.replace(end_velocity=jax.vmap(fixed.manifold.proj)(fixed.end, jnp.array([[0.3, -0.2, 0.1]] * 2)))
    it = iterate(fixed, 9)
    fr = tg.frame(fixed, it)
    closed = jax.jit(tg.gradient_and_hessian)(fixed, it, fr)
    auto = jax.jit(lambda p, i, f: tg.gradient_and_hessian(p, i, f, closed_form=False))(fixed, it, fr)
    for a, b in zip(jax.tree.leaves(closed), jax.tree.leaves(auto)):
        np.testing.assert_allclose(a, b, atol=1e-12 * float(jnp.max(jnp.abs(auto[1][0]))), err_msg="case 2")
    for k, prob in enumerate(problems):
        it = iterate(prob, k)
        fr = tg.frame(prob, it)
        data = tg.window_data(prob, it, fr)
        closed = jax.jit(lambda *a, p=prob: tg._windows_closed_form(p, *a))(*data, fr)
        g_ad, H_ad = jax.jit(lambda *a, p=prob: tg._windows_autodiff(p, *a))(*data, fr)
        lower_ad = jnp.stack([H_ad[:, :, i, :, j, :] for i, j in LOWER], axis=2)  # as the closed form's
        scale = float(jnp.max(jnp.abs(H_ad)))
        for a, b in zip(closed, (g_ad, lower_ad)):
            np.testing.assert_allclose(a, b, atol=1e-12 * scale, err_msg=f"problem {k}")


def test_closed_form_node_potentials_agree_with_autodiff():
    # h V at a node as the Newton system forms it without a user potential: obstacles of each
    # kind (written out for Cap and Disk, autodiff for a general Obstacle), cut-offs, agent
    # radii, a collision power, three agents (three pairs), nodes near the barriers
    from rvplan.examples import se2_example

    se2 = se2_example(steps=8).replace(
        collision=rv.Collision(sigma=0.1, radius=0.15, power=2.0, cutoff=1.5),
        obstacles=(
            rv.Disk(jnp.array([-1.6, 0.55]), 0.6, tau=0.1, agent_radius=0.15, cutoff=0.4),
            rv.Disk(jnp.array([0.6, 0.1]), 0.4, tau=0.2, agent_radius=0.15),
            rv.Obstacle(0.05, barrier=lambda x: x[1] + 3.0 + 0.1 * jnp.sin(x[0] + x[2]), lipschitz=1.2),
        ),
    )
    sphere = two_agents_on_sphere(1, N=8).replace(
        obstacles=(
            rv.Cap(jnp.array([0.0, 0.0, 1.0]), 0.3, 0.01),
            rv.Cap(jnp.array([0.0, 0.6, 0.8]), 0.2, 0.1, cutoff=0.5),
        ),
        collision=rv.Collision(sigma=0.5, cutoff=1.0),
    )
    X_se2 = jnp.array([[-0.7, 0.6, 0.3], [0.2, 0.9, -1.0], [0.5, 0.75, 2.0]])  # a pair 0.34 apart
    X_s2 = jnp.array([[0.5, 0.0, 0.866], [0.55, 0.35, 0.76]])
    X_s2 = X_s2 / jnp.linalg.norm(X_s2, axis=-1, keepdims=True)

    @jax.jit
    def both(prob, X):  # V, its closed-form and its autodiff derivatives, in one program
        B = jax.vmap(prob.manifold.tangent_basis)(X)
        z = jnp.zeros((X.shape[0], prob.manifold.dim), X.dtype)
        autodiff = tg.grad_and_hessian(lambda z: tg._node_potential_z(prob, z, X, B), z)
        return tg._node_potential_z(prob, z, X, B), tg._potential_derivatives(prob, X, B), autodiff

    for prob, X in ((se2, X_se2), (sphere, X_s2)):
        V, (g, H), (g_ad, H_ad) = both(prob, X)
        assert 0 < float(V) < np.inf  # feasible, barriers active
        assert float(jnp.max(jnp.abs(H_ad))) > 0 and np.all(np.isfinite(np.asarray(H_ad)))
        scale = float(jnp.max(jnp.abs(H_ad)))
        np.testing.assert_allclose(g, g_ad, atol=1e-11 * scale)
        np.testing.assert_allclose(H, H_ad, atol=1e-11 * scale)


@pytest.mark.parametrize("case", [pytest.param(c, marks=pytest.mark.study) if c != 2 else c for c in (1, 2, 3, 4)])
def test_boundary_cases_hold_and_energy_is_stationary_in_free_end_data(case):
    prob = two_agents_on_sphere(case)
    sol = rv.solve(prob)
    assert sol.converged, sol.status
    M, S = prob.manifold, rv.Latitude(np.pi / 4)
    x_end = sol.path[:, -1]
    if case in (1, 3, 4):
        for i in range(2):
            assert float(S.violation(M, x_end[i])) < 1e-12
    if case in (1, 2):
        np.testing.assert_allclose(np.asarray(x_end), np.asarray(prob.end), atol=1e-14)
    if case in (1, 3):  # v_N ∈ T S
        for i in range(2):
            v = sol.end_velocity[i]
            np.testing.assert_allclose(np.asarray(S.tangent_proj(M, x_end[i], v)), np.asarray(v), atol=1e-12)
    if case == 2:
        np.testing.assert_allclose(np.asarray(sol.end_velocity), 0.0)
    # stationarity of J_h along the free end data, by central differences of rv.energy
    J0 = float(rv.energy(prob, sol.path, sol.end_velocity))
    assert J0 == pytest.approx(float(sol.energy), rel=1e-12)
    eps = 1e-5
    for i in range(2):
        b = S.tangent_basis(M, x_end[i])[0]
        if case in (3, 4):  # move the end node along S
            plus = sol.path.at[i, -1].set(S.retract(M, x_end[i], jnp.array([eps])))
            minus = sol.path.at[i, -1].set(S.retract(M, x_end[i], jnp.array([-eps])))
            vp = sol.end_velocity.at[i].set(S.tangent_proj(M, plus[i, -1], sol.end_velocity[i]))
            vm = sol.end_velocity.at[i].set(S.tangent_proj(M, minus[i, -1], sol.end_velocity[i]))
            dJ = (float(rv.energy(prob, plus, vp)) - float(rv.energy(prob, minus, vm))) / (2 * eps)
            assert abs(dJ) < 1e-6, dJ
        if case in (1, 3):  # move the end velocity within T S
            vp = sol.end_velocity.at[i].add(eps * b)
            vm = sol.end_velocity.at[i].add(-eps * b)
            dJ = (float(rv.energy(prob, sol.path, vp)) - float(rv.energy(prob, sol.path, vm))) / (2 * eps)
            assert abs(dJ) < 1e-6, dJ


def test_newton_converges_quadratically():
    prob = two_agents_on_sphere(2)
    sol = rv.solve(prob, init=perturbed_start(prob, size=0.1).path, tol=1e-12)
    assert sol.converged
    g = sol.history[:, 1]
    g = g[np.isfinite(g)]
    # last iterations in the quadratic regime: log g_{k+1} ≈ 2 log g_k + c
    tail = g[(g < 1.0) & (g > 1e-11)]  # below 1e-11: the rounding floor
    assert len(tail) >= 3, g
    rates = np.log(tail[2:] / tail[1:-1]) / np.log(tail[1:-1] / tail[:-2])
    # every ratio of the quadratic tail, not just the last: superlinear throughout, ≈ 2 at the end
    assert np.all(rates > 1.3) and rates[-1] > 1.8, (g, rates)


def _banded_runs(monkeypatch, prob, init, variants):
    """``rv.solve(method="newton-banded")`` once per variant (a callable patching the solver
    through ``monkeypatch``, traced afresh), with the loop's turns counted."""
    from rvplan import _programs
    from rvplan.solvers import newton as nw

    turns = [0]
    step = nw._step

    def counted(*args):
        jax.debug.callback(lambda: turns.__setitem__(0, turns[0] + 1))
        return step(*args)

    monkeypatch.setattr(nw, "_step", counted)
    monkeypatch.setenv("RVPLAN_CACHE", "0")  # neither read nor store the programs traced here
    runs = []
    try:
        for patch in variants:
            with monkeypatch.context() as m:
                patch(m, nw)
                _programs.clear()
                turns[0] = 0
                sol = rv.solve(prob, init=init, method="newton-banded")
                jax.effects_barrier()
                runs.append((sol, turns[0]))
    finally:
        _programs.clear()
    return runs


@pytest.mark.study  # moved out of the quick tier (its 8-minute aim)
def test_newton_steps_far_longer_than_the_last_accepted_are_not_tried_and_no_iterate_changes(monkeypatch):
    # From the passing agents' latitude circles (here with a weaker cap, τ = 1e-4) the pure
    # Newton step, tried first at every new iterate, can be far longer than the damped step
    # accepted before it, and is rejected (rho < 0): one LONG_NEWTON times longer than the last
    # accepted step is not tried, the damped step is solved in its turn instead. The same
    # iterates in fewer turns (loop turns counted; 18 against 21).
    from rvplan.examples import latitude_start, passing_example

    prob = passing_example(steps=128, tau=1e-4)
    (skip, t_skip), (every, t_every) = _banded_runs(
        monkeypatch,
        prob,
        latitude_start(prob),
        (lambda m, nw: None, lambda m, nw: m.setattr(nw, "LONG_NEWTON", np.inf)),
    )
    assert skip.converged and every.converged and skip.iterations == every.iterations
    np.testing.assert_allclose(np.asarray(skip.history), np.asarray(every.history), rtol=1e-9)
    np.testing.assert_allclose(np.asarray(skip.path), np.asarray(every.path), atol=1e-12)
    assert t_skip < t_every, (t_skip, t_every)


@pytest.mark.study  # moved out of the quick tier (its 8-minute aim)
def test_damping_restarts_at_the_curvature_along_the_rejected_newton_step(monkeypatch):
    # From the passing agents' latitude circles the first pure Newton step after the big first
    # one is rejected at λ = 0; a fixed restart (1e-4 of the mean Hessian diagonal, dominated by
    # the kinetic terms' 1/h³) damped the next steps to 1/200 of its length, and λ then fell
    # only ×3 per iteration (N = 64: 11 iterations; 13 at N = 128); restarting at the curvature
    # ‖g‖/‖p‖ along the rejected step reaches the same minimiser in 9.
    from rvplan.examples import latitude_start, passing_example
    from rvplan.solvers import newton as nw

    prob = passing_example(steps=64)
    (new, t_new), (fixed, t_fixed) = _banded_runs(
        monkeypatch,
        prob,
        latitude_start(prob),
        (lambda m, nw: None, lambda m, nw: m.setattr(nw, "_restart", lambda g, pp, ok, scale: nw.LAM_FLOOR)),
    )
    assert new.converged and fixed.converged, (new.status, fixed.status)
    assert new.iterations <= fixed.iterations - 2 and t_new < t_fixed, (new.iterations, fixed.iterations)
    assert float(new.energy) == pytest.approx(float(fixed.energy), rel=1e-12)
    np.testing.assert_allclose(np.asarray(new.path), np.asarray(fixed.path), atol=1e-7)
    # the rule itself: ‖g‖/‖p‖ in units of s below the floor, the floor otherwise (no step: a
    # failed factorisation; a non-finite or large ratio)
    g, pp, s = jnp.array([3.0, 4.0]), jnp.asarray(0.25), jnp.asarray(1e6)
    assert float(nw._restart(g, pp, jnp.asarray(True), s)) == pytest.approx(1e-5)
    assert float(nw._restart(g, pp, jnp.asarray(False), s)) == nw.LAM_FLOOR
    assert float(nw._restart(g, jnp.asarray(0.0), jnp.asarray(True), s)) == nw.LAM_FLOOR
    assert float(nw._restart(g, pp, jnp.asarray(True), jnp.asarray(1.0))) == nw.LAM_FLOOR
    assert float(nw._restart(0 * g, pp, jnp.asarray(True), jnp.asarray(0.0))) == nw.LAM_FLOOR  # 0/0


def test_a_failed_newton_factorisation_at_zero_damping_is_followed_by_the_damped_step_in_its_turn():
    # The paper's example's detour start has an indefinite Hessian: the pure Newton step's
    # factorisation fails at λ = 0. That turn used to end as a rejected iteration (a zero step
    # in the history) that only set λ to the floor; the damped step (on the ladder of RUNGS up to
    # the floor) is now solved and tried in the same turn: every recorded iteration moves, and the
    # start's energy falls at once.
    from rvplan.examples import sphere_example

    prob = sphere_example(steps=64)
    sol = rv.solve(prob, init=feasible_start(prob).path, method="newton-banded")
    assert sol.converged, sol.status
    h = np.asarray(sol.history)[: sol.iterations + 1]
    assert np.all(h[1:, 2] > 0), h[:, 2]  # no iteration without a step
    assert h[1, 0] < 0.5 * h[0, 0], h[:2, 0]


@pytest.mark.study  # moved out of the quick tier (its 8-minute aim)
def test_where_the_newton_factorisation_fails_at_zero_damping_the_least_rung_that_factorises_is_taken(monkeypatch):
    # The paper's example's detour start: H's least eigenvalue is −1.3e-7 of the mean diagonal s at
    # N = 256, the floor 1e-4 (which the damped step there used to get) overshoots it 800 times,
    # and λ then falls ×3 per iteration from there. The ladder 1e-7 … 1e-4 takes the least rung that
    # factorises: the same minimiser in fewer iterations (9 against 12).
    from rvplan.examples import sphere_example

    prob = sphere_example(steps=256)
    (ladder, t_ladder), (floor, t_floor) = _banded_runs(
        monkeypatch, prob, feasible_start(prob).path, (lambda m, nw: None, lambda m, nw: m.setattr(nw, "RUNGS", 1))
    )
    assert ladder.converged and floor.converged, (ladder.status, floor.status)
    assert ladder.iterations <= floor.iterations - 2 and t_ladder < t_floor, (ladder.iterations, floor.iterations)
    assert float(ladder.energy) == pytest.approx(float(floor.energy), rel=1e-12)
    np.testing.assert_allclose(np.asarray(ladder.path), np.asarray(floor.path), atol=1e-7)


@pytest.mark.study  # moved out of the quick tier (its 8-minute aim)
def test_damping_near_an_indefinite_hessian_rises_by_nielsens_factor_not_to_the_floor():
    # The paper's example with T = 2: its Hessian turns indefinite along the way, and each damped
    # factorisation that failed there threw λ s from just below the definiteness bound (~1e-2) to
    # the floor's 1.6e2; ten accepted steps of ×3 decrease later it failed again: 200 iterations
    # (max_iter) at J_h 28.2148 with the gradient measure 1.4e-3. Raised by Nielsen's factor, the
    # solve converges (the last Newton step's factorisation succeeds: a strict local minimum).
    from rvplan.examples import sphere_example

    prob = sphere_example(steps=128, horizon=2.0)
    sol = rv.solve(prob, init=feasible_start(prob).path, method="newton-banded")
    assert sol.converged, (sol.status, sol.iterations, float(sol.grad_norm))
    assert sol.iterations < 120 and float(sol.energy) < 28.2147, (sol.iterations, float(sol.energy))
    assert float(sol.grad_norm) < 1e-6


def test_newton_and_lbfgs_reach_the_same_minimiser():
    prob, _ = latitude_problem(16, phi=1.0, with_potential=True)
    newton = rv.solve(prob)
    # a line search sees only J_h, known to ~1e-15: gradients below ~1e-5 are out of its reach
    lbfgs = rv.solve(prob, method="lbfgs", tol=3e-5, max_iter=5000)
    assert newton.converged and lbfgs.converged, (newton.status, lbfgs.status)
    assert lbfgs.iterations > 5 * newton.iterations
    np.testing.assert_allclose(np.asarray(lbfgs.path), np.asarray(newton.path), atol=1e-6)
    assert float(lbfgs.energy) == pytest.approx(float(newton.energy), rel=1e-10)


def test_new_values_of_the_same_structure_do_not_recompile():
    from rvplan import _programs

    prob_a, _ = latitude_problem(16)
    first = rv.solve(prob_a)
    built = _programs.compiles()
    for omega in (1.0, 0.7):
        prob_b, _ = latitude_problem(16, omega=omega)
        again = rv.solve(prob_b)
        assert again.compile_time == 0.0
        assert again.converged
    assert _programs.compiles() == built  # no program of any kind (start, solver, certificate) rebuilt
    assert first.converged


def test_infeasible_geodesic_start_is_bent_around_the_obstacle():
    """Both agents' geodesics run through the north pole (inside the cap) at the same time."""
    M = rv.Sphere(2)
    agents = []
    for phi in (0.0, np.pi / 2):
        x0 = jnp.array([np.sin(1.0) * np.cos(phi), np.sin(1.0) * np.sin(phi), np.cos(1.0)])
        xT = jnp.array([-x0[0], -x0[1], x0[2]])
        agents.append(rv.Agent(start=x0, start_velocity=jnp.zeros(3), end=xT, end_velocity=jnp.zeros(3)))
    prob = rv.Problem(
        M,
        agents,
        horizon=1.0,
        steps=16,
        obstacles=[rv.Cap(jnp.array([0.0, 0.0, 1.0]), 0.3, 0.01)],
        collision=rv.Collision(0.5),
    )
    sol = rv.solve(prob)
    assert sol.converged
    theta = jnp.arccos(jnp.clip(sol.path[..., 2], -1, 1))
    assert float(jnp.min(theta)) > 0.3


def test_the_start_search_tests_segments_in_order_of_energy_and_finds_the_lowest_clear_one():
    """``feasible_start`` scores its candidates with ``_scores(best=True)``: the first (the
    geodesic start) tested, then J_h at every candidate's nodes and the segments tested in
    ascending order of it until one is clear. Against scoring every candidate
    on the paper's detours (``_candidates(always=True)``: each detour's J_h where it is
    clear), rearranged so that the lowest at the nodes is not clear (the agents
    pass too close between nodes) and the first clear one by index is not the lowest clear."""
    prob = sphere_example(steps=16)
    it, ok, (paths, v_ends, J) = starts._candidates(prob, always=True)
    nodes = np.asarray(jax.jit(jax.vmap(lambda x, v: energy_of_path(prob, x, v)))(paths, v_ends))
    J = np.asarray(J)
    assert not bool(ok)
    unclear = np.flatnonzero(np.isfinite(nodes) & ~np.isfinite(J))
    assert len(unclear) > 0
    lowest_unclear = nodes[unclear].min()
    clear = [i for i in np.flatnonzero(np.isfinite(J)) if nodes[i] > lowest_unclear]
    clear = sorted(clear, key=lambda i: -nodes[i])  # the first clear one by index is the highest
    assert len(clear) >= 2 and nodes[clear[0]] > nodes[clear[-1]]
    picked = [int(i) for i in [*clear, *unclear, *np.flatnonzero(~np.isfinite(nodes))[:3]]]
    cand_paths = jnp.concatenate([it.path[None], paths[np.asarray(picked)]])
    cand_v = jnp.concatenate([it.v_end[None], v_ends[np.asarray(picked)]])
    every = np.concatenate([[np.inf], J[np.asarray(picked)]])  # every candidate scored (the geodesic: not clear)
    best = np.asarray(jax.jit(lambda p, x, v: starts._scores(p, x, v, best=True))(prob, cand_paths, cand_v))
    assert np.isinf(every[0]) and np.isfinite(every).sum() == len(clear)
    k = int(np.argmin(every))
    assert k == len(clear)  # the lowest clear, the last of them in the list
    assert np.isfinite(best[k]) and abs(best[k] - every[k]) <= 1e-13 * every[k]  # (another program)
    assert np.isinf(np.delete(best, k)).all()
    # (another program: the same candidate to rounding)
    np.testing.assert_allclose(feasible_start(prob).path, paths[int(np.argmin(J))], rtol=0, atol=1e-14)


def test_se2_bodies_around_disks_to_a_circle():
    """Paper's SE(2) setting: two bodies, disk obstacles on the straight path, end on S¹ × circle."""
    M = rv.SE2(mass=2.0, inertia=0.5)
    S = rv.Circle(jnp.array([0.0, 0.0]), 1.0)
    agents = [
        rv.Agent(start=jnp.array([-3.0, 0.3, 0.0]), start_velocity=jnp.array([1.0, 0.0, 0.0]), end_set=S),
        rv.Agent(start=jnp.array([3.0, -0.3, 0.0]), start_velocity=jnp.array([-1.0, 0.0, 0.0]), end_set=S),
    ]
    disks = [
        rv.Disk(jnp.array([-1.8, 0.2]), 0.3, tau=0.05, agent_radius=0.1),
        rv.Disk(jnp.array([1.8, -0.2]), 0.3, tau=0.05, agent_radius=0.1),
    ]
    prob = rv.Problem(
        M, agents, horizon=3.0, steps=24, kappa=0.2, obstacles=disks, collision=rv.Collision(sigma=0.1, radius=0.1)
    )
    sol = rv.solve(prob)
    assert sol.converged, sol.status
    for i in range(2):
        assert float(S.violation(M, sol.path[i, -1])) < 1e-12
        for d in disks:
            assert float(jnp.min(jax.vmap(lambda x, d=d: d.clearance(M, x))(sol.path[i]))) > 0
    gap = jax.vmap(lambda a, b: prob.collision.gap(M, a, b))(sol.path[0], sol.path[1])
    assert float(jnp.min(gap)) > 0
    # case 3: v_N tangent to S (for SE(2): orthogonal to the radius, θ-rate free)
    q = sol.path[:, -1, :2]
    radial = jnp.sum(sol.end_velocity[:, :2] * q, axis=1)
    np.testing.assert_allclose(np.asarray(radial), 0.0, atol=1e-10)
