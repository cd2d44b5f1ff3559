"""Many agents (issue 8): cutoff potentials, neighbour lists, Newton–CG, list-based checks."""

import functools
import importlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import reference

import rvplan as rv
from rvplan import neighbors as nbm
from rvplan.clearance import clearance_profile, listed_segments_clear
from rvplan.energy import energy_of_path
from rvplan.examples import (
    alternating_start,
    dense_rings_example,
    flights_example,
    latitude_start,
    ring_example,
    sphere_point,
)
from rvplan.starts import feasible_start

S2 = rv.Sphere(2)


def _random_points(key, n):
    return jax.vmap(S2.random_point)(jax.random.split(key, n))


@pytest.mark.parametrize("kind", ["cap", "disk"])
def test_obstacle_cutoff_is_c2_zero_beyond_and_a_barrier(kind):
    if kind == "cap":
        ob = rv.Cap(jnp.array([0.0, 0.0, 1.0]), 0.3, 0.1, cutoff=0.2)
        M = S2

        def at(g):  # the point at gap g from the cap's edge along a meridian
            th = 0.3 + g
            return jnp.array([jnp.sin(th), 0.0, jnp.cos(th)])

        edge = 0.2
    else:
        ob = rv.Disk(jnp.array([1.0, -1.0]), 0.5, 0.1, agent_radius=0.1, cutoff=0.3)
        M = rv.Euclidean(2)

        def at(g):
            return jnp.array([1.0 + 0.6 + g, -1.0])

        edge = 0.3
    V = lambda g: ob.value(M, at(g))  # noqa: E731
    d1, d2 = jax.grad(V), jax.grad(jax.grad(V))
    for f in (V, d1, d2):  # value, slope and curvature all vanish at the influence distance
        assert abs(float(f(edge - 1e-9))) < 1e-4  # third derivative ~1e4 here
        assert float(f(edge + 1e-9)) == 0.0
    assert float(V(edge + 0.5)) == 0.0 and float(d1(edge + 0.5)) == 0.0
    assert float(V(0.01)) > float(V(0.05)) > float(V(0.1)) > 0.0  # decreasing, positive
    assert float(V(1e-4)) > 1e3 * float(V(0.1))  # still a barrier at contact
    assert np.isposinf(float(V(-0.01)))
    paper = (rv.Cap(ob.center, ob.radius, ob.tau) if kind == "cap" else rv.Disk(ob.center, 0.5, 0.1, 0.1)).value(
        M, at(1e-3)
    )
    assert abs(float(V(1e-3)) / float(paper) - 1.0) < 1e-2  # the paper's form near contact
    assert np.all(np.isfinite(np.asarray(jax.grad(V)(jnp.asarray(0.05)))))


def test_neighbour_lists_hold_exactly_the_pairs_within_reach():
    X = _random_points(jax.random.PRNGKey(0), 300)
    path = X[:, None, :]
    col = rv.Collision(sigma=1.0, cutoff=0.3)
    nb = nbm.build_complete(S2, col, path, 0.3, capacity=2)
    assert nb.capacity > 2 and not bool(nb.overflow())  # grown from 2
    D = np.arccos(np.clip(np.asarray(X @ X.T), -1, 1))
    want = {(i, j) for i in range(300) for j in range(i + 1, 300) if D[i, j] < 0.3 - 1e-9}
    nbr, valid = np.asarray(nb.nbr[0]), np.asarray(nb.valid[0])
    listed = [(i, int(nbr[i, s])) for i in range(300) for s in range(nb.capacity) if valid[i, s]]
    got = [(min(i, j), max(i, j)) for i, j in listed]
    assert len(got) == len(set(got)) and all(i != j for i, j in got)  # each unordered pair once
    assert want <= set(got) and all(D[i, j] < 0.3 + 1e-6 for i, j in got)
    small = nbm.build(S2, col, path, 0.3, 1)
    assert bool(small.overflow())  # a full slot table is reported, never silently truncated
    every = nbm.build(S2, col, path[:40], 3.5, 64)  # a reach beyond π lists every pair
    count = np.asarray(every.count[0])
    assert count.sum() == 40 * 39 // 2 and count.max() <= 20  # once each, half of 39 per agent
    idx = np.asarray(every.nbr[0])
    assert {(min(i, int(j)), max(i, int(j))) for i in range(40) for j in idx[i, : count[i]]} == {
        (i, j) for i in range(40) for j in range(i + 1, 40)
    }


