"""Initial paths: the geodesic start, sideways detours, the feasible start, multistart
starts, a user's init checked, and the start of a traced (differentiated) solve.

Every solver starts from an iterate that is feasible along its segments
(``clearance.segments_clear``): the solvers accept no step that leaves the feasible set, so
a start that is not feasible could never become so.

* ``geodesic_start``: every agent on the geodesic from its start to its end (the end
  projected onto S where it is free);
* ``detours``: the geodesic start bent by sine bumps along a normal of the path (two normals
  where the normal space is wider than a line, ``normal_count``), at several amplitudes and
  side patterns (all left, all right, alternating), scored by J_h;
* ``agent_detours``: each agent's own best detour, scored by its own terms (linear in the
  number of agents: the many-agent start);
* ``feasible_start``: the first feasible of these (the lowest-energy one of its kind);
* ``multistart_inits``: one start per side pattern, for ``init="multistart"``;
* ``initial``: ``feasible_start`` or a user's init, checked and completed;
* ``traced_start`` / ``traced_initial``: the same choices in JAX, for the traced solve.
"""

from __future__ import annotations

import itertools

import jax
import jax.numpy as jnp
import numpy as np

from . import neighbors as nbm
from ._programs import program, stacked
from ._pytree import stack
from .clearance import (
    SEGMENT_SAMPLES,
    certified,
    dense_points,
    listed_segments_clear,
    obstacle_clearance,
    obstacles_clear,
)
from .energy import agent_kinetic, end_acceleration, end_velocity_of, energy_of_path, trapezoid_weights
from .manifolds import SE2, Euclidean, FlatProduct
from .potentials import obstacles_value
from .problem import check_path, flag_axis, node_times, per_problem, pick
from .solvers.tangent import Iterate, clear_where_feasible, trial_energy

#: detour amplitudes (× the bump scale: 1 on curved spaces, the start–end distance on flat ones)
AMPLITUDES = (0.05, 0.1, 0.2, 0.35, 0.5, 0.75, 1.0, 1.4)
#: starts of a multistart solve: the geodesic one (where feasible) and the best detour of
#: each side pattern; a fixed count, so one compiled program serves every problem of a structure
MULTISTARTS = 5


def project_end(prob, X):
    """The end nodes (n, *ps) for guesses X: the fixed end (cases 1, 2), else X projected onto S."""
    M = prob.manifold
    projected = lambda: jax.vmap(lambda s, x: s.project(M, x, iterations=30))(prob.end_set, X)  # noqa: E731
    return pick(prob.agents_in(1, 2), prob.end, projected)


def end_velocity_guess(prob, path):
    """End velocities for a path: the given ones (case 2), zeros (case 4), else the last
    segment's velocity projected onto T S (cases 1, 3)."""
    M = prob.manifold

    def last():
        v = -jax.vmap(M.log)(path[:, -1], path[:, -2]) / prob.h
        return jax.vmap(lambda s, x, w: s.tangent_proj(M, x, w))(prob.end_set, path[:, -1], v)

    return end_velocity_of(prob, last() if prob.agents_in(1, 3) is not False else None)


def _completed(prob, path) -> Iterate:
    """The iterate of ``path`` with its first node the start, its end node on the end data
    and its end velocities guessed."""
    path = path.at[:, 0].set(prob.start).at[:, -1].set(project_end(prob, path[:, -1]))
    return Iterate(path, end_velocity_guess(prob, path))


@program
def geodesic_start(prob) -> Iterate:
    """Geodesic interpolation consistent with the boundary data (end projected onto S)."""
    M, N, T = prob.manifold, prob.steps, prob.horizon
    x0 = prob.start
    xN = project_end(prob, jax.vmap(M.exp)(x0, T * prob.start_velocity))
    s = jnp.linspace(0.0, 1.0, N + 1, dtype=x0.dtype)
    direction = jax.vmap(M.log)(x0, xN)
    path = jax.vmap(lambda x, d: jax.vmap(lambda t: M.exp(x, t * d))(s))(x0, direction)
    path = path.at[:, 0].set(x0).at[:, -1].set(xN)
    return Iterate(path, end_velocity_guess(prob, path))


