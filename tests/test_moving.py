"""Time in the potential (issue 21): obstacles that move (``velocity=``) and user potentials
V(X, t). References are independent of rvplan: numpy positions of the obstacles at each
sample time, an exact solution of the EL equation with a moving attractor."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from exact import fitted_order

import rvplan as rv
from rvplan.clearance import segments_clear
from rvplan.potentials import group_segment_bounds, obstacle_groups
from rvplan.problem import _takes_time
from rvplan.solvers import tangent as tg

R2 = rv.Euclidean(2)


def _unit(v):
    v = np.asarray(v, float)
    return v / np.linalg.norm(v)


def crossing_problem(N, velocity=(0.0, 1.0), tau=0.1, radius=0.1, horizon=1.0):
    """One agent from (0, 0) to (1, 0) at unit velocity (its free path: the straight line at
    constant speed); a disk starting at (0.5, −0.6) that, moving at ``velocity``, reaches the
    line at t = 0.6 where the agent is."""
    agent = rv.Agent(start=jnp.array([0.0, 0.0]), start_velocity=jnp.array([1.0, 0.0]),
                     end=jnp.array([1.0, 0.0]), end_velocity=jnp.array([1.0, 0.0]))  # fmt: skip
    v = None if velocity is None else jnp.asarray(velocity)
    disk = rv.Disk(jnp.array([0.5, -0.6]), radius, tau, velocity=v)
    return rv.Problem(R2, [agent], horizon=horizon, steps=N, kappa=0.1, obstacles=[disk])


def disk_clearance_numpy(prob, path, samples=64):
    """min over ``samples`` points of every segment of ‖q − c(t)‖ − r, c(t) = c + t w at the
    point's own time (numpy)."""
    ob = prob.obstacles[0]
    c, w, r = np.asarray(ob.center), np.asarray(ob.velocity), float(ob.radius)
    path = np.asarray(path)[0]
    h = float(prob.h)
    s = np.linspace(0.0, 1.0, samples)
    q = path[:-1, None] + s[:, None] * (path[1:] - path[:-1])[:, None]  # (N, S, 2): straight segments
    t = (np.arange(len(path) - 1)[:, None] + s[None]) * h
    return float(np.min(np.linalg.norm(q - (c + t[..., None] * w), axis=-1)) - r)


@pytest.mark.study  # moved out of the quick tier (its 8-minute aim)
def test_a_moving_disk_is_dodged_and_certified_where_it_is_at_each_time():
    moving, standing = crossing_problem(32), crossing_problem(32, velocity=None)
    sol, still = rv.solve(moving), rv.solve(standing)
    assert sol.converged and still.converged, (sol.status, still.status)
    # the standing disk at (0.5, −0.6) leaves the straight line almost alone; the moving one
    # crosses it, and the agent dodges
    assert float(jnp.max(jnp.abs(still.path[0, :, 1]))) < 5e-3
    assert float(jnp.max(jnp.abs(sol.path[0, :, 1]))) > 0.03
    cert = rv.clearance(moving, sol.path)
    assert cert.verdict == "proven clear", cert
    assert disk_clearance_numpy(moving, sol.path) > 0
    # the static problem's answer runs into the moving disk: the certificate sees it, and so
    # does the numpy reference (the disk where it is at every sample time)
    assert rv.clearance(moving, still.path).verdict == "crossing"
    assert disk_clearance_numpy(moving, still.path) < 0
    assert not bool(jax.jit(segments_clear)(moving, still.path))
    assert not np.isfinite(float(rv.energy(moving, still.path)))  # a node inside the moving disk
    # the residual of the discrete minimisers falls at O(h²) (V(x, t) at the node times)
    steps = [32, 64, 128]
    errors = [rv.residual(sol).el_max]
    for N in steps[1:]:
        s = rv.solve(crossing_problem(N))
        assert s.converged, (N, s.status)
        errors.append(rv.residual(s).el_max)
    assert abs(fitted_order(steps, errors) - 2.0) < 0.3, errors


