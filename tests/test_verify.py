"""Verification: the EL/boundary residual evaluator, its orders, the errata, and clearance."""

import warnings
from types import SimpleNamespace

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import reference
from exact import circling_problem, fitted_order, geodesic_problem, harmonic_problem, latitude_problem

import rvplan as rv
from rvplan.manifolds.so3 import hat, rotation_exp


def exact_solution(prob, exact):
    """A Solution-like object holding exact samples of a known curve."""
    path = jnp.asarray(exact(np.asarray(prob.times)))[None]
    return SimpleNamespace(problem=prob, path=path, end_velocity=prob.end_velocity)


def latitude_with_potential(N):
    return latitude_problem(N, phi=1.2, omega=2.0, T=1.5, kappa=0.5, with_potential=True)


# -- the evaluator alone, on exact samples: O(h⁴) -----------------------------------------

EXACT = {
    "S2 latitude cubic": latitude_problem,
    "S2 latitude + potential": latitude_with_potential,
    "SE2 harmonic": harmonic_problem,
    "SO3 geodesic, kappa=0.5": lambda N: geodesic_problem(rv.SO3(), 0.5, N),
    "H2 geodesic, kappa=0.5": lambda N: geodesic_problem(rv.Hyperbolic(2), 0.5, N),
}


@pytest.mark.parametrize("name", list(EXACT))
def test_evaluator_is_fourth_order_on_exact_samples(name):
    steps = [16, 32, 64]
    errors = [rv.residual(exact_solution(*EXACT[name](N))).el_max for N in steps]
    order = fitted_order(steps, errors)
    assert abs(order - 4.0) < 0.5, (errors, order)
    # on geodesics the residual is relative to the small κ θ'' terms, while the ambient
    # derivatives the stencils see are O(θ'⁴): larger relative errors
    assert errors[-1] < (2e-3 if "geodesic" in name else 1e-5), errors


def test_the_report_names_the_residuals_rounding_floor():
    """Two SE(2) bodies circling each other (exact): on exact samples the residual is the
    stencils' truncation at N = 32, far above ``el_floor``, and rounding at N = 512, where it
    sits at the floor (measured: 0.96–1.05 of it at N = 128, 256); the floor rises as h⁻⁴."""
    reports = {}
    for N in (32, 256, 512):
        prob, exact = circling_problem(N)
        reports[N] = rv.residual(SimpleNamespace(problem=prob, path=jnp.asarray(exact(prob.times)),
                                                 end_velocity=prob.end_velocity))  # fmt: skip
    assert reports[32].el_max > 100 * reports[32].el_floor
    assert 0.3 * reports[512].el_floor <= reports[512].el_max <= 3.0 * reports[512].el_floor
    assert abs(reports[512].el_floor / reports[256].el_floor / 16.0 - 1.0) < 0.1


def test_boundary_evaluator_on_an_exact_curve():
    """On exact samples the one-sided end derivatives reproduce the curve's own."""
    prob, exact = latitude_problem(32)
    rep = rv.residual(exact_solution(prob, exact))
    assert rep.boundary["start_velocity"] < 1e-9
    assert rep.boundary["end_velocity"] < 1e-9
    np.testing.assert_allclose(rep.end["position"][0], exact(np.array([1.0]))[0], atol=1e-14)


# -- discrete minimisers: O(h²) -----------------------------------------------------------


def so3_problem(N):
    """Case 2 on SO(3), κ = 0.5, data that make the optimal curve no geodesic."""
    RT = rotation_exp(jnp.array([1.2, 0.4, -0.7]))
    agent = rv.Agent(
        start=jnp.eye(3),
        start_velocity=hat(jnp.array([0.3, -0.2, 0.5])),
        end=RT,
        end_velocity=RT @ hat(jnp.array([0.0, 0.4, 0.2])),
    )
    return rv.Problem(rv.SO3(), [agent], horizon=2.0, steps=N, kappa=0.5)


MINIMISERS = {
    "S2, no potential": (lambda N: latitude_problem(N)[0], [16, 32, 64, 128], True),
    "S2, potential": (lambda N: latitude_with_potential(N)[0], [16, 32, 64, 128], True),
    "SE2, no potential": (
        lambda N: geodesic_problem(rv.SE2(mass=2.0, inertia=0.3), 2.0, N)[0],
        [16, 32, 64, 128],
        True,
    ),
    "SE2, potential": (lambda N: harmonic_problem(N)[0], [16, 32, 64, 128], True),
    # On SO(3) the evaluator's own O(h⁴) error is larger than the minimiser's O(h²) residual
    # up to N ≈ 100 (measured at N = 12, 24, 48: max 0.52, 0.10, 8.5e-3; centred nodes 2.7e-2,
    # 5.9e-3, 5.9e-4): it falls faster there. N = 12, 24, 48 are the N's whose compiled
    # programs it shares with the SO(3) geodesic tests (suite time).
    "SO3, no potential": (so3_problem, [12, 24, 48], False),
}


