"""J_h against an independent implementation (tests/reference.py), and rvplan's solutions
against a dense Newton on that J_h: every case, cut-offs, pairs counted once."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import reference

import rvplan as rv
from rvplan.examples import sphere_example, sphere_point
from rvplan.starts import feasible_start


def _ring_with_cutoffs(N=10):
    """Five agents (ten pairs) with cut-off collisions and a cut-off cap; a user V."""
    agents = [
        rv.Agent(sphere_point(1.3 + 0.05 * i, 0.4 * i), jnp.zeros(3), end=sphere_point(1.2, 0.4 * i + 1.0),
                 end_velocity=jnp.zeros(3))
        for i in range(5)
    ]  # fmt: skip
    cap = rv.Cap(jnp.array([0.0, 0.0, 1.0]), 0.5, 0.01, cutoff=0.6)
    return rv.Problem(
        rv.Sphere(2), agents, horizon=1.5, steps=N, kappa=0.3, obstacles=[cap],
        collision=rv.Collision(0.02, radius=0.01, power=1.5, cutoff=1.5), potential=lambda X: 0.1 * jnp.sum(X[:, 2]),
    )  # fmt: skip


def _se2_bodies(N=12, case=2):
    M = rv.SE2(mass=2.0, inertia=0.5)
    ends = [
        (jnp.array([2.0, 0.2, 0.3]), None),
        (jnp.array([2.0, -0.6, -0.2]), None),
        (jnp.array([1.8, 1.0, 0.0]), None),
    ]
    agents = []
    for k, (end, _) in enumerate(ends):
        start = jnp.array([-2.0, 0.8 * (k - 1), 0.1 * k])
        if case == 2:
            agents.append(rv.Agent(start, jnp.array([0.5, 0.0, 0.0]), end=end, end_velocity=jnp.zeros(3)))
        else:
            S = rv.Circle(jnp.array([2.0, 0.0]), 1.0 + 0.2 * k)
            agents.append(rv.Agent(start, jnp.zeros(3), end_set=S, free_end_velocity=case == 4))
    disks = [rv.Disk(jnp.array([0.0, 0.1]), 0.4, 0.05, agent_radius=0.1),
             rv.Disk(jnp.array([0.3, -1.0]), 0.3, 0.05, agent_radius=0.1, cutoff=0.5)]  # fmt: skip
    return rv.Problem(M, agents, horizon=4.0, steps=N, kappa=0.2, obstacles=disks, collision=rv.Collision(0.05, 0.1))


def _plane_case(case, N=10):
    """Two agents in ℝ² ending on circles (cases 1, 3, 4) or at a point alone (case 4)."""
    M = rv.Euclidean(2)
    agents = []
    for k in range(2):
        start = jnp.array([-1.5, 0.6 * k])
        S = rv.Circle(jnp.array([1.0, 0.0]), 0.5 + 0.3 * k)
        end = jnp.array([1.0 + (0.5 + 0.3 * k), 0.0])
        kw = {1: dict(end=end, end_set=S), 3: dict(end_set=S), 4: dict(end_set=S, free_end_velocity=True)}[case]
        agents.append(rv.Agent(start, jnp.array([0.3, 0.0]), **kw))
    return rv.Problem(M, agents, horizon=2.0, steps=N, kappa=0.1, collision=rv.Collision(0.01))


PROBLEMS = {
    "sphere example": lambda: sphere_example(steps=12),
    "five agents, cut-offs, user V": _ring_with_cutoffs,
    "SE2 bodies and disks": _se2_bodies,
    "SE2 case 3": lambda: _se2_bodies(case=3),
    "SE2 case 4": lambda: _se2_bodies(case=4),
    "R2 case 1": lambda: _plane_case(1),
    "R2 case 3": lambda: _plane_case(3),
    "R2 case 4": lambda: _plane_case(4),
}


@pytest.mark.parametrize(
    "name", [pytest.param(n, marks=pytest.mark.study) if n.startswith("five") else n for n in PROBLEMS]
)
def test_energy_matches_the_independent_reference(name):
    """On the feasible start and on random perturbations of it, with random free end
    velocities: rv.energy and the reference J_h agree to rounding (and both are +∞ exactly
    where a node is infeasible)."""
    prob = PROBLEMS[name]()
    M = prob.manifold
    it = feasible_start(prob)
    rng = np.random.default_rng(7)
    ref_energy = jax.jit(lambda p, v: reference.energy(prob, p, v))
    checked = 0
    for scale in (0.0, 0.005, 0.02, 0.08):
        z = jnp.asarray(scale * rng.normal(size=it.path.shape))
        path = jax.vmap(jax.vmap(lambda x, v: M.exp(x, M.proj(x, v))))(it.path, z)
        path = path.at[:, 0].set(prob.start)
        v_end = it.v_end + jnp.asarray(0.3 * rng.normal(size=it.v_end.shape)) * (prob.case in (1, 3))
        mine = float(rv.energy(prob, path, v_end if prob.case in (1, 3) else None))
        ref = float(ref_energy(path, v_end if prob.case != 2 else prob.end_velocity))
        if not np.isfinite(ref):
            assert mine == ref == np.inf
            continue
        assert mine == pytest.approx(ref, rel=1e-12), (scale, mine, ref)
        checked += 1
    assert checked >= 3


@pytest.mark.parametrize(
    "make",
    [lambda: sphere_example(steps=16), pytest.param(lambda: _se2_bodies(N=24), marks=pytest.mark.study)],
    ids=["sphere example, cap + collision", "SE2, three bodies, disks + collisions"],
)
def test_solutions_match_a_dense_newton_on_the_reference_energy(make):
    """A multi-agent problem with barriers solved twice from the same start: by rvplan and by
    a dense Newton on the independent J_h (no shared code but the problem's data)."""
    prob = make()
    sol = rv.solve(prob, tol=1e-10)
    assert sol.converged, sol.status
    path, J, g = reference.dense_newton(prob, feasible_start(prob).path, tol=1e-9)
    assert g <= 1e-8  # the reference Newton's rounding floor: 1.3e-9 on the SE(2) bodies on an AMD EPYC
    assert float(sol.energy) == pytest.approx(J, rel=1e-11)
    np.testing.assert_allclose(np.asarray(sol.path), path, atol=1e-7)


def test_energy_is_one_program_and_new_path_values_build_nothing():
    # rv.energy runs as one compiled program of rvplan's cache (op by op it took seconds on its
    # first call and ~0.1 s on every later one): its first call at a structure builds (or loads)
    # that program, new values of the same shapes build nothing and compile nothing outside
    # it; J_h equals energy_of_path's.
    from rvplan import _programs
    from rvplan.energy import energy_of_path

    prob = sphere_example(steps=11)  # a structure of this test's own
    it = feasible_start(prob)
    path = it.path.at[:, 1:-1].multiply(1.0 + 1e-6)
    path, v = path / jnp.linalg.norm(path, axis=-1, keepdims=True), 0.9 * it.v_end
    before = len(_programs.build_log())
    rv.energy(prob, it.path, it.v_end)
    assert [e["name"] for e in _programs.build_log()[before:]] == ["rvplan.energy._energy_program"]
    compiles = []
    listener = lambda event, seconds, **_: compiles.append(event)  # noqa: E731
    jax.monitoring.register_event_duration_secs_listener(listener)
    try:
        before = len(_programs.build_log())
        J = float(rv.energy(prob, path, v))
        assert len(_programs.build_log()) == before
        assert "/jax/core/compile/backend_compile_duration" not in compiles
    finally:
        jax.monitoring.unregister_event_duration_listener(listener)
    assert J == pytest.approx(float(jax.jit(energy_of_path)(prob, path, v)), rel=1e-14)


def test_pairs_are_counted_once():
    """V at a node with three agents and nothing else: Σ_{i<j} σ/d_ij², by hand."""
    X = jnp.stack([sphere_point(1.0, 0.0), sphere_point(1.2, 0.5), sphere_point(0.8, 1.3)])
    agents = [rv.Agent(x, jnp.zeros(3), end=x, end_velocity=jnp.zeros(3)) for x in X]
    prob = rv.Problem(rv.Sphere(2), agents, horizon=1.0, steps=4, collision=rv.Collision(0.5))
    path = jnp.repeat(X[:, None], 5, axis=1)  # every agent at rest: J_h = T · V
    d = [np.arccos(np.clip(float(X[i] @ X[j]), -1, 1)) for i, j in ((0, 1), (0, 2), (1, 2))]
    assert float(rv.energy(prob, path)) == pytest.approx(sum(0.5 / di**2 for di in d), rel=1e-12)
