"""Agents of different boundary cases and end-set kinds in one problem (issue 21): the exact
solution of a case-2 and a case-3 agent at O(h²); one system for four cases and three kinds of
end set checked against dense autodiff and the independent J_h, both Newton solvers agreeing,
every agent's own end conditions; validation per agent; ``jax.grad`` against central differences
of ``solve_batch``."""

import jax
import jax.numpy as jnp
import matplotlib
import numpy as np
import pytest
import reference
from exact import fitted_order

import rvplan as rv
from rvplan.solvers import tangent as tg
from rvplan.solvers.linalg import banded_to_dense
from rvplan.starts import geodesic_start

matplotlib.use("Agg")

T = 1.5
P0, V0, PT, VT = np.array([0.0, 0.0]), np.array([1.0, 0.5]), np.array([1.0, 1.0]), np.array([0.0, -0.5])
Q0, W0 = np.array([0.2, 0.7]), np.array([0.5, -0.4])


def _hermite(t, y0, dy0, yT, dyT):
    c = np.linalg.solve([[1, 0, 0, 0], [0, 1, 0, 0], [1, T, T**2, T**3], [0, 1, 2 * T, 3 * T**2]], [y0, dy0, yT, dyT])
    return c[0] + c[1] * t + c[2] * t**2 + c[3] * t**3


@pytest.mark.study
def test_a_fixed_end_agent_and_one_ending_on_a_line_converge_at_second_order():
    """ℝ², κ = 0: agent 0 in case 2 (the cubic Hermite to its end and end velocity), agent 1 in
    case 3 on S = {y = 0} (natural conditions ẍ = x⃛ = 0 along S: x keeps its start velocity;
    y is the cubic Hermite to y(T) = ẏ(T) = 0), one problem."""
    M = rv.Euclidean(2)
    line = rv.LevelSet(M, lambda x: x[1:2])

    def exact(t):
        a = np.stack([_hermite(t, P0[i], V0[i], PT[i], VT[i]) for i in range(2)], -1)
        b = np.stack([Q0[0] + W0[0] * t, _hermite(t, Q0[1], W0[1], 0.0, 0.0)], -1)
        return np.stack([a, b])

    steps, errors = [16, 32, 64], []
    for N in steps:
        agents = [rv.Agent(P0, V0, end=PT, end_velocity=VT), rv.Agent(Q0, W0, end_set=line)]
        prob = rv.Problem(M, agents, horizon=T, steps=N)
        assert prob.cases == (2, 3) and prob.case is None
        sol = rv.solve(prob)
        assert sol.converged, sol.status
        errors.append(np.max(np.abs(np.asarray(sol.path) - exact(np.asarray(prob.times)))))
        b = rv.residual(sol).boundary
        assert b["end_on_set"] < 1e-12 and b["tangential_acceleration"] < 1e-8 and b["tangential_jerk"] < 1e-6, b
        np.testing.assert_allclose(np.asarray(sol.end_velocity)[0], VT, atol=1e-14)  # agent 0's is given
        assert abs(float(sol.end_velocity[1][1])) < 1e-12  # agent 1's is tangent to S
    assert abs(fitted_order(steps, errors) - 2.0) < 0.1, errors


def _four_cases(N):
    """Four agents in ℝ² past a disk, one per case, three kinds of end set (S = {end} for the
    case-2 agent, circles, a line), with collisions."""
    M = rv.Euclidean(2)
    agents = [
        rv.Agent(jnp.array([-1.5, 0.9]), jnp.array([0.4, 0.0]), end=jnp.array([2.2, 1.2]),
                 end_velocity=jnp.array([0.3, 0.1])),
        rv.Agent(jnp.array([-1.5, 0.3]), jnp.array([0.4, 0.0]), end=jnp.array([2.6, 0.3]),
                 end_set=rv.Circle(jnp.array([2.0, 0.3]), 0.6)),
        rv.Agent(jnp.array([-1.5, -0.3]), jnp.array([0.4, 0.1]), end_set=rv.LevelSet(M, lambda x: x[1:2] + 0.8)),
        rv.Agent(jnp.array([-1.5, -0.9]), jnp.array([0.4, 0.0]), end_set=rv.Circle(jnp.array([2.0, -0.3]), 0.5),
                 free_end_velocity=True),
    ]  # fmt: skip
    return rv.Problem(M, agents, horizon=2.0, steps=N, kappa=0.3, obstacles=[rv.Disk(jnp.array([0.3, 0.0]), 0.2, 0.05)],
                      collision=rv.Collision(0.02))  # fmt: skip