def normal_count(M) -> int:
    """How many normal directions the detours bend along: one where the normal space of a
    path is a line (S², the plane, SE(2)'s positions), two where it is wider (ℝ³, SO(3),
    higher spheres), so that a detour can leave the path's plane either way: on SO(3) a
    rotation about the boresight itself cannot take it around a keep-out cone. On a product
    every combination of its factors' normals (SE(3): 4)."""
    if isinstance(M, FlatProduct):
        return int(np.prod([normal_count(f) for f in M.product.factors]))
    return 1 if isinstance(M, SE2) or M.dim <= 2 else 2


def _node_normals(M, x, y, count):
    """``count`` orthonormal tangent directions at x orthogonal to the direction towards y:
    (count, *ps). On a packed product each factor's own (``count`` of them, or its one
    repeated), scaled to unit length together, so that a detour bends every factor at once
    (on SE(3): the position sideways round a ball and the attitude out of its plane)."""
    if isinstance(M, FlatProduct):
        P = M.product
        each = [_node_normals(f, xf, yf, normal_count(f)) for f, xf, yf in zip(P.factors, P.unpack(x), P.unpack(y))]
        combos = np.array(list(itertools.product(*(range(e.shape[0]) for e in each))))[:count]  # (count, factors)
        parts = tuple(e[combos[:, i]] / np.sqrt(w * len(P.factors)) for i, (e, w) in enumerate(zip(each, P.weights)))
        return P.pack(parts)
    if isinstance(M, Euclidean) and M.dim == 3:
        return _left_and_up(x, y)[:count]
    u = M.log(x, y)
    nu = M.norm(x, u)
    u = u / jnp.where(nu > 0, nu, 1.0)
    basis = M.tangent_basis(x)
    cand = jax.vmap(lambda b: b - M.inner(x, b, u) * u)(basis)
    if isinstance(M, SE2):
        cand = cand[:2]  # push positions, not the angle
    out = []
    for _ in range(count):  # the largest remaining candidate, then the rest made orthogonal to it
        norms = jax.vmap(lambda c: M.norm(x, c))(cand)
        best = jnp.argmax(norms)
        e = cand[best] / norms[best]
        out.append(e)
        cand = jax.vmap(lambda c, e=e: c - M.inner(x, c, e) * e)(cand)
    return jnp.stack(out)


def _left_and_up(x, y):
    """In ℝ³: the horizontal direction left of the motion x → y (e_z × u) and the one above
    it (u × (e_z × u)), with e_y in place of e_z for a vertical motion: the same sense for
    every agent, so that one side pattern bends a fleet into a roundabout."""
    d = y - x
    nd = jnp.sqrt(jnp.maximum(jnp.sum(d * d), 1e-300))
    u = jnp.where(nd > 1e-12, d / nd, jnp.array([1.0, 0.0, 0.0], d.dtype))
    up = jnp.where(jnp.abs(u[2]) > 0.9, jnp.array([0.0, 1.0, 0.0], d.dtype), jnp.array([0.0, 0.0, 1.0], d.dtype))
    left = jnp.cross(up, u)
    left = left / jnp.linalg.norm(left)
    return jnp.stack([left, jnp.cross(u, left)])


def _normals(prob, path):
    """``normal_count`` unit tangent directions at every node, orthogonal to the path's
    direction (``_node_normals``): (K, n, N + 1, *ps)."""
    M = prob.manifold
    count = normal_count(M)
    target = jnp.concatenate([path[:, 1:], path[:, -2:-1]], axis=1)
    at = lambda x, y: _node_normals(M, x, y, count)  # noqa: E731
    return jnp.moveaxis(jax.vmap(jax.vmap(at))(path, target), 2, 0)


def _bump_scale(prob, it):
    M, N = prob.manifold, prob.steps
    dtype = it.path.dtype
    bump = jnp.sin(jnp.pi * jnp.arange(N + 1) / N).astype(dtype)
    if isinstance(M, (SE2, Euclidean)):
        scale = jnp.maximum(jnp.max(jax.vmap(M.dist)(prob.start, it.path[:, -1])), 1e-3)
    else:
        scale = jnp.ones((), dtype)
    return bump, scale


