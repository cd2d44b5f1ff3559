"""Product manifolds in the planner (issue 21): SE(3) rigid bodies converge at O(h²) to an
exact product of Riemannian cubics; products under ``solve_batch`` and ``jax.grad``; the starts'
normals; validation. (Balls, collisions and keep-out cones on SE(3), solved and checked against
scipy's rotations: notebooks/07_spacecraft_formation.ipynb, which the suite runs.)"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from exact import fitted_order
from scipy.spatial.transform import Rotation

import rvplan as rv
from rvplan.manifolds.so3 import hat, rotation_exp

T, A, B = 1.5, 0.8, 1.1
C = [np.array(c) for c in ([0.1, -0.2, 0.3], [0.5, 0.2, -0.1], [-0.3, 0.4, 0.2], [0.2, -0.1, 0.15])]


def rotation(t):
    """exp(t a ê₁) exp(t b ê₃): a Riemannian cubic of SO(3)'s bi-invariant metric (its body
    velocity V = a(cos bt, −sin bt, 0) + b e₃ solves V''' + V × V'' = 0), not a geodesic."""
    return Rotation.from_rotvec([A * t, 0, 0]).as_matrix() @ Rotation.from_rotvec([0, 0, B * t]).as_matrix()


def body_velocity(t):
    return np.array([A * np.cos(B * t), -A * np.sin(B * t), B])


def position(t):
    return C[0] + C[1] * t + C[2] * t**2 + C[3] * t**3


def cubic_problem(N):
    """SE(3), κ = 0, no potential: the factors decouple, each a Riemannian cubic."""
    M = rv.SE3(mass=2.0, inertia=0.5)

    def point(t):
        return (jnp.asarray(position(t)), jnp.asarray(rotation(t)))

    def velocity(t):
        dp = C[1] + 2 * C[2] * t + 3 * C[3] * t**2
        return (jnp.asarray(dp), jnp.asarray(rotation(t) @ np.asarray(hat(jnp.asarray(body_velocity(t))))))

    agent = rv.Agent(start=point(0.0), start_velocity=velocity(0.0), end=point(T), end_velocity=velocity(T))
    return rv.Problem(M, [agent], horizon=T, steps=N, kappa=0.0)


@pytest.mark.study
def test_se3_converges_at_second_order_to_a_product_of_riemannian_cubics():
    steps, errors, residuals = [16, 32, 64], [], []
    for N in steps:
        prob = cubic_problem(N)
        sol = rv.solve(prob)
        assert sol.converged, sol.status
        P, R = sol.path  # sol.path is the tuple of the factors' paths
        assert P.shape == (1, N + 1, 3) and R.shape == (1, N + 1, 3, 3)
        t = np.asarray(prob.times)
        e_p = np.max(np.abs(np.asarray(P[0]) - position(t[:, None])))
        e_R = max(np.linalg.norm(Rotation.from_matrix(np.asarray(R[0, k]).T @ rotation(t[k])).as_rotvec())
                  for k in range(N + 1))  # fmt: skip
        errors.append(max(e_p, e_R))
        residuals.append(rv.residual(sol).el_max)
        if N == steps[0]:  # rv.energy of the tuple path (eager: once)
            assert float(rv.energy(prob, sol.path)) == pytest.approx(float(sol.energy), rel=1e-12)
    assert abs(fitted_order(steps, errors) - 2.0) < 0.15, errors
    assert fitted_order(steps, residuals) > 1.8 and residuals[-1] < 1e-4, residuals


def swap_problem(N):
    """Two SE(3) bodies swapping places past a ball, each turning by 2 rad about z with a sun
    keep-out cone on its boresight e_x (the free turn looks straight at the sun). Solving such a
    problem (four craft, a ball, cones, collisions) and checking it independently is notebook 07's
    (the suite runs it: one SE(3) program fewer to compile here)."""
    M = rv.SE3(mass=1.0, inertia=0.5)
    turn = rotation_exp(jnp.array([0.0, 0.0, 2.0]))
    zero = (jnp.zeros(3), jnp.zeros((3, 3)))
    agents = [rv.Agent(start=(jnp.array([-1.0, 0.05, 0.0]), jnp.eye(3)), start_velocity=zero,
                       end=(jnp.array([1.0, 0.05, 0.0]), turn), end_velocity=zero),
              rv.Agent(start=(jnp.array([1.0, -0.05, 0.0]), jnp.eye(3)), start_velocity=zero,
                       end=(jnp.array([-1.0, -0.05, 0.0]), turn), end_velocity=zero)]  # fmt: skip
    sun = jnp.array([np.cos(1.0), np.sin(1.0), 0.0])
    obstacles = [rv.Ball(jnp.array([0.0, 0.0, 0.0]), 0.2, 0.01), rv.Cone(jnp.array([1.0, 0.0, 0.0]), sun, 0.3, 1e-3)]
    return rv.Problem(M, agents, horizon=2.0, steps=N, kappa=0.1, obstacles=obstacles,
                      collision=rv.Collision(sigma=0.01, radius=0.1))  # fmt: skip


def sphere_line_problem(lon_end, steps=12):
    """A product S² × ℝ (weights 1, 0.5): an agent moving on the sphere and along a line."""
    M = rv.Product([rv.Sphere(2), rv.Euclidean(1)], weights=(1.0, 0.5))

    def point(lon, z):
        return (jnp.stack([jnp.cos(lon), jnp.sin(lon), 0.0 * lon]), jnp.atleast_1d(z))

    zero = (jnp.zeros(3), jnp.zeros(1))
    agent = rv.Agent(start=point(0.0, 0.0), start_velocity=zero, end=point(lon_end, 1.0), end_velocity=zero)
    return rv.Problem(M, [agent], horizon=1.0, steps=steps, kappa=0.3, potential=_line_potential)


def _line_potential(X):
    """A user V on a product gets the tuple of the factors' stacked points."""
    return 0.2 * jnp.sum(X[0][:, 1] ** 2 * (1.0 + X[1][:, 0]))


@pytest.mark.study
def test_products_under_solve_batch_and_grad():
    def loss(lon):
        sol = rv.solve(sphere_line_problem(lon), tol=1e-12)
        return sol.energy + jnp.sum(sol.path[0][0, :, 1]) + jnp.sum(sol.path[1])

    lon, eps = 1.2, 1e-5
    g = float(jax.grad(loss)(jnp.asarray(lon)))
    fd = (float(loss(lon + eps)) - float(loss(lon - eps))) / (2 * eps)
    assert g == pytest.approx(fd, rel=1e-6)
    probs = [sphere_line_problem(a) for a in (1.0, 1.4)]
    sols = rv.solve_batch(probs, tol=1e-12)
    assert bool(np.all(sols.converged)), sols.status
    for i, p in enumerate(probs):
        one = rv.solve(p, tol=1e-12)
        np.testing.assert_allclose(sols.energy[i], one.energy, rtol=1e-10)
        for f in range(2):
            np.testing.assert_allclose(sols.path[f][i], one.path[f], atol=1e-9)
    assert sols[1].path[0].shape == (1, 13, 3)


def test_product_inputs_are_validated():
    M = rv.SE3()
    zero = (jnp.zeros(3), jnp.zeros((3, 3)))
    with pytest.raises(ValueError, match=r"agents\[0\]\.start: expected a tuple of 2 arrays"):
        rv.Problem(M, [rv.Agent(start=jnp.zeros(12), start_velocity=zero, end=(jnp.ones(3), jnp.eye(3)),
                                end_velocity=zero)], 1.0, 8)  # fmt: skip
    with pytest.raises(ValueError, match=r"agents\[0\]\.end: expected shapes"):
        rv.Problem(M, [rv.Agent(start=(jnp.zeros(3), jnp.eye(3)), start_velocity=zero, end=(jnp.ones(2), jnp.eye(3)),
                                end_velocity=zero)], 1.0, 8)  # fmt: skip
    with pytest.raises(ValueError, match=r"agents\[0\]\.start: not a point"):
        rv.Problem(M, [rv.Agent(start=(jnp.zeros(3), 2 * jnp.eye(3)), start_velocity=zero,
                                end=(jnp.ones(3), jnp.eye(3)), end_velocity=zero)], 1.0, 8)  # fmt: skip
    with pytest.raises(ValueError, match="LevelSet was built on"):
        rv.Problem(M, [rv.Agent(start=(jnp.zeros(3), jnp.eye(3)), start_velocity=zero,
                                end_set=rv.LevelSet(rv.SE3(mass=2.0), lambda x: x[0][:1]))], 1.0, 8)  # fmt: skip
    with pytest.raises(ValueError, match="an rv.Point or an rv.LevelSet"):
        rv.Problem(M, [rv.Agent(start=(jnp.zeros(3), jnp.eye(3)), start_velocity=zero,
                                end_set=rv.Latitude(1.0))], 1.0, 8)  # fmt: skip
    with pytest.raises(ValueError, match="weight"):
        rv.Product([rv.Sphere(2), rv.Euclidean(1)], weights=(1.0, -1.0))
    prob = cubic_problem(8)
    with pytest.raises(ValueError, match="path: "):
        rv.energy(prob, (jnp.zeros((1, 9, 3)),))


def test_four_agents_meeting_in_the_middle_start_as_a_roundabout():
    # ℝ³ detours bend every agent to the left of its motion (e_z × u) with one sign, so one
    # side pattern is a roundabout; before, the first normal of a horizontal motion was e_z
    # for some agents and sideways for others, and no detour cleared the centre
    corners = [np.array([np.cos(a), np.sin(a), 0.0]) for a in np.pi / 4 + np.arange(4) * np.pi / 2]
    zero = jnp.zeros(3)
    agents = [
        rv.Agent(start=jnp.asarray(p), start_velocity=zero, end=jnp.asarray(-p), end_velocity=zero) for p in corners
    ]
    prob = rv.Problem(rv.Euclidean(3), agents, horizon=2.0, steps=16, kappa=0.1,
                      collision=rv.Collision(sigma=0.01, radius=0.15))  # fmt: skip
    sol = rv.solve(prob)
    assert sol.converged and rv.clearance(prob, sol.path).verdict == "proven clear", sol.status
    P = np.asarray(sol.path)
    v = np.diff(P, axis=1)
    spin = np.sum(P[:, :-1, 0] * v[..., 1] - P[:, :-1, 1] * v[..., 0], axis=1)  # each agent's z angular momentum
    assert np.all(spin > 1e-3) or np.all(spin < -1e-3), spin  # all turn the same way round the centre


@pytest.mark.study  # moved out of the quick tier (its 8-minute aim)
def test_refined_paths_lie_on_the_segments():
    from rvplan.study import refined

    prob = swap_problem(8)
    M = prob.manifold
    key = jax.random.PRNGKey(0)
    path = jax.vmap(jax.vmap(M.random_point))(jax.random.split(key, 2 * 9).reshape(2, 9, 2))
    fine = refined(prob, prob.unpacked(path), 4)  # a product's tuple path, packed
    assert fine.shape == (2, 33, 12)
    np.testing.assert_allclose(fine[:, ::4], path, atol=1e-12)
    d = jax.vmap(jax.vmap(M.dist))(path[:, :-1], path[:, 1:])  # (2, 8)
    pieces = jax.vmap(jax.vmap(M.dist))(fine[:, :-1], fine[:, 1:]).reshape(2, 8, 4)
    np.testing.assert_allclose(pieces, np.repeat(np.asarray(d)[..., None] / 4, 4, axis=-1), atol=1e-9)


@pytest.mark.study
def test_a_product_agent_ending_anywhere_on_a_level_set_converges_to_the_exact_solution():
    """ℝ² × ℝ (weights 1, 0.5), κ = 0, case 3 on S = {p_y = 0} (a LevelSet of the product's
    tuples): the free coordinates keep their start velocity (natural conditions D_tẋ = D_t²ẋ = 0
    along S), p_y is the cubic Hermite to y(T) = ẏ(T) = 0."""
    M = rv.Product([rv.Euclidean(2), rv.Euclidean(1)], weights=(1.0, 0.5))
    S = rv.LevelSet(M, lambda x: x[0][1:2])
    T, p0, v0, u0, w0 = 1.5, np.array([0.2, 0.7]), np.array([0.5, -0.4]), np.array([0.1]), np.array([0.3])

    def exact(t):
        a2 = (-3 * p0[1] - 2 * v0[1] * T) / T**2
        a3 = (2 * p0[1] + v0[1] * T) / T**3
        y = p0[1] + v0[1] * t + a2 * t**2 + a3 * t**3
        return np.stack([p0[0] + v0[0] * t, y, u0[0] + w0[0] * t], -1)

    steps, errors = [16, 32, 64], []
    for N in steps:
        agent = rv.Agent(start=(jnp.asarray(p0), jnp.asarray(u0)), start_velocity=(jnp.asarray(v0), jnp.asarray(w0)),
                         end_set=S)  # fmt: skip
        prob = rv.Problem(M, [agent], horizon=T, steps=N, kappa=0.0)
        assert prob.case == 3
        sol = rv.solve(prob)
        assert sol.converged, sol.status
        P, U = (np.asarray(a)[0] for a in sol.path)
        errors.append(np.max(np.abs(np.concatenate([P, U], -1) - exact(np.asarray(prob.times)))))
        b = rv.residual(sol).boundary
        assert b["end_on_set"] < 1e-12 and b["tangential_acceleration"] < 1e-8 and b["tangential_jerk"] < 1e-6, b
    assert abs(fitted_order(steps, errors) - 2.0) < 0.1, errors