@pytest.mark.parametrize(
    "name",
    [
        pytest.param(n, marks=pytest.mark.study) if n.startswith("SO3") or n == "S2, potential" else n
        for n in MINIMISERS
    ],
)
def test_el_residual_of_discrete_minimisers_is_second_order(name):
    make, steps, max_is_asymptotic = MINIMISERS[name]
    study = rv.convergence_study(make, steps)
    assert all(s.converged for s in study.solutions), [s.status for s in study.solutions]
    centred = [float(np.max(r.el_nodes[:, 2:-2])) for r in study.reports]  # nodes 3 … N − 3
    if max_is_asymptotic:
        assert abs(fitted_order(steps, centred) - 2.0) < 0.3, centred
        assert abs(study.orders["el_max"] - 2.0) < 0.3, study.table()
    else:
        assert fitted_order(steps, centred) > 1.7, centred
        assert study.orders["el_max"] > 1.7, study.table()
    assert abs(study.orders["start_velocity"] - 2.0) < 0.3, study.table()
    if len(steps) >= 4:  # changes between consecutive N's: an order from three of them
        assert abs(study.orders["path_change"] - 2.0) < 0.3, study.table()
        # J_h converges at least at second order (at O(h⁴) on the latitude circle)
        assert study.orders["energy_change"] > 1.7, study.table()


def test_residual_tests_the_curvature_term():
    """Erratum 1: on the π/4 latitude circle R(D_tẋ, ẋ)ẋ = s⁴ N ≠ 0; without it the residual is −s⁴ N."""
    prob, exact = latitude_problem(64)
    s = 1.5 * np.sin(np.pi / 4)  # speed ω sin φ
    for rep in (rv.residual(exact_solution(prob, exact)), rv.residual(rv.solve(prob, tol=1e-11))):
        assert rep.el_max < 2e-4
        assert rep.terms["curvature"] == pytest.approx(s**4, rel=1e-3)
        assert rep.terms["no_curvature"] * rep.scale == pytest.approx(s**4, rel=1e-3)
    # the missing term is s⁴ times the unit normal of the circle in T S², towards the pole
    M, alpha, phi, omega = prob.manifold, 0.45, np.pi / 4, 1.5
    x = jnp.array([np.sin(phi) * np.cos(alpha), np.sin(phi) * np.sin(alpha), np.cos(phi)])
    vel = omega * np.sin(phi) * jnp.array([-np.sin(alpha), np.cos(alpha), 0.0])
    acc = M.proj(x, -(omega**2) * np.sin(phi) * jnp.array([np.cos(alpha), np.sin(alpha), 0.0]))
    normal = M.proj(x, jnp.array([0.0, 0.0, 1.0]))
    normal = normal / jnp.linalg.norm(normal)
    np.testing.assert_allclose(M.curvature(x, acc, vel, vel), s**4 * normal, atol=1e-12)


# -- natural boundary conditions ----------------------------------------------------------


def circle_problem(case, N):
    """An ℝ² agent ending on the unit circle at (½, ½), κ = 1: cases 1, 3 and 4."""
    S = rv.Circle(jnp.array([0.5, 0.5]), 1.0)
    end = {
        1: dict(end=jnp.array([0.5 + np.cos(2.0), 0.5 + np.sin(2.0)]), end_set=S),
        3: dict(end_set=S),
        4: dict(end_set=S, free_end_velocity=True),
    }[case]
    agent = rv.Agent(start=jnp.array([-2.0, -1.0]), start_velocity=jnp.array([2.0, 1.5]), **end)
    return rv.Problem(rv.Euclidean(2), [agent], horizon=2.0, steps=N, kappa=1.0)


@pytest.mark.parametrize(
    "case", [pytest.param(1, marks=pytest.mark.study), 3, pytest.param(4, marks=pytest.mark.study)]
)
def test_natural_boundary_conditions_on_a_circle(case):
    study = rv.convergence_study(lambda N: circle_problem(case, N), [16, 32])
    assert all(s.converged for s in study.solutions)
    assert abs(study.orders["el_max"] - 2.0) < 0.3
    paper = []
    for sol, rep in zip(study.solutions, study.reports):
        b = rep.boundary
        assert b["end_on_set"] < 1e-12
        if case in (1, 3):  # D_tẋ(T) ⟂ T S holds to rounding
            assert b["tangential_acceleration"] < 1e-6, b
        if case == 4:  # D_tẋ(T) = 0
            assert b["end_acceleration"] < 1e-6, b
        # the paper's condition 4 applied to case 3: P_TS(κẋ − D_t²ẋ) = 0, no shape-operator term
        M, S, e = sol.problem.manifold, sol.problem.end_set_one(0), rep.end
        w = sol.problem.kappa * e["velocity"][0] - e["jerk"][0]
        paper.append(float(jnp.linalg.norm(S.tangent_proj(M, e["position"][0], w))))
    if case in (3, 4):
        assert abs(study.orders["tangential_jerk"] - 2.0) < 0.3, study.table()
    if case == 3:  # erratum 2: the uncorrected condition stays O(1)
        assert min(paper) > 0.1, paper
        assert max(paper) / min(paper) < 1.1, paper
    if case == 4:  # here D_tẋ(T) = 0, so the shape term vanishes and the two conditions agree
        assert paper[-1] < 3e-4