def _detour_paths(prob, it: Iterate):
    """The sideways detours of the geodesic start ``it``: paths (C, n, N + 1, *ps) and end
    velocities (C, n, *ps); C runs over amplitudes (slowest), normals (``normal_count``) and
    side patterns (fastest)."""
    M, n = prob.manifold, prob.n_agents
    dtype = it.path.dtype
    normals = _normals(prob, it.path)  # (K, n, N + 1, *ps)
    bump, scale = _bump_scale(prob, it)
    alt = (-1.0) ** np.arange(n)
    patterns = jnp.asarray(np.stack([np.ones(n), -np.ones(n), alt, -alt]), dtype)  # (P, n)
    amps = jnp.asarray(AMPLITUDES, dtype)
    w = (amps[:, None, None, None] * patterns[None, :, :, None]) * scale * bump  # (A, P, n, N + 1)
    K = normals.shape[0]
    w = jnp.broadcast_to(w[:, None], (w.shape[0], K) + w.shape[1:]).reshape((-1,) + w.shape[2:])  # (A·K·P, n, N + 1)
    which = jnp.tile(jnp.repeat(jnp.arange(K), patterns.shape[0]), len(AMPLITUDES))  # each candidate's normal

    def candidate(wc, j):
        nrm = normals[j]
        tangent = nrm * wc.reshape(wc.shape + (1,) * (nrm.ndim - 2))
        path = jax.vmap(jax.vmap(M.exp))(it.path, tangent)
        path = path.at[:, 0].set(it.path[:, 0]).at[:, -1].set(it.path[:, -1])
        return path, end_velocity_guess(prob, path)

    return jax.vmap(candidate)(w, which)


def _scores(prob, paths, v_ends, best=False):
    """J_h of each candidate (C, n, N + 1, *ps), +∞ where it is not finite or a segment is not
    clear (``segments_clear``). One candidate at a time, in a loop: the program holds one copy
    of the segment test and of J_h, not one per use (their compile time is most of a start's).

    ``best``: only the first candidate where it is clear, else the lowest-energy clear one,
    keeps its J_h, the others +∞: the first is tested, then, where it is not clear, J_h at
    every candidate's nodes and the segments tested in ascending order of it (ties by index,
    as ``argmin``) until one is clear, so the same candidate is found. A segment test that
    cannot prove a candidate clear runs all its refinement rounds: on the paper's example at
    N = 128, 4 of its 32 detours (nodes clear, the agents passing too close between them) took
    3-11 ms each, 28 of the start's 32 ms; tested in order of J_h, none of them is reached."""
    count = paths.shape[0]
    if not best:

        def score(i, J):
            return J.at[i].set(_score(prob, paths[i], v_ends[i]))

        return jax.lax.fori_loop(0, count, score, jnp.full(count, jnp.inf, paths.dtype))

    # One loop of at most 2 · count − 1 steps (one copy of J_h and of the segment test in the
    # program): steps k < count take J_h at candidate k's nodes, step 0 tests the first
    # candidate's segments too; the steps after test the others in ascending order of J_h,
    # until one is clear or the next is not finite at its nodes.
    def ranked(nodes):  # the first, then the others in ascending order of J_h
        return jnp.argsort(jnp.where(jnp.arange(count) == 0, -jnp.inf, nodes), stable=True)

    def step(carry):
        k, _, J, nodes, order = carry
        first = k < count
        E = jax.lax.cond(first, lambda: energy_of_path(prob, paths[k % count], v_ends[k % count]), lambda: nodes[0])
        nodes = jnp.where(first & (jnp.arange(count) == k), jnp.where(jnp.isfinite(E), E, jnp.inf), nodes)
        order = jax.lax.cond(k == count - 1, ranked, lambda _: order, nodes)
        i = jnp.where(first, 0, order[jnp.clip(k - count + 1, 0, count - 1)])
        tested = jnp.where((k == 0) | ~first, nodes[i], jnp.inf)  # a step k in 1 … count − 1 tests nothing
        clear = clear_where_feasible(prob, paths[i], tested)
        return k + 1, clear, jnp.where(clear & (jnp.arange(count) == i), nodes[i], J), nodes, order

    def more(carry):
        k, found, _, nodes, order = carry
        ahead = jnp.isfinite(nodes[order[jnp.clip(k - count + 1, 0, count - 1)]])  # the next to test
        return ~found & ((k < count) | ((k < 2 * count - 1) & ahead))

    inf = jnp.full(count, jnp.inf, paths.dtype)
    init = (jnp.asarray(0), jnp.asarray(False), inf, inf, jnp.arange(count))
    return jax.lax.while_loop(more, step, init)[2]


@program
def detours(prob, it: Iterate):
    """All sideways detours of the geodesic start ``it`` and their J_h (+∞ where a segment is
    not clear): paths (C, n, N + 1, *ps), end velocities (C, n, *ps), energies (C,); C runs
    over amplitudes (slow) and side patterns (fast)."""
    paths, v_ends = _detour_paths(prob, it)
    return paths, v_ends, _scores(prob, paths, v_ends)


