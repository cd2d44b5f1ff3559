"""Reliability: coarse grids, extreme weights, close agents, large N, multistart, batches
with a failing member, and fuzzing over random problems (issue 7)."""

import jax.numpy as jnp
import numpy as np
import pytest
import reference
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import rvplan as rv
from rvplan.examples import sphere_example, sphere_point
from rvplan.solvers.status import LABELS, UNCERTIFIED

KNOWN_STATUS = set(LABELS.values()) | {UNCERTIFIED}


TOL = 1e-9  # rv.solve's default


def check_honest(sol, tol=TOL):
    """Never NaN; a known status that agrees with ``converged``; converged only at a
    stationary point (the gradient of the independent J_h of tests/reference.py, measured
    as the solvers measure it, at tol, or at the rounding floor ~ eps / h⁴) and a path the
    certificate proves; and, whether converged or not, a path clear along its segments at
    257 points each (the solvers accept no step they cannot prove clear)."""
    assert sol.status in KNOWN_STATUS
    assert np.all(np.isfinite(np.asarray(sol.path)))
    assert np.isfinite(float(sol.energy))
    assert sol.converged == (sol.status in ("converged", "converged: rounding floor"))
    if sol.converged:
        assert rv.clearance(sol.problem, sol.path).proven
        floor = np.finfo(np.float64).eps / float(sol.problem.h) ** 4 * max(1.0, abs(float(sol.energy)))
        bound = 10 * tol if sol.status == "converged" else 1e3 * floor
        assert sol.grad_norm <= bound
        assert reference.gradient_measure(sol.problem, sol.path, sol.end_velocity) <= bound
    assert min(reference.dense_clearance(sol.problem, sol.path)) > 0


@pytest.mark.parametrize("steps", [8, 16, 32])
def test_paper_sphere_example_on_coarse_grids_is_certified_or_reported(steps):
    sol = rv.solve(sphere_example(steps=steps))
    check_honest(sol)
    assert sol.converged  # measured: 15, 13, 12 iterations, all certified


@pytest.mark.parametrize("tau, sigma", [(1e-8, 1e-8), (1e-8, 1e2), (1e2, 1e-8), (1e2, 1e2), (1e-4, 1.0)])
def test_extreme_weights_never_give_nan_or_a_false_convergence(tau, sigma):
    sol = rv.solve(sphere_example(steps=16, tau=tau, sigma=sigma))
    check_honest(sol)


@pytest.mark.study
def test_large_N():
    """N = 2048 converges to the J_h that Richardson extrapolation of N = 64 and 128 predicts
    (J_h = J + O(h²)), within 5 % of the h² term at N = 128."""
    sol = rv.solve(sphere_example(steps=2048))
    check_honest(sol)
    # the README: the gradient measure's rounding noise is of order eps / h⁴ (1.5e-5 here), above
    # tol, and the solver stops at that floor
    floor = np.finfo(np.float64).eps / float(sol.problem.h) ** 4
    assert sol.status == "converged: rounding floor" and 0.1 <= sol.grad_norm / floor <= 30, sol.grad_norm
    J64, J128 = (float(rv.solve(sphere_example(steps=N)).energy) for N in (64, 128))
    limit = (4.0 * J128 - J64) / 3.0
    assert abs(float(sol.energy) - limit) <= 0.05 * abs(limit - J128), (float(sol.energy), limit, J128)