def _planar_fleet(n, cutoff, se2=False, seed=0):
    """n agents from a jittered grid (spacing 0.25) to a shuffled one, and their straight paths."""
    rng = np.random.default_rng(seed)
    side = int(np.ceil(np.sqrt(n)))
    grid = 0.25 * np.stack(np.meshgrid(np.arange(side), np.arange(side)), -1).reshape(-1, 2)[:n]
    a = grid + rng.uniform(-0.05, 0.05, (n, 2))
    b = grid[rng.permutation(n)] + rng.uniform(-0.05, 0.05, (n, 2))
    M = rv.SE2() if se2 else rv.Euclidean(2)
    pose = (lambda q: np.array([q[0], q[1], 0.3])) if se2 else (lambda q: q)
    zero = np.zeros(3 if se2 else 2)
    agents = [rv.Agent(start=pose(p), start_velocity=zero, end=pose(q), end_velocity=zero) for p, q in zip(a, b)]
    prob = rv.Problem(M, agents, horizon=1.0, steps=6, collision=rv.Collision(0.01, radius=0.01, cutoff=cutoff))
    s = np.linspace(0.0, 1.0, 7)[None, :, None]
    ends = np.stack([pose(p) for p in a]), np.stack([pose(q) for q in b])
    return prob, (1 - s) * ends[0][:, None] + s * ends[1][:, None]


@pytest.mark.study  # moved out of the quick tier (its 8-minute aim)
def test_host_partner_count_is_the_compiled_lists_count():
    # ``solver_count`` sizes the solvers' slots without compiling: the count of the lists at
    # the solvers' reach (never less, where a pair sits at the reach to rounding)
    rings = dense_rings_example(40, steps=8)
    flights = flights_example(n_agents=40, steps=12, seed=3, lengths=(0.3, 0.6), radius=0.02, cutoff=0.15)
    cases = [
        (rings, latitude_start(rings)),
        (rings, alternating_start(rings)),
        (flights, np.asarray(feasible_start(flights).path)),
        _planar_fleet(60, 0.3),
        _planar_fleet(60, 0.3, se2=True),
        _planar_fleet(36, None),  # no cut-off: every pair is listed
    ]
    for prob, path in cases:
        path = np.asarray(path)
        want = int(np.max(np.asarray(nbm.solver_lists(prob, path).count)))
        assert want > 0
        assert nbm.solver_count(prob, path) == want
        assert nbm.solver_count(prob, path.astype(np.float32)) >= want
    assert nbm.solver_count(*_planar_fleet(36, None)) == 18  # owns(): 18 of an agent's 35
    # two agents at rest exactly the reach apart: listed by the host count, not beyond it
    prob, _ = _planar_fleet(2, 0.3)
    at = np.zeros((2, 7, 2))
    at[1, :, 0] = 0.3
    assert nbm.solver_count(prob, at) == 1
    at[1, :, 0] = 0.3 * (1 + 1e-6)
    assert nbm.solver_count(prob, at) == int(np.max(np.asarray(nbm.solver_lists(prob, at).count))) == 0


@pytest.mark.parametrize(
    "n, density, capacity",
    [(1024, 0.02, 40), (1000, 0.05, 40), (37, 0.5, 8), (5, 0.9, 8), (64, 0.0, 8), (64, 1.0, 8), (31, 0.3, 16)],
)
def test_first_true_finds_each_rows_first_entries_in_order(n, density, capacity):
    # the lists' compaction (packed words, binary searches): word boundaries, rows shorter than
    # a word, empty and full rows, more True entries than slots
    mask = np.random.default_rng(n).random((50, n)) < density
    mask[0] = False
    mask[1] = True
    first, count = jax.jit(nbm.first_true, static_argnums=1)(jnp.asarray(mask), capacity)
    first, count = np.asarray(first), np.asarray(count)
    np.testing.assert_array_equal(count, mask.sum(axis=1))
    for row, f, c in zip(mask, first, count):
        want = np.flatnonzero(row)[:capacity]
        np.testing.assert_array_equal(f[: min(c, capacity)], want)