@program
def agent_detours(prob, it: Iterate):
    """Every agent's own best sideways detour: (n, N + 1, *ps).

    For each agent separately, the geodesic start and its sine-bump detours to both sides
    at every amplitude are scored by the agent's own terms of J_h (accelerations, velocity
    term, obstacles; +∞ where a segment crosses an obstacle) and the lowest is kept. Pairs
    are not looked at: the combination is checked as a whole afterwards. Linear in the
    number of agents, so it serves fleets where one side pattern for all cannot.
    """
    M = prob.manifold
    normals = _normals(prob, it.path)
    bump, scale = _bump_scale(prob, it)
    amps = jnp.asarray((0.0,) + AMPLITUDES, it.path.dtype)
    w = jnp.concatenate([amps, -amps[1:]]) * scale  # (C,)

    times = node_times(prob, it.path.dtype)

    def score(x0, v0, path, v_end, acc):
        kin = agent_kinetic(prob, x0, v0, path, v_end, acc)
        wk = trapezoid_weights(prob, path.dtype)
        value = lambda x, t: obstacles_value(M, prob.obstacles, x, t)  # noqa: E731
        pot = jnp.sum(wk * jax.vmap(value)(path, times)) if prob.obstacles else 0.0
        clear = jnp.all(obstacle_clearance(prob, dense_points(M, path[None], SEGMENT_SAMPLES)) > 0)
        return jnp.where(clear, kin + pot, jnp.inf)

    K = normals.shape[0]

    def agent(x0, v0, path, nrms, v_end, acc):  # nrms (K, N + 1, *ps)
        def cand(wc, j):
            nrm = nrms[j]
            tangent = nrm * (wc * bump).reshape((-1,) + (1,) * (nrm.ndim - 1))
            p = jax.vmap(M.exp)(path, tangent)
            p = p.at[0].set(path[0]).at[-1].set(path[-1])
            return p, score(x0, v0, p, v_end, acc)

        ps, J = jax.vmap(cand)(jnp.repeat(w, K), jnp.tile(jnp.arange(K), w.shape[0]))
        return ps[jnp.argmin(jnp.where(jnp.isfinite(J), J, jnp.inf))]

    acc = end_acceleration(prob)
    return jax.vmap(agent, in_axes=(0, 0, 0, 1, 0, flag_axis(acc)))(
        prob.start, prob.start_velocity, it.path, normals, it.v_end, acc
    )


def _score(prob, path, v_end):
    """Traceable: J_h of a candidate path, +∞ unless it is finite at the nodes and the path
    is clear along every segment (all pairs)."""
    return trial_energy(prob, Iterate(path, v_end))


def _clear(prob, path, v_end):
    """Traceable: finite J_h at the nodes and clear along every segment (all pairs)."""
    return jnp.isfinite(_score(prob, path, v_end))


@program(static_argnames=("always",))
def _candidates(prob, always=False):
    """Every start ``feasible_start`` chooses from, in one program: the geodesic start,
    whether it is feasible, and the detours with their J_h (+∞ where not feasible), the
    detours scored only where the geodesic start is not feasible; unless ``always`` (every
    feasible detour's J_h, for a multistart) only the lowest-energy feasible one keeps its J_h
    (``_scores``' ``best``)."""
    it = geodesic_start(prob)
    paths, v_ends = _detour_paths(prob, it)
    candidates = (jnp.concatenate([it.path[None], paths]), jnp.concatenate([it.v_end[None], v_ends]))
    J = _scores(prob, *candidates, best=not always)
    return it, jnp.isfinite(J[0]), (paths, v_ends, J[1:])


@program
def _feasible_listed(prob, path, v_end, nb):
    J = energy_of_path(prob, path, v_end, nb)
    return jnp.isfinite(J) & obstacles_clear(prob, path) & listed_segments_clear(prob, path, nb)


def is_feasible(prob, path, v_end) -> bool:
    """Finite J_h at the nodes and clear along dense points of every segment.

    Many agents: the certificate itself (``rv.clearance``, through neighbour lists, so memory
    stays linear in the number of agents), whose programs the solution's certificate reuses.
    Clear at the nodes means finite obstacle and collision barriers; only a user potential
    needs J_h evaluated.
    """
    if nbm.pairs_listed(prob):
        if not certified(prob, path):
            return False
        if prob.potential is None:
            return True
        return bool(_feasible_listed(prob, path, v_end, nbm.solver_lists(prob, path)))
    return bool(_feasible(prob, path, v_end))