def test_the_rounding_floor_test_takes_a_newton_step_that_stopped_contracting():
    # driver.at_rounding_floor: a step at the fixed rounding level (1e3 eps), or, given the
    # lengths, a small step that is not far below the last accepted one; always with a
    # decrement at J_h's rounding level
    from rvplan.solvers.driver import at_rounding_floor

    path, J = jnp.ones((2, 9, 3)), jnp.asarray(15.6)
    p = lambda size: jnp.full((9, 4), size)  # noqa: E731
    length = lambda size: jnp.sqrt(jnp.sum(p(size) ** 2))  # noqa: E731
    assert bool(at_rounding_floor(p(1e-14), 1e-25, path, J))  # the fixed test alone
    assert not bool(at_rounding_floor(p(2e-12), 1e-20, path, J))  # N = 4096's noise: above it
    # the same step after a noise step of its size (stalled), and after a real one (contracting)
    assert bool(at_rounding_floor(p(2e-12), 1e-20, path, J, length(2e-12), length(3e-12)))
    assert not bool(at_rounding_floor(p(2e-12), 1e-20, path, J, length(2e-12), length(3.5e-9)))
    assert not bool(at_rounding_floor(p(2e-12), 1e-20, path, J, length(2e-12), jnp.inf))  # the first step
    assert not bool(at_rounding_floor(p(1e-6), 1e-20, path, J, length(1e-6), length(1e-6)))  # not small
    assert not bool(at_rounding_floor(p(2e-12), 1e-6, path, J, length(2e-12), length(2e-12)))  # J still falls
    assert not bool(at_rounding_floor(p(2e-12), jnp.nan, path, J, length(2e-12), length(2e-12)))


@pytest.mark.study
def test_N_4096_stops_at_the_rounding_floor_once_newton_steps_stop_contracting():
    """At N = 4,096 the Newton step that rounding noise makes (max |p| ~ 2e-12) lies above the
    fixed 1e3 eps test of ``driver.at_rounding_floor``; the banded Newton stops there once its
    steps stop contracting (measured: 19 iterations; before, 200 at max_iter or 137 by chance,
    with the minimiser reached in 18), at the J_h of the same solve run on to max_iter."""
    prob = sphere_example(steps=4096)
    sol = rv.solve(prob)
    check_honest(sol)
    assert sol.status == "converged: rounding floor" and sol.iterations <= 30, (sol.status, sol.iterations)
    steps = np.asarray(sol.history)[1 : sol.iterations + 1, 2]
    assert steps[-1] <= 1e-8 and np.all(np.isfinite(steps))
    on = rv.solve(prob, init=sol.path, max_iter=10)  # more Newton steps from there: noise only
    np.testing.assert_allclose(float(on.energy), float(sol.energy), rtol=1e-13)
    assert float(jnp.max(jnp.abs(on.path - sol.path))) <= 1e-7


@pytest.mark.study
def test_newton_cg_at_N_4096_reports_the_rounding_floor_where_its_radius_collapses():
    """Newton–CG's trials at the rounding floor have a ρ of noise and shrink its trust radius to
    the rounding level; where the gradient measure is then at its rounding noise
    (``newton_cg.FLOOR_NOISE`` eps (1 + max |x|) / h⁴) that is the floor, not "step failed"
    (measured: 25 iterations, J_h equal to the banded Newton's to 13 digits)."""
    prob = sphere_example(steps=4096)
    sol = rv.solve(prob, method="newton-cg")
    check_honest(sol)
    assert sol.status == "converged: rounding floor", sol.status
    banded = rv.solve(prob, method="newton-banded")
    np.testing.assert_allclose(float(sol.energy), float(banded.energy), rtol=1e-12)


def test_agents_that_start_a_millimetre_apart():
    agents = [
        rv.Agent(sphere_point(1.2, 0.0), jnp.zeros(3), end=sphere_point(1.2, 1.0), end_velocity=jnp.zeros(3)),
        rv.Agent(sphere_point(1.201, 0.0), jnp.zeros(3), end=sphere_point(0.9, 1.0), end_velocity=jnp.zeros(3)),
    ]
    cap = rv.Cap(jnp.array([0.0, 0.0, 1.0]), np.pi / 4, 1.0)
    prob = rv.Problem(rv.Sphere(2), agents, horizon=2.0, steps=16, obstacles=[cap], collision=rv.Collision(0.5))
    sol = rv.solve(prob)
    check_honest(sol)
    assert sol.converged
    c = rv.clearance(prob, sol.path)
    assert 0 < c.pair_distance <= 1.001e-3  # the start itself is the closest approach