def test_a_time_dependent_potential_converges_to_the_exact_solution():
    """V(X, t) = ½ k ‖x − c(t)‖² in ℝ²: x(t) = (sin 2t, cos t) solves x⁗ − κẍ + k(x − c) = 0
    for c = x + (x⁗ − κẍ)/k, so it is the exact minimiser with its own boundary data."""
    k, kappa, T = 4.0, 0.3, 1.5

    def x(t):
        return np.stack([np.sin(2 * t), np.cos(t)], -1)

    def dx(t):
        return np.stack([2 * np.cos(2 * t), -np.sin(t)], -1)

    def c(t):
        d4 = jnp.stack([16 * jnp.sin(2 * t), jnp.cos(t)])
        d2 = jnp.stack([-4 * jnp.sin(2 * t), -jnp.cos(t)])
        return jnp.stack([jnp.sin(2 * t), jnp.cos(t)]) + (d4 - kappa * d2) / k

    def V(X, t):
        return 0.5 * k * jnp.sum((X - c(t)) ** 2)

    steps, errors, residuals = [8, 16, 32], [], []
    for N in steps:
        agent = rv.Agent(start=x(0.0), start_velocity=dx(0.0), end=x(T), end_velocity=dx(T))
        prob = rv.Problem(R2, [agent], horizon=T, steps=N, kappa=kappa, potential=V)
        assert prob.potential_takes_time and prob.time_dependent
        sol = rv.solve(prob)
        assert sol.converged, sol.status
        errors.append(float(np.max(np.abs(np.asarray(sol.path[0]) - x(np.asarray(prob.times))))))
        residuals.append(rv.residual(sol).el_max)
    assert abs(fitted_order(steps, errors) - 2.0) < 0.1, errors
    assert abs(fitted_order(steps, residuals) - 2.0) < 0.1, residuals
    assert errors[-1] < 2e-3


def sphere_standing_agent(N, offset):
    """An agent at rest at x for the whole horizon (T = 1) on S², and a cap of radius 0.05
    whose centre moves at speed 1 along a great circle that passes ``offset`` from x, abreast
    of it at t = 4.5 h: mid-segment 4."""
    M = rv.Sphere(2)
    x = _unit([0.0, 0.0, 1.0])
    h = 1.0 / N
    t_star = 4.5 * h
    # the centre's great circle: through p = exp_x(offset e_y), direction e_x there
    p = np.array([0.0, np.sin(offset), np.cos(offset)])
    e = np.array([1.0, 0.0, 0.0])
    c0 = np.cos(-t_star) * p + np.sin(-t_star) * e  # t_star before p
    w = -np.sin(-t_star) * p + np.cos(-t_star) * e  # unit, tangent at c0
    agent = rv.Agent(start=jnp.asarray(x), start_velocity=jnp.zeros(3), end=jnp.asarray(x), end_velocity=jnp.zeros(3))
    cap = rv.Cap(jnp.asarray(c0), 0.05, 1e-4, velocity=jnp.asarray(w))
    prob = rv.Problem(M, [agent], horizon=1.0, steps=N, kappa=0.0, obstacles=[cap])
    path = jnp.broadcast_to(jnp.asarray(x), (1, N + 1, 3))
    return prob, path, (c0, w)


def cap_clearance_numpy(prob, path, centre, samples=256):
    c0, w = centre
    x = np.asarray(path)[0, 0]  # the agent stands still
    t = np.linspace(0.0, float(prob.horizon), samples * prob.steps + 1)
    c = np.cos(t)[:, None] * c0 + np.sin(t)[:, None] * w
    return float(np.min(np.arccos(np.clip(c @ x, -1, 1))) - float(prob.obstacles[0].radius))


@pytest.mark.study  # moved out of the quick tier (its 8-minute aim)
def test_a_cap_moving_over_a_standing_agent_between_two_nodes_is_found():
    # at the nodes the cap is 1/16 rad away (clear), mid-segment it covers the agent: only the
    # centre's motion in the segment bound keeps the bound from proving the segment clear
    prob, path, centre = sphere_standing_agent(8, offset=0.0)
    assert cap_clearance_numpy(prob, path, centre) < 0
    (group,) = obstacle_groups(prob.obstacles)
    bounds = np.asarray(group_segment_bounds(prob.manifold, group, path, prob.times))[0, 0]  # (N,)
    assert bounds[4] < 0 < bounds[0]
    assert np.isfinite(float(rv.energy(prob, path)))  # every node is clear
    assert not bool(jax.jit(segments_clear)(prob, path))
    cert = rv.clearance(prob, path)
    assert cert.verdict == "crossing" and cert.obstacle < 0 and cert.obstacle_at[1] == 4, cert
    # the same cap passing 0.1 rad away: proven clear, its minimum that of numpy's samples
    prob, path, centre = sphere_standing_agent(8, offset=0.1)
    cert = rv.clearance(prob, path)
    ref = cap_clearance_numpy(prob, path, centre)
    assert cert.verdict == "proven clear" and bool(jax.jit(segments_clear)(prob, path))
    assert ref - 1e-12 <= cert.obstacle <= ref + 2e-3, (cert.obstacle, ref)