_feasible = program(_clear)


def feasible_start(prob) -> Iterate:
    """The geodesic start if feasible; otherwise the lowest-energy feasible sideways detour.

    Detours bend every agent's geodesic by a sine bump along a normal of the path, with
    several amplitudes and several side patterns (all left, all right, alternating); among
    the feasible ones the one with the lowest J_h is returned, which keeps the start away
    from the barriers (a start that only just clears them makes the first Newton steps tiny).
    All candidates are built and scored in one compiled program, the segments tested in
    ascending order of the nodes' J_h until one is clear (``_scores``' ``best``). Many agents
    (and a last resort for few): every agent its own best detour (``agent_detours``).
    """
    tried = 0
    if nbm.pairs_listed(prob):
        it = geodesic_start(prob)
        if is_feasible(prob, it.path, it.v_end):
            return it
    else:
        it, ok, (paths, v_ends, energies) = _candidates(prob)
        if bool(ok):
            return it
        energies = np.asarray(energies)
        ok = np.isfinite(energies)
        tried = len(energies)
        if ok.any():
            best = int(np.argmin(np.where(ok, energies, np.inf)))
            return Iterate(jax.device_put(np.asarray(paths)[best]), jax.device_put(np.asarray(v_ends)[best]))
    path = agent_detours(prob, it)
    own = Iterate(path, end_velocity_guess(prob, path))
    if is_feasible(prob, own.path, own.v_end):
        return own
    raise ValueError(
        "init: the geodesic start crosses an obstacle or a collision and none of the "
        f"{tried + 1} sideways detours is clear along its segments; pass a feasible init= path"
    )


def _checked_one(prob, path, feasibility):
    M = prob.manifold
    finite = jnp.all(jnp.isfinite(path))
    on = jnp.all(jax.vmap(jax.vmap(lambda x: M.belongs(x, atol=1e-6)))(path))
    start_gap = jnp.max(jax.vmap(M.dist)(path[:, 0], prob.start))
    it = _completed(prob, path)
    return finite, on, start_gap, it, _clear(prob, it.path, it.v_end) if feasibility else jnp.asarray(True)


@program(static_argnames=("feasibility", "batched"), once=True)
def _checked(prob_b, path_b, feasibility=True, batched=True):
    """Users' initial paths of a stack of problems in one program: whether each is finite,
    on M and starts at the start, its completed iterate (``_completed``) and
    (``feasibility``: few agents) whether that iterate is feasible. ``batched`` False: one
    problem, not stacked (``problem.per_problem``)."""
    return per_problem(lambda prob, path: _checked_one(prob, path, feasibility), prob_b, path_b, batched)


def initial(prob, init, segments: bool = True) -> Iterate:
    """The solver's first iterate: ``feasible_start`` (init None) or the user's ``init``
    (a path shaped like ``sol.path``), checked (finite, on M, starting at the start, feasible
    along its segments; a ``ValueError`` naming what is wrong) and completed: its end node
    set on the end data (projected onto S where free) and its end velocities guessed.
    ``segments`` False: a user's init of many agents (``deferred_check``) is checked but
    along its segments, which the caller checks later (``check_segments``)."""
    if init is None:
        return feasible_start(prob)
    path, v_end = _checked_inits([prob], np.asarray(check_path(prob, init, "init"))[None], segments=segments)
    return Iterate(jax.device_put(path[0]), jax.device_put(v_end[0]))


def deferred_check(prob, init) -> bool:
    """Whether ``initial(prob, init, segments=False)`` leaves a check to ``check_segments``:
    a user's init where the segments' check is the certificate (many agents)."""
    return init is not None and nbm.pairs_listed(prob)


def check_segments(prob, it: Iterate):
    """The segment check ``initial(..., segments=False)`` left out: a ``ValueError`` where
    the iterate is not feasible along its segments."""
    if not is_feasible(prob, it.path, it.v_end):
        raise ValueError(f"init: the path is infeasible ({_INFEASIBLE})")