def test_list_energy_equals_the_all_pairs_energy_with_a_cutoff():
    prob = ring_example(n_agents=12, steps=10, sigma=0.02).replace(collision=rv.Collision(sigma=0.02, cutoff=0.7))
    key = jax.random.PRNGKey(1)
    from rvplan.starts import geodesic_start

    it = geodesic_start(prob)
    noise = 0.05 * jax.random.normal(key, it.path.shape)
    path = jax.vmap(jax.vmap(S2.exp))(it.path, jax.vmap(jax.vmap(S2.proj))(it.path, noise))
    path = path.at[:, 0].set(prob.start).at[:, -1].set(prob.end)
    nb = nbm.build_complete(S2, prob.collision, path, nbm.solver_reach(prob, path))
    # jitted (one program each), not op by op: eager dispatch compiles every primitive apart
    value_and_grad = jax.jit(jax.value_and_grad(lambda p, nb: energy_of_path(prob, p, it.v_end, nb)))
    dense, g_d = value_and_grad(path, None)
    listed, g_l = value_and_grad(path, nb)
    dense, listed = float(dense), float(listed)
    assert abs(dense - listed) <= 1e-12 * abs(dense)
    # J_h lives on the sphere: its ambient gradient's normal part depends on how each pair's
    # distance is written (log_x y or log_y x), the tangent part is J_h's own
    g_d, g_l = (jax.vmap(jax.vmap(S2.proj))(path, g) for g in (g_d, g_l))
    assert float(jnp.max(jnp.abs(g_d - g_l))) <= 1e-10 * float(jnp.max(jnp.abs(g_d)))