@pytest.mark.study  # moved out of the quick tier (its 8-minute aim)
def test_multistart_returns_the_lowest_certified_solution_and_keeps_the_others():
    prob = sphere_example(steps=16)
    sol = rv.solve(prob, init="multistart")
    check_honest(sol)
    assert sol.converged and len(sol.alternatives) >= 1
    for alt in sol.alternatives:
        check_honest(alt)
        assert float(alt.energy) >= float(sol.energy) - 1e-12 or not alt.converged
        assert np.max(np.abs(np.asarray(alt.path) - np.asarray(sol.path))) > 1e-6  # distinct local solutions
    single = rv.solve(prob)
    assert float(single.energy) >= float(sol.energy) - 1e-9
    with pytest.raises(ValueError, match="init"):
        rv.solve(prob, init="random")


def one_agent_cap(radius, tau, lon_end):
    agent = rv.Agent(sphere_point(0.6, 0.0), jnp.zeros(3), end=sphere_point(0.6, lon_end), end_velocity=jnp.zeros(3))
    cap = rv.Cap(jnp.array([0.0, 0.0, 1.0]), radius, tau)
    return rv.Problem(rv.Sphere(2), [agent], horizon=1.0, steps=5, obstacles=[cap])


@pytest.mark.study  # moved out of the quick tier (its 8-minute aim)
def test_a_failing_problem_in_a_batch_leaves_the_others_unchanged():
    # problem 1 is blocked (its minimiser tunnels through the cap between nodes, see
    # test_verify); problems 0 and 2 converge
    probs = [one_agent_cap(0.3, 1e-2, 1.0), one_agent_cap(0.3, 1e-4, np.pi), one_agent_cap(0.2, 1e-3, 2.0)]
    batch = rv.solve_batch(probs, max_iter=500)
    assert batch.status[1] == "blocked between nodes (refine steps)" and not batch.converged[1]
    for i in (0, 2):
        alone = rv.solve(probs[i], max_iter=500)
        assert alone.converged and batch.converged[i]
        assert int(batch.iterations[i]) == alone.iterations
        np.testing.assert_allclose(np.asarray(batch.path[i]), np.asarray(alone.path), atol=1e-12)
    for i in range(3):
        check_honest(batch[i])


@st.composite
def random_sphere_problem(draw):
    """Two agents on S² at N = 10 (one compiled program), a random cap, random weights."""
    u = lambda lo, hi: draw(st.floats(lo, hi, allow_nan=False))  # noqa: E731
    agents = []
    for _ in range(2):
        x0 = sphere_point(u(0.2, 2.9), u(-np.pi, np.pi))
        xT = sphere_point(u(0.2, 2.9), u(-np.pi, np.pi))
        v0 = rv.Sphere(2).proj(x0, jnp.array([u(-1, 1), u(-1, 1), u(-1, 1)]))
        agents.append(rv.Agent(x0, v0, end=xT, end_velocity=jnp.zeros(3)))
    cap = rv.Cap(sphere_point(u(0.0, np.pi), u(-np.pi, np.pi)), u(0.05, 0.6), 10 ** u(-6, 1))
    return dict(
        manifold=rv.Sphere(2),
        agents=agents,
        horizon=u(0.5, 4.0),
        steps=10,
        kappa=u(0.0, 2.0),
        obstacles=[cap],
        collision=rv.Collision(10 ** u(-6, 1)),
    )


def test_fuzz_random_problems_fail_only_with_value_error_and_never_lie():
    """Random problems either raise a ValueError that says what is wrong (a start inside the
    cap, no feasible start) or solve honestly; most of them reach a solve."""
    solved, refused = [], []

    @settings(deadline=None, suppress_health_check=[HealthCheck.too_slow])
    @given(random_sphere_problem())
    def run(data):
        try:
            prob = rv.Problem(**data)
            sol = rv.solve(prob, max_iter=100)
        except ValueError as e:
            assert str(e)
            refused.append(str(e))
            return
        check_honest(sol)
        solved.append(sol.status)

    run()
    assert len(solved) >= 0.6 * (len(solved) + len(refused)), (solved, refused)