def test_shape_operator_of_circles():
    """A_ν X for the circle of radius r in ℝ² (ν outward unit normal: A_ν X = −X / r) and a
    latitude on S² (against the normal part of the covariant acceleration of the circle)."""
    M = rv.Euclidean(2)
    S = rv.Circle(jnp.array([1.0, -1.0]), 2.0)
    x = jnp.array([1.0 + 2.0 * np.cos(0.7), -1.0 + 2.0 * np.sin(0.7)])
    nu = jnp.array([np.cos(0.7), np.sin(0.7)])
    X = 1.3 * jnp.array([-np.sin(0.7), np.cos(0.7)])
    np.testing.assert_allclose(S.shape_operator(M, x, 0.5 * nu, X), -0.5 * X / 2.0, atol=1e-12)
    np.testing.assert_allclose(S.shape_operator(M, x, X, X), 0.0, atol=1e-12)  # tangential ν: no effect

    sphere, phi = rv.Sphere(2), 1.1
    lat = rv.Latitude(phi)

    def circle(s):  # the latitude by arclength
        r = np.sin(phi)
        return jnp.array([r * jnp.cos(s / r), r * jnp.sin(s / r), np.cos(phi)])

    x = circle(0.4)
    X = jax.jvp(circle, (0.4,), (1.0,))[1]
    acc = sphere.proj(x, jax.jvp(lambda s: jax.jvp(circle, (s,), (1.0,))[1], (0.4,), (1.0,))[1])  # II(X, X)
    nu = jnp.array([0.3, -0.2, 0.9])
    nu = sphere.proj(x, nu)
    expected = float(jnp.dot(acc, nu))  # ⟨II(X, X), ν⟩ = ⟨A_ν X, X⟩
    assert float(jnp.dot(lat.shape_operator(sphere, x, nu, X), X)) == pytest.approx(expected, rel=1e-10)


def test_float32_residual_warns():
    prob, exact = latitude_problem(16)
    sol = exact_solution(prob, exact)
    sol.path = sol.path.astype(jnp.float32)
    with pytest.warns(UserWarning, match="float64"):
        rep = rv.residual(sol)
    assert np.isfinite(rep.el_max)


def test_bad_arguments():
    prob, exact = latitude_problem(6)
    with pytest.raises(ValueError, match="steps"):
        rv.residual(exact_solution(prob, exact))
    with pytest.raises(ValueError, match="steps"):
        rv.convergence_study(lambda N: latitude_problem(N)[0], [16, 24])
    with pytest.raises(ValueError, match="samples"):
        rv.clearance(prob, exact_solution(prob, exact).path, samples=1)
    with pytest.raises(ValueError, match="path"):
        rv.clearance(prob, jnp.zeros((1, 3, 3)))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        rv.clearance(prob, exact_solution(prob, exact).path)


@pytest.mark.parametrize("method", ["newton", "lbfgs"])
def test_solve_never_tunnels_between_nodes(method):
    """On a coarse grid J_h's minimiser hops its nodes around a small cap while a segment
    cuts through it. The solvers accept no step whose segments cross the cap: they stop at
    the edge of the segment-feasible set and say so, with a path clear along its segments."""
    from rvplan.examples import sphere_point

    agent = rv.Agent(
        start=sphere_point(0.6, 0.0),
        start_velocity=jnp.zeros(3),
        end=sphere_point(0.6, np.pi),
        end_velocity=jnp.zeros(3),
    )
    cap = rv.Cap(jnp.array([0.0, 0.0, 1.0]), 0.3, 1e-4)
    prob = rv.Problem(rv.Sphere(2), [agent], horizon=1.0, steps=5, obstacles=[cap])
    sol = rv.solve(prob, method=method, max_iter=500)
    assert not sol.converged and sol.status == "blocked between nodes (refine steps)"
    assert sol.grad_norm > 1.0  # not stationary: the cap blocks the way
    assert min(reference.dense_clearance(prob, sol.path)) > 0  # clear at 257 numpy points per segment
    if method == "newton":  # refining the grid, as the status says, gives a certified path
        fine = rv.solve(rv.Problem(rv.Sphere(2), [agent], horizon=1.0, steps=24, obstacles=[cap]))
        assert fine.converged and min(reference.dense_clearance(fine.problem, fine.path)) > 0


def test_a_study_can_follow_one_minimum_from_n_to_the_next():
    # follow=True starts N = 32 from the N = 16 solution cut in halves (``study.refined``):
    # the same minimum as from the feasible start, in fewer iterations
    plain = rv.convergence_study(lambda N: circle_problem(3, N), [16, 32])
    followed = rv.convergence_study(lambda N: circle_problem(3, N), [16, 32], follow=True)
    a, b = plain.solutions[1], followed.solutions[1]
    assert a.converged and b.converged
    np.testing.assert_allclose(np.asarray(b.path), np.asarray(a.path), atol=1e-8)
    assert b.iterations < a.iterations, (b.iterations, a.iterations)