def initials(probs, inits, prob_b=None) -> Iterate:
    """``initial`` of each problem of a list (one structure, as ``rv.solve_batch`` takes
    them), stacked: feasible starts one by one (``inits`` None), or the users' paths
    ``inits`` (batch, *sol.path.shape), checked as ``initial`` checks one, all in one
    program (``prob_b``: the problems already stacked, or None). The ``ValueError`` of a batch
    names the problem ("probs[i]: ...")."""
    probs = list(probs)
    if inits is None:
        its = []
        for i, p in enumerate(probs):
            try:
                its.append(feasible_start(p))
            except ValueError as e:  # say which problem has no feasible start
                raise _named(probs, i, str(e)) from None
        return stack(its)
    path, v_end = _checked_inits(probs, inits, prob_b)
    return Iterate(jax.device_put(path), jax.device_put(v_end))


def _named(probs, i, message):
    return ValueError(message if len(probs) == 1 else f"probs[{i}]: {message}")


#: what an infeasible init is told
_INFEASIBLE = "a node, or a segment between nodes, is inside an obstacle or in collision"


def _checked_inits(probs, inits, prob_b=None, segments=True):
    """The completed iterates (numpy, stacked) of users' initial paths, checked (``initials``;
    ``segments`` False: many agents' segment checks left to ``check_segments``)."""
    path_b = np.asarray(inits, dtype=probs[0].start.dtype)
    listed = nbm.pairs_listed(probs[0])
    batched = len(probs) > 1
    if batched and prob_b is None:
        prob_b = stacked(tuple(probs))
    checks = _checked(prob_b if batched else probs[0], path_b, not listed, batched)
    finite, on, start_gap, it, feasible = jax.tree.map(np.asarray, checks)
    for i, p in enumerate(probs):
        if not finite[i]:
            raise _named(probs, i, "init: contains NaN or inf")
        if not on[i]:
            raise _named(probs, i, f"init: some nodes are not points of {p.manifold!r}")
        if start_gap[i] > 1e-8:
            raise _named(probs, i, "init: the first node of every agent must be its start")
        if listed and not segments:
            continue
        if not (is_feasible(p, it.path[i], it.v_end[i]) if listed else feasible[i]):
            raise _named(probs, i, f"init: the path is infeasible ({_INFEASIBLE})")
    return it.path, it.v_end


def multistart_inits(prob) -> np.ndarray:
    """Feasible starts that pass obstacles and each other on different sides: (5, *sol.path.shape).

    The geodesic start where it is feasible, and for each side pattern of the detours (all
    agents left, all right, alternating, the opposite alternation) its lowest-energy
    feasible detour. Missing ones are filled with repeats (solved, then merged).
    """
    it, ok, (paths, _, energies) = _candidates(prob, always=True)
    E = np.asarray(energies).reshape(len(AMPLITUDES), -1)  # (amplitude, pattern)
    starts = []
    if bool(ok):
        starts.append(np.asarray(it.path))
    for p in range(E.shape[1]):
        col = np.where(np.isfinite(E[:, p]), E[:, p], np.inf)
        if np.isfinite(col).any():
            starts.append(np.asarray(paths[int(np.argmin(col)) * E.shape[1] + p]))
    if not starts:
        raise ValueError(
            "init: no feasible start for a multistart: the geodesic start and every sideways detour cross an "
            "obstacle or a collision; pass a feasible init= path"
        )
    starts = starts[:MULTISTARTS]
    starts += [starts[0]] * (MULTISTARTS - len(starts))
    return np.stack(starts)


def traced_start(prob) -> Iterate:
    """``feasible_start`` in JAX: the geodesic start if clear, else the lowest-energy detour."""
    it, ok, (paths, v_ends, E) = _candidates(prob)
    best = jnp.argmin(E)
    return Iterate(jnp.where(ok, it.path, paths[best]), jnp.where(ok, it.v_end, v_ends[best]))


def traced_initial(prob, init) -> Iterate:
    """``initial`` in JAX (no checks), with no derivative: the solution does not depend on
    its start."""
    it = (
        traced_start(prob)
        if init is None
        else _completed(prob, check_path(prob, init, "init").astype(prob.start.dtype))
    )
    return jax.lax.stop_gradient(it)


__all__ = [
    "AMPLITUDES",
    "MULTISTARTS",
    "agent_detours",
    "check_segments",
    "deferred_check",
    "detours",
    "end_velocity_guess",
    "feasible_start",
    "geodesic_start",
    "initial",
    "is_feasible",
    "multistart_inits",
    "project_end",
    "traced_initial",
    "traced_start",
]