def test_four_cases_and_three_kinds_of_end_set_make_one_newton_system():
    prob = _four_cases(8)
    assert prob.cases == (2, 1, 3, 4) and isinstance(prob.end_set, rv.sets.Mixed)
    shape = (prob.steps + 1, prob.n_agents, prob.manifold.dim)

    @jax.jit
    def perturbed(prob, it0):  # the geodesic start moved in its unknowns' coordinates
        fr0 = tg.frame(prob, it0)
        used = tg.used_mask(prob, fr0, it0.path.dtype).reshape(shape)
        it = tg.retract(prob, it0, fr0, 0.02 * used * jax.random.normal(jax.random.PRNGKey(1), shape))
        return it, tg.frame(prob, it), used

    it, fr, used = perturbed(prob, geodesic_start(prob))
    # the end node's block: free on S (dim 1) for the agents of cases 3 and 4; the end
    # velocity's: free in T S for cases 1 and 3; nothing free for case 2
    np.testing.assert_array_equal(used[-2], [[0, 0], [0, 0], [1, 0], [1, 0]])
    np.testing.assert_array_equal(used[-1], [[0, 0], [1, 0], [1, 0], [0, 0]])
    g, bands, u = jax.jit(tg.gradient_and_hessian)(prob, it, fr)

    @jax.jit
    def dense(prob, it, fr):  # autodiff of J_h through the retraction, all unknowns at once
        f = lambda z: tg.energy_at(prob, tg.retract(prob, it, fr, z.reshape(shape)))  # noqa: E731
        return tg.grad_and_hessian(f, jnp.zeros(int(np.prod(shape)), it.path.dtype))

    g_dense, H_dense = (np.asarray(a) for a in dense(prob, it, fr))
    u = np.asarray(u).ravel().astype(bool)
    g_dense = g_dense * u
    np.testing.assert_allclose(np.asarray(g).ravel(), g_dense, atol=1e-12 * np.abs(g_dense).max())
    H_dense = H_dense[u][:, u]
    H = np.asarray(banded_to_dense(*bands))[u][:, u]
    np.testing.assert_allclose(H, H_dense, atol=1e-12 * np.abs(H_dense).max())
    # J_h as the independent reference writes it (agent by agent, its own a_N term)
    v = jnp.asarray(np.random.default_rng(3).normal(size=(4, 2)))
    mine = float(rv.energy(prob, it.path, v))
    v_used = np.asarray(v).copy()
    v_used[0], v_used[3] = np.asarray(prob.end_velocity[0]), 0.0  # given (case 2); no a_N term (case 4)
    ref = float(jax.jit(reference.energy)(prob, it.path, jnp.asarray(v_used)))
    assert np.isfinite(mine) and mine == pytest.approx(ref, rel=1e-12)
    with pytest.raises(ValueError, match="case 1 and 3 leaves the end velocity free"):
        rv.energy(prob, it.path)


@pytest.mark.study  # moved out of the quick tier (its 8-minute aim)
def test_four_cases_solved_by_both_newton_solvers_meet_their_own_end_conditions():
    prob = _four_cases(16)
    sols = [rv.solve(prob, method=m, tol=1e-10) for m in ("newton", "newton-cg")]
    for sol in sols:
        assert sol.converged, sol.status  # converged: the certificate proved every segment clear
    np.testing.assert_allclose(np.asarray(sols[0].path), np.asarray(sols[1].path), atol=1e-9)
    sol = sols[0]
    path, v = np.asarray(sol.path), np.asarray(sol.end_velocity)
    np.testing.assert_allclose(path[:2, -1], np.asarray(prob.end[:2]), atol=1e-14)  # cases 2, 1: the given end
    np.testing.assert_allclose(v[0], [0.3, 0.1], atol=1e-14)  # case 2: the given end velocity
    assert abs(np.linalg.norm(path[3, -1] - [2.0, -0.3]) - 0.5) < 1e-12  # case 4: on its circle
    assert abs(path[2, -1, 1] + 0.8) < 1e-12 and abs(v[2, 1]) < 1e-12  # case 3: on the line, moving along it
    assert abs(np.dot(v[1], path[1, -1] - [2.0, 0.3])) < 1e-12  # case 1: tangent to its circle
    b = rv.residual(sol).boundary
    assert set(b) == {"start_velocity", "end_velocity", "tangential_acceleration", "tangential_jerk",
                      "end_acceleration", "end_on_set"}  # fmt: skip
    assert b["end_on_set"] < 1e-12
    fig = rv.plot(sol)
    ax = fig.axes[0]  # the end sets drawn: the two circles and the line {y = −0.8}
    assert sum(type(p).__name__ == "Circle" and p.get_facecolor()[3] == 0 for p in ax.patches) == 2
    assert sum(type(c).__name__ == "QuadContourSet" for c in ax.collections) == 1
    assert "end set S" in [t.get_text() for t in ax.get_legend().get_texts()]
    matplotlib.pyplot.close(fig)


