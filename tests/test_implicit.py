"""Derivatives of optimal paths by the implicit function theorem, against finite differences
of re-solves (issue 9)."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import rvplan as rv

TOL = 1e-12  # re-solves to the rounding floor, so that central differences are clean
FD_STEP = 1e-5


def sphere_point(colat, lon):
    return jnp.stack([jnp.sin(colat) * jnp.cos(lon), jnp.sin(colat) * jnp.sin(lon), jnp.cos(colat)])


def sphere_problem(theta):
    """The paper's S² example with θ = (τ, σ, T, κ, cap tilt, colatitude of agent 0's start,
    cap radius, collision radius, end speed of agent 1)."""
    tau, sigma, T, kappa, tilt, colat0, radius, agent_radius, end_speed = theta
    end1 = sphere_point(1.25, 1.5 * np.pi)
    east = jnp.array([-jnp.sin(1.5 * np.pi), jnp.cos(1.5 * np.pi), 0.0])  # tangent at end1
    agents = [
        rv.Agent(sphere_point(colat0, 0.0), jnp.zeros(3), end=sphere_point(1.25, np.pi), end_velocity=jnp.zeros(3)),
        rv.Agent(sphere_point(1.25, np.pi / 2), jnp.zeros(3), end=end1, end_velocity=end_speed * east),
    ]
    centre = jnp.stack([jnp.sin(tilt), 0.0 * tilt, jnp.cos(tilt)])
    return rv.Problem(
        rv.Sphere(2),
        agents,
        horizon=T,
        steps=12,
        kappa=kappa,
        obstacles=[rv.Cap(centre, radius, tau)],
        collision=rv.Collision(sigma, radius=agent_radius),
    )


SPHERE_THETA = np.array([1.0, 0.5, 4.0, 0.3, 0.05, 1.25, np.pi / 4, 0.02, 0.1])


def se2_problem(theta):
    """One rigid body round a disk to a circle (case 3): θ = (disk x, disk y, τ, start speed,
    disk radius, end circle radius, end circle x)."""
    cx, cy, tau, speed, disk_radius, end_radius, end_x = theta
    agent = rv.Agent(
        jnp.array([-2.0, 0.1, 0.0]),
        jnp.stack([speed, 0.0 * speed, 0.3 + 0.0 * speed]),
        end_set=rv.Circle(jnp.stack([end_x, 0.0 * end_x]), end_radius),
    )
    disk = rv.Disk(jnp.stack([cx, cy]), disk_radius, tau=tau)
    return rv.Problem(rv.SE2(mass=2.0, inertia=0.5), [agent], horizon=3.0, steps=12, kappa=0.2, obstacles=[disk])


SE2_THETA = np.array([0.0, -0.1, 0.1, 1.0, 0.4, 0.5, 2.0])


def so3_problem(theta):
    """An attitude manoeuvre (case 2) with κ: θ = (κ, end rotation angle, T)."""
    kappa, angle, T = theta
    M = rv.SO3()
    axis = jnp.array([1.0, 2.0, 2.0]) / 3.0
    end = M.exp(jnp.eye(3), _hat(angle * axis))
    v0 = _hat(jnp.array([0.2, 0.0, -0.1]))
    agent = rv.Agent(jnp.eye(3), v0, end=end, end_velocity=jnp.zeros((3, 3)))
    return rv.Problem(M, [agent], horizon=T, steps=12, kappa=kappa)


def _hat(w):
    return jnp.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])


SO3_THETA = np.array([0.5, 1.2, 2.0])


def loss_weights(prob, seed=0):
    shape = (prob.n_agents, prob.steps + 1, *prob.manifold.point_shape)
    return jnp.asarray(np.random.default_rng(seed).normal(size=shape))


def make_loss(build, theta0):
    """(traced, concrete) θ ↦ (Σ W · path, J_h) of a solve: a linear functional of the path
    and the energy, whose derivatives (reverse and forward mode) are compared with central
    differences of re-solves."""
    W = loss_weights(build(jnp.asarray(theta0)))

    def loss(theta):
        sol = rv.solve(build(theta), tol=TOL)
        return jnp.stack([jnp.sum(W * sol.path), sol.energy])

    def loss_concrete(theta):
        sol = rv.solve(build(jnp.asarray(theta)), tol=TOL)
        assert sol.converged, sol.status
        return np.array([float(jnp.sum(W * sol.path)), float(sol.energy)])

    return loss, loss_concrete


def central_differences(f, theta0):
    """(len θ, outputs) central differences of f."""
    out = []
    for i in range(len(theta0)):
        e = np.zeros(len(theta0))
        e[i] = FD_STEP * max(1.0, abs(theta0[i]))
        out.append((f(theta0 + e) - f(theta0 - e)) / (2 * e[i]))
    return np.array(out)


@functools.cache
def sphere_differences():
    return central_differences(make_loss(sphere_problem, SPHERE_THETA)[1], SPHERE_THETA)


@pytest.mark.parametrize(
    "build, theta0",
    [
        pytest.param(sphere_problem, SPHERE_THETA, marks=pytest.mark.study),
        (se2_problem, SE2_THETA),
        pytest.param(so3_problem, SO3_THETA, marks=pytest.mark.study),
    ],
    ids=["S2", "SE2", "SO3"],
)
def test_reverse_and_forward_mode_agree_with_finite_differences_of_re_solves(build, theta0):
    """Every parameter kind: weights (τ, σ, κ), the horizon, obstacle position and radius,
    the collision radius, start data, end velocity, end-set data. The energy's row is the
    envelope theorem's derivative, checked against re-solves like the path's. Reverse mode
    under ``jax.jit``; forward mode (SE(2)) gives the path's own derivative too, which must be
    tangent to M at every node, not zero, and equal to differences of re-solved paths."""
    loss, loss_concrete = make_loss(build, theta0)
    fd = sphere_differences() if build is sphere_problem else central_differences(loss_concrete, theta0)
    jac = np.asarray(jax.jit(jax.jacrev(loss))(jnp.asarray(theta0))).T  # (len θ, 2)
    for out in range(2):  # the path functional, the energy
        scale = np.max(np.abs(fd[:, out]))
        assert scale > 1e-3  # the derivatives are not all zero
        np.testing.assert_allclose(jac[:, out], fd[:, out], rtol=1e-5, atol=1e-5 * scale)
    if build is not se2_problem:
        # forward mode here on SE(2); on S² notebook 05 checks it (jacfwd of a solve in the cap's
        # tilt: tangent to S², and its first-order prediction of re-solves off at second order),
        # each mode is one more compiled program
        return
    u = np.random.default_rng(1).normal(size=len(theta0))

    def with_path(theta):
        sol = rv.solve(build(theta), tol=TOL)
        return loss(theta), sol.path

    (_, path), (jvp, dpath) = jax.jvp(with_path, (jnp.asarray(theta0),), (jnp.asarray(u),))
    for out in range(2):
        assert abs(float(jvp[out]) - fd[:, out] @ u) <= 1e-5 * np.abs(fd[:, out]) @ np.abs(u)
    M = build(jnp.asarray(theta0)).manifold
    dpath = np.asarray(dpath)
    assert np.max(np.abs(dpath)) > 1e-2
    tangent = jax.vmap(jax.vmap(M.proj))(path, jnp.asarray(dpath))
    assert np.max(np.abs(np.asarray(tangent) - dpath)) < 1e-10  # the path moves along M
    step = FD_STEP * u / np.linalg.norm(u)
    plus, minus = (np.asarray(rv.solve(build(jnp.asarray(theta0 + sign * step)), tol=TOL).path) for sign in (1, -1))
    np.testing.assert_allclose(
        dpath, (plus - minus) / (2 * FD_STEP / np.linalg.norm(u)), atol=1e-5 * np.max(np.abs(dpath))
    )


@pytest.mark.study
def test_differentiable_through_solve_batch():
    theta0 = jnp.asarray(SPHERE_THETA)
    W = loss_weights(sphere_problem(theta0))

    def batch_loss(taus):
        probs = [sphere_problem(theta0.at[0].set(t)) for t in taus]
        sols = rv.solve_batch(probs, tol=TOL)
        return jnp.sum(W * sols.path) + 0.3 * jnp.sum(sols.energy)  # W broadcast over the batch

    taus = (1.0, 2.0)
    gb = np.asarray(jax.grad(batch_loss)(jnp.asarray(taus)))
    fd = sphere_differences()
    np.testing.assert_allclose(gb[0], fd[0, 0] + 0.3 * fd[0, 1], rtol=1e-5)  # τ = 1 is SPHERE_THETA's
    _, concrete = make_loss(sphere_problem, SPHERE_THETA)
    th, e = SPHERE_THETA.copy(), np.zeros(len(SPHERE_THETA))
    th[0], e[0] = taus[1], FD_STEP
    d = (concrete(th + e) - concrete(th - e)) / (2 * FD_STEP)  # the other member, from its own re-solves
    np.testing.assert_allclose(gb[1], d[0] + 0.3 * d[1], rtol=1e-5)
