"""Derivatives of optimal paths by the implicit function theorem, against finite differences
of re-solves (issue 9)."""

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
    """The paper's S² example with θ = (τ, σ, T, κ, cap tilt, colatitude of agent 0's start)."""
    tau, sigma, T, kappa, tilt, colat0 = theta
    agents = [
        rv.Agent(sphere_point(colat0, 0.0), jnp.zeros(3), end=sphere_point(1.25, np.pi), end_velocity=jnp.zeros(3)),
        rv.Agent(
            sphere_point(1.25, np.pi / 2), jnp.zeros(3), end=sphere_point(1.25, 1.5 * np.pi), end_velocity=jnp.zeros(3)
        ),
    ]
    centre = jnp.stack([jnp.sin(tilt), 0.0 * tilt, jnp.cos(tilt)])
    return rv.Problem(
        rv.Sphere(2),
        agents,
        horizon=T,
        steps=12,
        kappa=kappa,
        obstacles=[rv.Cap(centre, np.pi / 4, tau)],
        collision=rv.Collision(sigma),
    )


SPHERE_THETA = np.array([1.0, 0.5, 4.0, 0.3, 0.05, 1.25])


def se2_problem(theta):
    """One rigid body round a disk to a circle (case 3): θ = (disk x, disk y, τ, start speed)."""
    cx, cy, tau, speed = theta
    agent = rv.Agent(
        jnp.array([-2.0, 0.1, 0.0]),
        jnp.stack([speed, 0.0 * speed, 0.3 + 0.0 * speed]),
        end_set=rv.Circle(jnp.array([2.0, 0.0]), 0.5),
    )
    disk = rv.Disk(jnp.stack([cx, cy]), 0.4, tau=tau)
    return rv.Problem(rv.SE2(mass=2.0, inertia=0.5), [agent], horizon=3.0, steps=12, kappa=0.2, obstacles=[disk])


SE2_THETA = np.array([0.0, -0.1, 0.1, 1.0])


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
    W = loss_weights(build(jnp.asarray(theta0)))

    def loss(theta):
        sol = rv.solve(build(theta), tol=TOL)
        return jnp.sum(W * sol.path) + 0.3 * sol.energy

    def loss_concrete(theta):
        sol = rv.solve(build(jnp.asarray(theta)), tol=TOL)
        assert sol.converged, sol.status
        return float(jnp.sum(W * sol.path) + 0.3 * sol.energy)

    return loss, loss_concrete


def central_differences(f, theta0):
    out = []
    for i in range(len(theta0)):
        e = np.zeros(len(theta0))
        e[i] = FD_STEP * max(1.0, abs(theta0[i]))
        out.append((f(theta0 + e) - f(theta0 - e)) / (2 * e[i]))
    return np.array(out)


@pytest.mark.parametrize(
    "build, theta0",
    [(sphere_problem, SPHERE_THETA), (se2_problem, SE2_THETA), (so3_problem, SO3_THETA)],
    ids=["S2", "SE2", "SO3"],
)
def test_reverse_and_forward_mode_agree_with_finite_differences_of_re_solves(build, theta0):
    loss, loss_concrete = make_loss(build, theta0)
    fd = central_differences(loss_concrete, theta0)
    grad = np.asarray(jax.grad(loss)(jnp.asarray(theta0)))
    scale = np.max(np.abs(fd))
    np.testing.assert_allclose(grad, fd, rtol=1e-5, atol=1e-5 * scale)
    if build is not sphere_problem:
        return  # forward mode on S² only (each mode is one more compiled program)
    # forward mode along a random direction
    u = np.random.default_rng(1).normal(size=len(theta0))
    _, jvp = jax.jvp(loss, (jnp.asarray(theta0),), (jnp.asarray(u),))
    assert abs(float(jvp) - float(fd @ u)) <= 1e-5 * np.abs(fd) @ np.abs(u)


def test_energy_gradient_is_the_envelope_theorem():
    theta0 = jnp.asarray(SPHERE_THETA)
    sol = rv.solve(sphere_problem(theta0), tol=TOL)
    dJ = jax.grad(lambda th: rv.solve(sphere_problem(th), tol=TOL).energy)(theta0)
    # ∂J_h/∂θ at the fixed solution path, for the weights (which do not move fixed nodes)
    fixed = jax.grad(lambda th: rv.energy(sphere_problem(th), sol.path))(theta0)
    np.testing.assert_allclose(np.asarray(dJ)[:4], np.asarray(fixed)[:4], rtol=1e-8)


def test_differentiable_under_jit_and_through_solve_batch():
    theta0 = jnp.asarray(SPHERE_THETA)
    loss, _ = make_loss(sphere_problem, SPHERE_THETA)
    g = jax.grad(loss)(theta0)
    g_jit = jax.jit(jax.grad(loss))(theta0)
    np.testing.assert_allclose(np.asarray(g_jit), np.asarray(g), rtol=1e-9)
    W = loss_weights(sphere_problem(theta0))

    def batch_loss(taus):
        probs = [sphere_problem(theta0.at[0].set(t)) for t in taus]
        sols = rv.solve_batch(probs, tol=TOL)
        return jnp.sum(W * sols.path) + 0.3 * jnp.sum(sols.energy)

    taus = jnp.array([1.0, 2.0])
    gb = jax.grad(batch_loss)(taus)
    one = jax.grad(lambda t: loss(theta0.at[0].set(t)))
    np.testing.assert_allclose(np.asarray(gb), [float(one(t)) for t in taus], rtol=1e-7)


def test_the_path_moves_along_the_manifold():
    theta0 = jnp.asarray(SPHERE_THETA)
    dpath = jax.jacfwd(lambda th: rv.solve(sphere_problem(th), tol=TOL).path)(theta0)  # (n, N+1, 3, 6)
    path = rv.solve(sphere_problem(theta0), tol=TOL).path
    radial = jnp.einsum("akc,akcp->akp", path, dpath)
    assert float(jnp.max(jnp.abs(radial))) < 1e-10