def _crossing_problem(n, *gaps):
    """n agents; agents 0 and 1 swap colatitudes on meridians ``gaps[0]`` apart (0: through each
    other), and with a second gap agents 2 and 3 likewise half the globe away."""
    agents = []
    for i in range(n):
        lon = 0.5 * i
        if i < 2 * len(gaps):  # agent 2p + 1 flies the mirror route of agent 2p, ``gaps[p]`` apart
            base, g, up = np.pi * (i // 2), gaps[i // 2], i % 2
            a = sphere_point(np.pi / 2 - 0.2 + 0.4 * up, base + g * up)
            b = sphere_point(np.pi / 2 + 0.2 - 0.4 * up, base + g * up)
        else:
            a, b = sphere_point(1.0, lon), sphere_point(1.1, lon)
        agents.append(rv.Agent(start=a, start_velocity=jnp.zeros(3), end=b, end_velocity=jnp.zeros(3)))
    return rv.Problem(S2, agents, horizon=1.0, steps=9, collision=rv.Collision(sigma=1e-3, radius=0.01, cutoff=0.2))


@pytest.mark.parametrize("gap", [0.0, 0.05])
def test_list_certificate_and_segment_test_match_the_all_pairs_ones(gap):
    prob = _crossing_problem(40, gap)  # > DENSE_MAX_AGENTS: rv.clearance goes through lists
    from rvplan.clearance import segments_clear
    from rvplan.starts import geodesic_start

    path = geodesic_start(prob).path
    c = rv.clearance(prob, path)
    # agents 0 and 1 meet on the equator at t = T/2, between nodes 4 and 5, ``gap`` apart
    # (the exact minimum); every other pair is farther
    _, dist, _ = clearance_profile(prob, path, 16)
    assert float(jnp.min(dist[1:])) > gap + 1e-3
    assert c.pair_at[:3] == (0, 1, 4)
    if gap == 0.0:
        assert c.verdict == "crossing" and c.pair_distance <= 1e-9
    else:
        # the same minimum by two code paths (lists and the all-pairs profile): to rounding
        assert c.verdict == "proven clear" and gap - 1e-12 <= c.pair_distance <= float(jnp.min(dist)) * (1 + 1e-14)
    nb = nbm.build_complete(S2, prob.collision, path, nbm.solver_reach(prob, path))
    assert bool(listed_segments_clear(prob, path, nb, 16)) == bool(segments_clear(prob, path)) == (gap > 0.02)
    assert c.feasible == (gap > 0.02)


def _cg_ring():
    # a reach of 1.1 lists two partners for some agent at the start (the overflow test's one
    # slot overflows at once); one problem for both tests, so their programs are shared
    return ring_example(n_agents=6, steps=16, sigma=0.01).replace(collision=rv.Collision(sigma=0.01, cutoff=1.1))


@pytest.mark.study  # moved out of the quick tier (its 8-minute aim)
def test_newton_cg_reaches_the_banded_newton_solution():
    prob = _cg_ring()
    a = rv.solve(prob, method="newton-banded")
    b = rv.solve(prob, method="newton-cg")
    assert a.converged and b.converged and b.method == "newton-cg" and a.method == "newton"
    assert abs(float(a.energy) - float(b.energy)) <= 1e-10 * abs(float(a.energy))
    assert float(jnp.max(jnp.abs(a.path - b.path))) < 1e-6
    assert b.cg_iterations >= b.iterations - 1 and b.capacity >= 1
    assert min(reference.dense_clearance(prob, b.path)) > 0  # numpy, 257 points per segment
    # the trust-region history: an accepted step was feasible with ρ above the threshold (or a
    # negligible one at the floor); an infeasible trial has ρ = −∞ and was not taken
    rows = b.history[1:]
    assert rows.shape == (b.iterations, 8)
    J, step, cg, radius, rho, why = rows[:, 0], rows[:, 2], rows[:, 3], rows[:, 4], rows[:, 5], rows[:, 7]
    taken = step > 0
    assert taken.sum() >= 1 and np.all(why[taken] == 0) and np.all(radius > 0) and np.all(cg >= 1)
    assert np.all((rho[taken] > 1e-4) | (np.abs(np.diff(np.r_[b.history[0, 0], J])[taken]) < 1e-9 * abs(J[-1])))
    assert np.all(np.isneginf(rho[why > 0])) and not np.any(taken[why > 0])
    assert np.all(np.diff(J) <= 1e-9 * abs(J[-1]))  # the energy never rises
    # both solvers evaluate their start in their loop's first turn (no copy of J_h before the
    # loop; no iteration): history row 0 holds the start's J_h and a finite gradient measure
    it0 = feasible_start(prob)
    J0 = float(rv.energy(prob, it0.path, it0.v_end))
    for sol in (a, b):
        assert float(sol.history[0, 0]) == pytest.approx(J0, rel=1e-12) and np.isfinite(float(sol.history[0, 1]))
        assert float(sol.history[0, 0]) > float(sol.energy)


@pytest.mark.study
def test_newton_cg_with_a_user_potential_reaches_the_banded_newton_solution():
    # a user potential couples the agents: no per-agent bands, the products by jax.linearize and
    # the preconditioner from every term's Gauss–Newton blocks (newton_cg.agent_bands)
    ring = _cg_ring()
    agents = [
        rv.Agent(start=x0, start_velocity=v0, end=x1, end_velocity=v1)
        for x0, v0, x1, v1 in zip(ring.start, ring.start_velocity, ring.end, ring.end_velocity)
    ]
    prob = rv.Problem(
        ring.manifold,
        agents,
        horizon=ring.horizon,
        steps=ring.steps,
        kappa=ring.kappa,
        obstacles=ring.obstacles,
        collision=ring.collision,
        potential=lambda X: 0.3 * jnp.sum(X[:, 2]) + 0.1 * jnp.sum(X[:, 0] * X[:, 1]),
    )
    a = rv.solve(prob, method="newton-banded")
    b = rv.solve(prob, method="newton-cg")
    assert a.converged and b.converged and b.method == "newton-cg", (a.status, b.status)
    assert abs(float(a.energy) - float(b.energy)) <= 1e-10 * abs(float(a.energy))
    assert float(jnp.max(jnp.abs(a.path - b.path))) < 1e-6
    assert float(jnp.max(jnp.abs(b.path - _cg_ring_solution().path))) > 1e-3  # the potential moved it


@functools.cache
def _cg_ring_solution():
    return rv.solve(_cg_ring(), method="newton-banded")


@pytest.mark.study
def test_newton_cg_keeps_its_system_after_a_rejected_trial_without_changing_an_iterate(monkeypatch):
    # the passing agents from their latitude circles reject a quarter of their trials; the turn after
    # each runs CG on the kept system, which must be the one formed again at the same iterate
    from rvplan import _programs
    from rvplan.examples import passing_example
    from rvplan.solvers import newton_cg as ncg

    prob = passing_example(steps=32)
    init = latitude_start(prob)
    kept = rv.solve(prob, init=init, method="newton-cg")
    hk = np.asarray(kept.history)
    # the turns before the end game (gradient measure above 1), where two programs' rounding
    # (the same arithmetic in other kernels: 1e-13 apart at LLVM level 0) cannot yet decide the
    # path (it grows as the gradient falls: 1e-10 at a measure of 15, 5e-9 at 0.24, 3e-7 at 5e-4);
    # a wrong kept system changes the turn after a rejection at O(1)
    early = int(np.flatnonzero(hk[1:, 1] < 1.0)[0]) + 1
    assert kept.converged and int(np.sum(hk[1:early, 2] == 0)) >= 3
    monkeypatch.setattr(ncg, "KEEP_SYSTEM", False)
    monkeypatch.setenv("RVPLAN_CACHE", "0")  # neither read nor store the program traced without it
    _programs.clear()
    try:
        formed = rv.solve(prob, init=init, method="newton-cg")
    finally:
        _programs.clear()
    # (after it the two may leave the latitude circles' saddle at different turns, or one not at all)
    np.testing.assert_allclose(np.asarray(formed.history)[:early], hk[:early], rtol=1e-9, atol=0)


@pytest.mark.parametrize("written_out", [True, False])
def test_newton_cg_preconditioner_solves_each_agents_shifted_band(written_out, monkeypatch):
    # factor_agents factorises every agent's band (by written-out arithmetic, W = L⁻¹ with the
    # products written out, or by LAPACK), shifted where it is not positive definite; the
    # preconditioner then solves with exactly the bands it returns, and _apply_P multiplies by them
    from rvplan.solvers import newton_cg as ncg
    from rvplan.solvers.linalg import banded_to_dense

    monkeypatch.setattr(ncg, "_WRITTEN_OUT", written_out)
    rng = np.random.default_rng(4)
    n, K, m = 3, 9, 2
    diag = rng.normal(size=(n, K, m, m))
    diag = diag + np.swapaxes(diag, -1, -2) + 8.0 * np.eye(m)
    sub1, sub2 = rng.normal(size=(n, K, m, m)), rng.normal(size=(n, K, m, m))
    sub1[:, 0], sub2[:, :2] = 0.0, 0.0
    diag[1, 5] = -diag[1, 5]  # agent 1 indefinite: it takes a shift
    factors, shifted = jax.jit(ncg.factor_agents)(tuple(jnp.asarray(a) for a in (diag, sub1, sub2)))
    r = rng.normal(size=(K, n, m))
    x = np.asarray(jax.jit(ncg.precondition)((factors, shifted), jnp.asarray(r)))
    for a in range(n):
        P = np.asarray(banded_to_dense(*(s[a] for s in shifted)))
        assert np.all(np.linalg.eigvalsh(P) > 0)
        exact = np.linalg.solve(P, r[:, a].ravel()).reshape(K, m)
        np.testing.assert_allclose(x[:, a], exact, rtol=1e-11, atol=1e-11)
        shift = (np.asarray(shifted[0][a]) - diag[a])[..., 0, 0]
        assert (np.max(np.abs(shift)) > 0) == (a == 1)  # only the indefinite agent was shifted
    back = ncg._apply_P((factors, shifted), jnp.asarray(x), jnp.ones((K, n, m)))
    np.testing.assert_allclose(np.asarray(back), r, rtol=1e-11, atol=1e-11)


@pytest.mark.study  # moved out of the quick tier (its 8-minute aim)
def test_newton_cg_grows_an_overflowing_capacity(monkeypatch):
    import importlib

    solve_mod = importlib.import_module("rvplan.solve")

    prob = _cg_ring()
    ref = rv.solve(prob, method="newton-banded")  # the reference the test above checks newton-cg against
    calls = []
    real = solve_mod._capacity_for

    def tight(count):
        calls.append(count)
        return 1 if len(calls) == 1 else real(count)

    monkeypatch.setattr(solve_mod, "_capacity_for", tight)
    sol = rv.solve(prob, method="newton-cg")
    assert sol.capacity_grown and sol.capacity == sol.capacity_grown[-1] > 1
    assert sol.converged and abs(float(sol.energy) - float(ref.energy)) <= 1e-10 * abs(float(ref.energy))


@pytest.mark.study  # moved out of the quick tier (its 8-minute aim)
def test_newton_cg_rejects_an_overflowing_trial_before_it_grows_the_capacity(monkeypatch):
    # A trial whose lists overflow is rejected (the radius shrunk) up to OVERFLOW_REJECTS times
    # since the last accepted step before the capacity grows. Here the lists are made to overflow
    # wherever a trial is farther from the start than twice the solution is: the solve must reach
    # the same minimum without a second program; with no rejections allowed it grows, as before.
    from rvplan import _programs
    from rvplan.solvers import newton_cg as ncg

    prob = _cg_ring()
    ref = rv.solve(prob, method="newton-cg")
    start = np.asarray(feasible_start(prob).path)
    reach = 2.0 * float(np.max(np.abs(np.asarray(ref.path) - start)))
    real = ncg.neighbour_lists

    def lists(prob_, path, capacity):
        nb = real(prob_, path, capacity)
        far = jnp.max(jnp.abs(path - start)) > reach
        return nb._replace(count=jnp.where(far, capacity + 1, nb.count))

    monkeypatch.setattr(ncg, "neighbour_lists", lists)
    monkeypatch.setenv("RVPLAN_CACHE", "0")  # neither read nor store these programs
    out, allowed = {}, ncg.OVERFLOW_REJECTS
    assert allowed > 0
    try:
        for rejects in (allowed, 0):
            monkeypatch.setattr(ncg, "OVERFLOW_REJECTS", rejects)
            _programs.clear()
            out[rejects] = rv.solve(prob, method="newton-cg")
    finally:
        _programs.clear()
    kept, grown = out[allowed], out[0]
    assert grown.capacity_grown  # the forced overflow happens on this path
    assert kept.capacity_grown == () and kept.capacity == ref.capacity
    h = np.asarray(kept.history)[1 : kept.iterations + 1]
    assert np.any((h[:, 2] == 0) & np.isneginf(h[:, 5]))  # the rejected trial (ρ = −∞)
    for sol in (kept, grown):
        assert sol.converged and abs(float(sol.energy) - float(ref.energy)) <= 1e-10 * abs(float(ref.energy))


def test_flights_converge_certified_through_the_automatic_choice():
    prob = flights_example(n_agents=40, steps=12, seed=3, lengths=(0.3, 0.6), radius=0.02, cutoff=0.15)
    assert prob.n_agents > importlib.import_module("rvplan.solve").CG_ABOVE_AGENTS
    sol = rv.solve(prob)  # method="newton": Newton–CG above CG_ABOVE_AGENTS agents
    assert sol.method == "newton-cg" and sol.converged, sol.status
    rep = rv.residual(sol)
    assert rep.clearance.proven and min(reference.dense_clearance(prob, sol.path)) > 0
    assert np.all(np.isfinite(np.asarray(sol.path)))


def test_batch_and_traced_solves_refuse_newton_cg_by_name():
    prob = _cg_ring()
    with pytest.raises(ValueError, match="'newton-cg' is not available in solve_batch"):
        rv.solve_batch([prob, prob], method="newton-cg")
    with pytest.raises(ValueError, match="'newton-cg' is not available in a traced"):
        jax.grad(lambda s: rv.solve(prob.replace(kappa=s), method="newton-cg").energy)(0.1)
    with pytest.raises(ValueError, match="method"):
        rv.solve(prob, method="cg")


@pytest.mark.parametrize("which", ["ring", pytest.param("se2 case 3", marks=pytest.mark.study)])
def test_newton_cg_pair_terms_are_the_hessian_of_the_listed_energy(which):
    """Newton–CG writes the pair terms' gradient and Hessian out (closed-form distance
    derivatives, the end node on S by autodiff): they must be J_h's, which autodiff of the
    listed energy through ``retract`` gives independently."""
    from rvplan.examples import se2_example
    from rvplan.solvers import newton_cg as ncg
    from rvplan.solvers import tangent as tg
    from rvplan.starts import feasible_start

    if which == "ring":
        prob = ring_example(n_agents=10, steps=8, sigma=0.02).replace(collision=rv.Collision(sigma=0.02, cutoff=0.9))
    else:  # the end node free on a circle, plane distances of SE(2) positions
        prob = se2_example(steps=8, case=3)
        prob = prob.replace(collision=rv.Collision(sigma=0.1, radius=0.15, cutoff=2.5))
    it = feasible_start(prob)
    nb = nbm.solver_lists(prob, it.path)
    assert int(jnp.sum(nb.count)) > 0
    K, n, m = prob.steps + 1, prob.n_agents, prob.manifold.dim

    def parts(it, nb, v):
        fr = tg.frame(prob, it)
        used = tg.used_mask(prob, fr, it.path.dtype).reshape(K, n, m)

        def full(Z):
            return jax.grad(lambda z: ncg.energy(prob, tg.retract(prob, it, fr, z), nb))(Z) * used

        def rest(Z):
            return jax.grad(lambda z: energy_of_path(prob, *tg.retract(prob, it, fr, z), collisions=False))(Z) * used

        g_ref, Hv_ref = jax.jvp(full, (jnp.zeros((K, n, m)),), (v * used,))
        pt = ncg.pair_terms(prob, it, fr, nb)
        g_rest, Hv_rest = jax.jvp(rest, (jnp.zeros((K, n, m)),), (v * used,))
        g = g_rest + jnp.concatenate([pt.grad, jnp.zeros((1, n, m))]) * used
        Hv = Hv_rest + ncg.pair_product(pt, v * used) * used
        # the solver's own form of the rest: every agent's banded system (written-out derivatives)
        g_sys, bands = ncg.agent_systems(prob, it, fr)
        Hv_sys = ncg.agent_products(bands, v * used) * used
        return g_ref, Hv_ref, g, Hv, g_ref - g_rest, (g_rest, Hv_rest, g_sys * used, Hv_sys)

    v = jax.random.normal(jax.random.PRNGKey(2), (K, n, m))
    g_ref, Hv_ref, g, Hv, g_pairs, rest = jax.jit(parts)(it, nb, v)
    assert float(jnp.max(jnp.abs(g_pairs))) > 1e-3 * float(jnp.max(jnp.abs(g_ref)))  # the pairs matter here
    assert float(jnp.max(jnp.abs(g - g_ref))) <= 1e-10 * float(jnp.max(jnp.abs(g_ref)))
    assert float(jnp.max(jnp.abs(Hv - Hv_ref))) <= 1e-10 * float(jnp.max(jnp.abs(Hv_ref)))
    g_rest, Hv_rest, g_sys, Hv_sys = rest
    assert float(jnp.max(jnp.abs(g_sys - g_rest))) <= 1e-10 * float(jnp.max(jnp.abs(g_rest)))
    assert float(jnp.max(jnp.abs(Hv_sys - Hv_rest))) <= 1e-10 * float(jnp.max(jnp.abs(Hv_rest)))


@pytest.mark.parametrize("gaps", [(0.05, 0.3), (0.03, 0.021), (0.021, 0.0201), (0.03, 0.0), (0.0, 0.0)])
def test_listed_segment_test_samples_only_the_unsettled_pairs(gaps, monkeypatch):
    """The trial test samples only the pair segments its bound leaves open (a gap of 0.05 and
    more: none; 0.03: the 16 samples prove it; 0.021: the finer grid does; 0.0201 and 0: nothing
    can), and answers as the all-pairs test does, also one open pair segment per batch."""
    from rvplan.clearance import segments_clear
    from rvplan.starts import geodesic_start

    cl = importlib.import_module("rvplan.clearance")
    prob = _crossing_problem(40, *gaps)
    path = geodesic_start(prob).path
    want = bool(segments_clear(prob, path))  # every pair, independently of the lists
    assert want == (min(gaps) >= 0.021)
    nb = nbm.build_complete(S2, prob.collision, path, nbm.solver_reach(prob, path))
    open_ = nb.valid[:-1] & ~(cl.listed_pair_bounds(prob, path, nb) > cl.bound_margin(path))
    assert int(jnp.sum(open_)) == sum(g < 0.05 for g in gaps)
    assert bool(jax.jit(lambda p, nb: listed_segments_clear(prob, p, nb))(path, nb)) == want
    monkeypatch.setattr(cl, "_budget", lambda slots, n: 1)  # one open pair segment per batch
    assert bool(jax.jit(lambda p, nb: listed_segments_clear(prob, p, nb))(path, nb)) == want


def test_alternating_start_breaks_the_rings_symmetry():
    prob = dense_rings_example(16, steps=8)
    P, L = alternating_start(prob, amplitude=0.03), latitude_start(prob)
    assert P.shape == L.shape == (16, 9, 3)
    np.testing.assert_allclose(np.linalg.norm(P, axis=-1), 1.0, atol=1e-14)
    np.testing.assert_allclose(P[:, 0], np.asarray(prob.start), atol=1e-14)
    np.testing.assert_allclose(P[:, -1], np.asarray(prob.end), atol=1e-14)
    colat = lambda X: np.arccos(np.clip(X[..., 2], -1.0, 1.0))  # noqa: E731
    moved = colat(P[:, 4]) - colat(L[:, 4])  # mid-time: sin(π/2) = 1
    np.testing.assert_allclose(moved[0:8:2], -0.03, atol=1e-12)  # first ring's even agents: poleward
    np.testing.assert_allclose(moved[8:16:2], 0.03, atol=1e-12)  # second ring's: equatorward
    np.testing.assert_allclose(P[1::2], L[1::2], atol=0)  # the others stay on their circles
    assert min(reference.dense_clearance(prob, P)) > 0  # feasible along every segment (numpy)
    with pytest.raises(ValueError, match="alternating_start"):
        alternating_start(ring_example(n_agents=3, steps=8))  # no two rings


@pytest.mark.study  # moved out of the quick tier (its 8-minute aim)
def test_many_agents_from_a_users_path_are_checked_while_the_solver_compiles():
    # a user's path of many agents is checked along its segments (the certificate) after the
    # solver is traced and while it compiles (rvplan.solve._solve_cg): an infeasible one is
    # still refused with the same ValueError, and the certificate's programs built in the
    # background are the ones rv.clearance runs (nothing compiled again)
    from rvplan import _programs

    cl = importlib.import_module("rvplan.clearance")
    prob = dense_rings_example(36, steps=8)
    path = np.array(latitude_start(prob))
    assert nbm.pairs_listed(prob)
    pole = np.array([0.0, 0.0, 1.0])
    bad = path.copy()
    bad[0, 4] = pole  # a node at the cap's centre
    with pytest.raises(ValueError, match="init: the path is infeasible"):
        rv.solve(prob, init=bad)
    bent = path.copy()
    theta = np.pi / 5 + 0.02  # both nodes just outside the cap, the great circle between them through it
    bent[0, 3:6] = [[np.sin(theta) * np.cos(a), np.sin(theta) * np.sin(a), np.cos(theta)] for a in (0.0, np.pi, 0.0)]
    with pytest.raises(ValueError, match="init: the path is infeasible"):
        rv.solve(prob, init=bent)
    sol = rv.solve(prob, init=path)
    assert sol.converged and rv.clearance(prob, sol.path).proven
    other = np.array(latitude_start(prob.replace(horizon=jnp.asarray(1.5))))  # new values, same structure
    before = _programs.compiles()
    cl.prefetch(prob, other)
    assert _programs.compiles() - before == 0  # cached: this structure's programs exist
    _programs.clear()
    cl.prefetch(prob, other)
    built = _programs.compiles()
    assert built - before >= 2  # the certificate's arrays and its pair program, in the background
    assert rv.clearance(prob, other).proven
    assert _programs.compiles() == built  # rv.clearance ran what the prefetch built