def test_mixed_problems_are_validated_agent_by_agent():
    M = rv.Euclidean(2)
    circle = rv.Circle(jnp.array([2.0, 0.0]), 0.5)
    free = rv.Agent(jnp.array([0.0, 0.0]), jnp.zeros(2), end_set=circle)
    fixed = rv.Agent(jnp.array([0.0, 1.0]), jnp.zeros(2), end=jnp.array([2.0, 1.0]), end_velocity=jnp.zeros(2))
    off = rv.Agent(jnp.array([0.0, -1.0]), jnp.zeros(2), end=jnp.array([2.0, -1.0]), end_set=circle)
    with pytest.raises(ValueError, match=r"agents\[2\]\.end: not on its end_set"):
        rv.Problem(M, [free, fixed, off], horizon=1.0, steps=8)
    disk = rv.Disk(jnp.array([2.0, 1.0]), 0.2, 0.1)  # over agent 1's fixed end, not over agent 0's S
    with pytest.raises(ValueError, match=r"agents\[1\]\.end: inside obstacles\[0\]"):
        rv.Problem(M, [free, fixed], horizon=1.0, steps=8, obstacles=[disk])
    twin = rv.Agent(jnp.array([0.0, 2.0]), jnp.zeros(2), end=jnp.array([2.0, 1.0]), end_velocity=jnp.zeros(2))
    with pytest.raises(ValueError, match=r"agents\[1\]\.end and agents\[2\]\.end: in collision"):
        rv.Problem(M, [free, fixed, twin], horizon=1.0, steps=8, collision=rv.Collision(0.1))
    with pytest.raises(ValueError, match=r"agents\[1\]\.end_set: Circle center"):
        rv.Problem(M, [free, rv.Agent(jnp.zeros(2), jnp.zeros(2), end_set=rv.Circle(jnp.zeros(3), 1.0))], 1.0, 8)
    prob = rv.Problem(M, [free, fixed], horizon=1.0, steps=8, collision=rv.Collision(0.1))
    assert "case=mixed 32" in repr(prob)


def _pair(x_end):
    """ℝ²: a case-2 agent ending at (x_end, 0.4) and a case-4 agent ending anywhere on a circle
    (S = {end} beside a Circle: two kinds), close enough for the collision term to couple them."""
    M = rv.Euclidean(2)
    agents = [
        rv.Agent(jnp.array([0.0, 0.0]), jnp.array([1.0, 0.0]), end=jnp.stack([x_end, jnp.asarray(0.4)]),
                 end_velocity=jnp.zeros(2)),
        rv.Agent(jnp.array([0.0, 0.5]), jnp.array([1.0, 0.0]), end_set=rv.Circle(jnp.array([1.5, 0.2]), 0.3),
                 free_end_velocity=True),
    ]  # fmt: skip
    return rv.Problem(M, agents, horizon=1.0, steps=10, kappa=0.1, collision=rv.Collision(0.05))


@pytest.mark.study  # moved out of the quick tier (its 8-minute aim)
def test_mixed_problems_under_grad_and_solve_batch():
    def loss_of(sol):
        return sol.energy + jnp.sum(sol.path[..., 0, :, 1], -1) + jnp.sum(sol.path[..., 1, :, 0] ** 2, -1)  # per member

    x, eps = 1.2, 1e-5
    assert _pair(jnp.asarray(x)).cases == (2, 4)
    g = float(jax.grad(lambda a: loss_of(rv.solve(_pair(a), tol=1e-12)))(jnp.asarray(x)))
    sols = rv.solve_batch([_pair(jnp.asarray(x + eps)), _pair(jnp.asarray(x - eps))], tol=1e-12)
    assert bool(np.all(sols.converged)), sols.status
    plus, minus = (float(v) for v in loss_of(sols))
    assert g == pytest.approx((plus - minus) / (2 * eps), rel=1e-6)