def test_node_potentials_take_the_obstacle_where_it_stands_and_agree_with_autodiff():
    # at time t the moving problem's V (and the written-out derivatives the Newton system
    # uses) equal those of a standing obstacle at the centre numpy puts there
    t = 0.37
    se2 = rv.SE2(mass=1.0, inertia=0.5)
    agents = [rv.Agent(start=jnp.array([0.0, 0.0, 0.0]), start_velocity=jnp.zeros(3), end=jnp.array([2.0, 0.0, 0.0]),
                       end_velocity=jnp.zeros(3)),
              rv.Agent(start=jnp.array([0.0, 1.0, 0.0]), start_velocity=jnp.zeros(3), end=jnp.array([2.0, 1.0, 0.0]),
                       end_velocity=jnp.zeros(3))]  # fmt: skip
    c, w = np.array([1.0, -1.5]), np.array([0.4, 2.0])

    def disk(centre, velocity):
        return rv.Disk(jnp.asarray(centre), 0.3, 0.05, agent_radius=0.1, cutoff=0.8, velocity=velocity)

    plane = [rv.Problem(se2, agents, horizon=1.0, steps=8, obstacles=[disk(c, jnp.asarray(w))]),
             rv.Problem(se2, agents, horizon=1.0, steps=8, obstacles=[disk(c + t * w, None)])]  # fmt: skip
    X_plane = jnp.array([[1.75, -0.76, 0.3], [1.3, 0.2, -1.0]])  # 0.6 and 0.97 from the centre at t
    S2 = rv.Sphere(2)
    c0, u = _unit([0.0, 0.3, 1.0]), _unit([1.0, 0.0, 0.0])
    w2 = 0.8 * u
    ct = np.cos(0.8 * t) * c0 + np.sin(0.8 * t) * u
    on_sphere = [
        rv.Problem(S2, [rv.Agent(start=jnp.array([1.0, 0.0, 0.0]), start_velocity=jnp.zeros(3),
                                 end=jnp.array([0.0, 1.0, 0.0]), end_velocity=jnp.zeros(3))],
                   horizon=1.0, steps=8, obstacles=[rv.Cap(jnp.asarray(centre), 0.2, 0.01, velocity=v)])
        for centre, v in ((c0, jnp.asarray(w2)), (ct, None))
    ]  # fmt: skip
    X_s2 = jnp.asarray(_unit(ct + 0.3 * _unit(np.cross(ct, [1.0, 0.0, 0.0]))))[None]
    for (moving, standing), X in ((plane, X_plane), (on_sphere, X_s2)):
        M = moving.manifold
        B = jax.vmap(M.tangent_basis)(X)
        z = jnp.zeros((X.shape[0], M.dim))
        V = float(tg._node_potential_z(moving, z, X, B, t))
        assert 0 < V < np.inf
        assert V == pytest.approx(float(tg._node_potential_z(standing, z, X, B)), rel=1e-12)
        assert float(tg._node_potential_z(moving, z, X, B, 0.0)) != pytest.approx(V, rel=1e-3)
        g, H = jax.jit(lambda X, B, p=moving: tg._potential_derivatives(p, X, B, t))(X, B)
        autodiff = lambda X, B, p=moving: tg.grad_and_hessian(lambda z: tg._node_potential_z(p, z, X, B, t), z)  # noqa: E731
        g_ad, H_ad = jax.jit(autodiff)(X, B)
        scale = float(jnp.max(jnp.abs(H_ad)))
        assert scale > 0
        np.testing.assert_allclose(g, g_ad, atol=1e-11 * scale)
        np.testing.assert_allclose(H, H_ad, atol=1e-11 * scale)


@pytest.mark.study  # moved out of the quick tier (its 8-minute aim)
def test_solvers_and_batches_agree_on_a_moving_obstacle():
    prob = crossing_problem(16)
    ref = rv.solve(prob)
    cg = rv.solve(prob, method="newton-cg")
    assert ref.converged and cg.converged, (ref.status, cg.status)
    assert float(cg.energy) == pytest.approx(float(ref.energy), rel=1e-8)
    # problems that differ in the disk's velocity only: one batch
    other = crossing_problem(16, velocity=(0.1, 1.1))
    sols = rv.solve_batch([prob, other])
    single = rv.solve(other)
    assert bool(np.all(sols.converged)), sols.status
    np.testing.assert_allclose(sols.energy, [float(ref.energy), float(single.energy)], rtol=1e-8)
    np.testing.assert_allclose(sols.path[1], single.path, atol=1e-6)


def test_moving_obstacles_and_timed_potentials_are_validated():
    S2 = rv.Sphere(2)
    agent = rv.Agent(start=jnp.array([1.0, 0.0, 0.0]), start_velocity=jnp.zeros(3), end=jnp.array([0.0, 1.0, 0.0]),
                     end_velocity=jnp.zeros(3))  # fmt: skip
    north = jnp.array([0.0, 0.0, 1.0])
    with pytest.raises(ValueError, match=r"obstacles\[0\]\.velocity: not tangent"):
        rv.Problem(S2, [agent], 1.0, 8, obstacles=[rv.Cap(north, 0.2, 0.01, velocity=jnp.array([0.0, 0.0, 1.0]))])
    with pytest.raises(ValueError, match=r"obstacles\[0\]\.velocity: expected the centre's shape"):
        rv.Problem(S2, [agent], 1.0, 8, obstacles=[rv.Cap(north, 0.2, 0.01, velocity=jnp.zeros(2))])
    with pytest.raises(ValueError, match=r"obstacles\[0\]: contains NaN"):
        rv.Problem(S2, [agent], 1.0, 8, obstacles=[rv.Cap(north, 0.2, 0.01, velocity=jnp.array([np.nan, 0.0, 0.0]))])
    # a disk clear of the start at t = 0 that sits on the fixed end at t = T
    line = rv.Agent(start=jnp.zeros(2), start_velocity=jnp.zeros(2), end=jnp.array([1.0, 0.0]),
                    end_velocity=jnp.zeros(2))  # fmt: skip
    moving = rv.Disk(jnp.array([1.0, -1.0]), 0.2, 0.01, velocity=jnp.array([0.0, 2.0]))
    with pytest.raises(ValueError, match=r"agents\[0\]\.end: inside obstacles\[0\]"):
        rv.Problem(R2, [line], 0.5, 8, obstacles=[moving])
    rv.Problem(R2, [line], 1.0, 8, obstacles=[moving])  # at T = 1 it has passed
    with pytest.raises(ValueError, match="Ball needs Euclidean"):
        rv.Problem(R2, [line], 1.0, 8, obstacles=[rv.Ball(jnp.array([0.5, 0.5]), 0.1, 0.01)])
    # which user potentials get the time
    assert not _takes_time(lambda X: X.sum()) and _takes_time(lambda X, t: X.sum() * t)

    def scaled(X, scale=2.0):
        return scale * X.sum()

    assert not _takes_time(scaled) and _takes_time(lambda X, *a: X.sum())
    assert not rv.Problem(R2, [line], 1.0, 8, potential=scaled).time_dependent


def test_a_ball_moving_through_three_dimensional_space_is_avoided():
    R3 = rv.Euclidean(3)
    agent = rv.Agent(start=jnp.zeros(3), start_velocity=jnp.array([1.0, 0.0, 0.0]), end=jnp.array([1.0, 0.0, 0.0]),
                     end_velocity=jnp.array([1.0, 0.0, 0.0]))  # fmt: skip
    c, w, r = np.array([0.5, -0.42, -0.42]), np.array([0.0, 0.7, 0.7]), 0.12  # reaches the line at t = 0.6
    ball = rv.Ball(jnp.asarray(c), r, 0.05, velocity=jnp.asarray(w))
    prob = rv.Problem(R3, [agent], horizon=1.0, steps=24, kappa=0.1, obstacles=[ball])
    sol = rv.solve(prob)
    assert sol.converged, sol.status
    assert rv.clearance(prob, sol.path).verdict == "proven clear"
    path, h = np.asarray(sol.path[0]), float(prob.h)
    s = np.linspace(0.0, 1.0, 64)
    q = path[:-1, None] + s[:, None] * (path[1:] - path[:-1])[:, None]
    t = (np.arange(len(path) - 1)[:, None] + s[None]) * h
    assert np.min(np.linalg.norm(q - (c + t[..., None] * w), axis=-1)) > r
    # the dodge is away from the ball's approach (−y, −z side): towards +y and +z
    k = int(round(0.6 / h))
    assert path[k, 1] > 0.02 and path[k, 2] > 0.02, path[k]


def test_figures_draw_a_moving_obstacle_where_it_is(tmp_path):
    import matplotlib

    matplotlib.use("Agg")
    from types import SimpleNamespace

    from rvplan.plot import GHOSTS, animate

    prob = crossing_problem(16)
    line = jnp.stack([jnp.linspace(0.0, 1.0, 17), jnp.zeros(17)], -1)[None]
    sol = SimpleNamespace(problem=prob, path=line, energy=0.0, status="a straight line")
    fig = rv.plot(sol)
    ghosts = [p for p in fig.axes[0].patches if p.get_gid() == "ghost"]
    centres = np.array([p.center for p in ghosts])
    t = np.linspace(0.0, 1.0, GHOSTS)
    np.testing.assert_allclose(centres, np.array([0.5, -0.6]) + t[:, None] * np.array([0.0, 1.0]), atol=1e-12)
    animate(sol, save=tmp_path / "moving.gif", frames=5)  # leaves its last frame drawn: t = T = 1
    ax = matplotlib.pyplot.gcf().axes[0]
    (mover,) = [p for p in ax.patches if p.get_gid() != "ghost" and p.get_alpha() == 0.85]
    np.testing.assert_allclose(mover.center, [0.5, 0.4], atol=1e-12)
    assert (tmp_path / "moving.gif").stat().st_size > 1000
    matplotlib.pyplot.close("all")
