"""Clearance along the segments of a path: the one test the solvers, the starts and the
certificate share (DESIGN.md §3, "tunnelling").

Nodes outside every obstacle do not make a path safe: the geodesic segment between two
nodes can cross an obstacle or another agent. Every segment is therefore checked at
``SEGMENT_SAMPLES`` points (both ends included), unless a Lipschitz bound from its two ends
proves it clear:

* an obstacle gap g that is 1-Lipschitz in the distance a constant-speed segment of length δ
  covers is ≥ (g(x_k) + g(x_{k+1}) − δ) / 2 along the whole segment
  (``potentials.group_segment_bounds``);
* a pair distance along segments of lengths δ_i, δ_j is ≥ (d_0 + d_1 − δ_i − δ_j) / 2
  (``pair_segment_bound``; triangle inequality from both ends);
* a standing cap's gap θ − r has its exact minimum along a great-circle segment in closed
  form (``Cap.segment_minimum``), a standing disk's or ball's ‖q − c‖ − (d + r) along a
  straight one (``Disk.segment_minimum``), which is the bound then: where every obstacle is
  such a one (``obstacles_exact``) the obstacles are never sampled, a segment whose minimum
  is not above the rounding margin is not clear (the certificate refines it to say whether it
  crosses). The solvers' yes/no test asks only whether the minimum is above the margin
  (``segment_clear``: a cap decides it by comparisons, without the minimum's arc tangents).

The bounds are sufficient, not necessary: a segment they do not settle is sampled, so a
path the bounds settle passes the sampled test too. Callers:

* the solvers accept no trial step whose segments are not clear (``segments_clear``, all
  pairs; ``listed_segments_clear`` for the pairs of neighbour lists, many agents);
* the starts keep only candidate paths that are clear;
* ``rv.clearance`` (``clearance``) reports the minima at the same dense points: the
  certificate a converged solution must pass.

Moving obstacles are taken where they stand at each point's time: a path is read as
moving along its segments at constant speed, node k at t_k = k h, so the point at fraction s
of segment k is at time t_k + s h (``dense_times``); their bounds add the centre's motion.

Shapes: ``path`` (n, N + 1, *ps); dense points (n, N, samples, *ps).
"""

from __future__ import annotations

import dataclasses
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from . import neighbors as nbm
from ._programs import program, stacked
from .manifolds import Sphere
from .manifolds._numerics import safe_norm, sum_last
from .manifolds.sphere import antipodal, projected
from .potentials import (
    any_moving,
    group_segment_bounds,
    group_segments_clear,
    obstacle_groups,
    obstacles_clearance,
    position,
)
from .problem import check_path, node_times, per_problem, problem_of

#: dense points per segment in the solvers' step acceptance, the starts and ``rv.clearance``
#: (one number, so that a path the solver accepts is one the certificate passes)
SEGMENT_SAMPLES = 16


def segment_points(M, x, y, samples: int, v=None):
    """``samples`` points along the geodesic segment from x to y, both ends included (``v``:
    log_x y where the caller has it)."""
    s = jnp.linspace(0.0, 1.0, samples, dtype=x.dtype)
    v = M.log(x, y) if v is None else v
    return jax.vmap(lambda t: M.exp(x, t * v))(s)


def dense_points(M, path, samples: int):
    """Points along every geodesic segment of every agent: (n, N, samples, *ps)."""
    return jax.vmap(jax.vmap(lambda x, y: segment_points(M, x, y, samples)))(path[:, :-1], path[:, 1:])


def dense_times(times, samples: int):
    """The times of ``dense_points`` (N, samples) from the nodes' times (N + 1,) (None: none)."""
    if times is None:
        return None
    s = jnp.linspace(0.0, 1.0, samples, dtype=times.dtype)
    return times[:-1, None] + s * (times[1:] - times[:-1])[:, None]


def bound_margin(path):
    """How far above zero a Lipschitz lower bound must be to settle a segment: well above
    the rounding of the distances it is made of (in the path's precision). Numpy for a numpy
    path (no eager jax op), traceable otherwise."""
    xp = np if isinstance(path, np.ndarray) else jnp
    return 64.0 * xp.finfo(path.dtype).eps * (1.0 + xp.max(xp.abs(path)))


def pair_segment_bound(d0, d1, length_i, length_j):
    """Lower bound of a pair's distance along a segment from the distances d0, d1 at its ends
    and the agents' segment lengths: (d0 + d1 − δ_i − δ_j) / 2 (triangle inequality from both
    ends, constant-speed segments)."""
    return 0.5 * (d0 + d1 - length_i - length_j)


def _pieces_proven(gaps, lengths, margin):
    """Whether samples ``gaps`` (..., S) of a gap that is Lipschitz with constant ``lengths``
    (...) per unit fraction, at S equally spaced fractions of each segment, prove it
    positive on the whole segment: every sample > 0 and every piece between two samples
    settled by ``pair_segment_bound`` (False on NaN)."""
    piece = lengths[..., None] / (gaps.shape[-1] - 1)
    return jnp.all(gaps > 0) & jnp.all(pair_segment_bound(gaps[..., :-1], gaps[..., 1:], piece, 0.0) > margin)


# -- obstacles ----------------------------------------------------------------------------


def obstacle_clearance(prob, points, times=None):
    """Smallest obstacle clearance at every dense point (n, N, samples) (+∞ without
    obstacles); moving obstacles where they stand at the points' ``times`` (N, samples)
    (default: the problem's, ``dense_times``)."""
    M = prob.manifold
    if not prob.obstacles:
        return jnp.full(points.shape[:3], jnp.inf, points.dtype)
    flat = points.reshape((-1,) + tuple(M.point_shape))
    if not any_moving(prob.obstacles):
        return jax.vmap(lambda x: obstacles_clearance(M, prob.obstacles, x))(flat).reshape(points.shape[:3])
    if times is None:
        times = dense_times(node_times(prob, points.dtype), points.shape[2])
    t = jnp.broadcast_to(times, points.shape[:3]).reshape(-1)
    return jax.vmap(lambda x, s: obstacles_clearance(M, prob.obstacles, x, s))(flat, t).reshape(points.shape[:3])


def obstacles_settled(prob, path, times=None):
    """Traceable: every segment proven clear of every obstacle by the Lipschitz bound (for
    standing caps, disks and balls their exact minimum, decided by ``segment_clear``), or
    None where an obstacle has none (a general ``Obstacle``). ``times``: the nodes' (N + 1,),
    default the problem's."""
    if not all(ob.has_bound() for ob in prob.obstacles):
        return None
    M, margin = prob.manifold, bound_margin(path)
    times = node_times(prob, path.dtype) if times is None else times
    settled = jnp.asarray(True)
    for group in obstacle_groups(prob.obstacles):
        if group.has_segment_minimum():  # standing caps, disks, balls: decided, no minimum's value
            settled = settled & jnp.all(group_segments_clear(M, group, path, margin))
        else:
            settled = settled & jnp.all(group_segment_bounds(M, group, path, times) > margin)
    return settled


def _obstacles_sampled(prob, path, samples, times=None):
    """Every obstacle clear at the samples, and proven clear between them where it has a
    1-Lipschitz gap (the smallest gap of a group of one kind is 1-Lipschitz too; a moving
    group's constant adds its fastest centre's motion). ``times``: the nodes' (N + 1,)."""
    M = prob.manifold
    times = node_times(prob, path.dtype) if times is None else times
    pts = dense_points(M, path, samples)
    at_s = dense_times(times, samples)
    ok = jnp.all(obstacle_clearance(prob, pts, at_s) > 0)  # False on NaN
    margin = bound_margin(path)
    for group in obstacle_groups(prob.obstacles):
        if not group.has_bound():
            continue
        length = jax.vmap(jax.vmap(lambda x, y: type(group).segment_length(M, x, y)))(path[:, :-1], path[:, 1:])
        if group.moving:
            gap_at = lambda ob, x, t: ob.at(M, t).lipschitz_gap(M, x)  # noqa: E731
            per = jax.vmap(jax.vmap(jax.vmap(gap_at, (None, 0, 0)), (None, 0, 0)), (None, 0, None))
            gap = jax.vmap(lambda ob: per(ob, pts, at_s))(group)
            length = length + jnp.max(jax.vmap(lambda ob: ob.motion(jnp.diff(times)))(group), axis=0)
        else:
            gap = jax.vmap(lambda ob: jax.vmap(jax.vmap(jax.vmap(lambda x: ob.lipschitz_gap(M, x))))(pts))(group)
        ok = ok & _pieces_proven(jnp.min(gap, axis=0), length, margin)
    return ok


def obstacles_exact(prob) -> bool:
    """Whether every obstacle has its exact minimum along a segment (standing caps, disks and
    balls: ``has_segment_minimum``): then the bound decides, with nothing to sample."""
    return all(g.has_segment_minimum() for g in obstacle_groups(prob.obstacles))


def obstacles_clear(prob, path, samples: int = SEGMENT_SAMPLES):
    """Traceable: every segment proven clear of every obstacle, as ``segments_clear`` proves
    (a NaN is never clear)."""
    finite = jnp.all(jnp.isfinite(path))
    if not prob.obstacles:
        return finite
    if obstacles_exact(prob):
        return finite & obstacles_settled(*jax.lax.stop_gradient((prob, path)))  # a yes/no answer
    return _unless_settled(_obstacles_sampled, obstacles_settled(prob, path), samples, prob, path)


# -- all pairs (few agents) ---------------------------------------------------------------


def pair_gap(M, col, x, y):
    """A gap of two agents' positions that is positive exactly where they are apart
    (d_ij > 2d): on spheres the chord ‖x − y‖ minus 2 sin d (the chord of the geodesic
    distance 2d), elsewhere d_ij − 2d."""
    if isinstance(M, Sphere):
        return safe_norm(sum_last((x - y) ** 2)) - 2.0 * jnp.sin(col.radius)
    return jnp.sqrt(jnp.maximum(nbm.pair_sqdist(M, col, x, y), 0.0)) - 2.0 * col.radius


def segment_motion(M, col, x, y):
    """What ``motion_rate`` needs of one agent's segment x → y: on spheres the logs at both
    ends (log_x y, log_y x), on flat spaces the position's displacement, elsewhere the
    segment's length. Computed once per agent and segment, then shared by all its pairs."""
    if isinstance(M, Sphere):
        v = M.log(x, y)
        return v, _end_log(x, v)
    if M.position_size is not None:
        return position(M, y) - position(M, x)
    return jnp.sqrt(jnp.maximum(nbm.pair_sqdist(M, col, x, y), 0.0))


def _velocity(x, v, t):
    """γ'(t) of the unit sphere's geodesic γ(t) = exp_x(t v): −θ sin(tθ) x + cos(tθ) v, θ = |v|."""
    theta = jnp.sqrt(jnp.maximum(sum_last(v * v)[..., None], 0.0))
    return -theta * jnp.sin(t * theta) * x + jnp.cos(t * theta) * v


def _end_log(x, v):
    """log_y x at the end y = exp_x v of a geodesic segment of the unit sphere, in closed form:
    −γ'(1) = θ sin θ x − cos θ v, the reversed velocity of the segment the points follow (at the
    antipode too, where log_y x is a convention). One log per segment instead of two: the
    segment tests' largest kernels on spheres."""
    return -_velocity(x, v, 1.0)


def motion_rate(M, mi, mj):
    """A Lipschitz constant, per unit fraction of two segments traversed together at constant
    speed, of ``pair_gap`` along them, from their ``segment_motion``s: their relative motion.

    Flat positions (ℝⁿ, SE(2)): the difference of the positions moves on a straight line,
    so the constant is ‖Δq_i − Δq_j‖. Spheres: the chord's derivative is r' = θ_i u_i − θ_j u_j
    (θ: segment lengths, u: unit velocities) and ‖r''‖ ≤ θ_i² + θ_j², so ‖r'‖ is at most
    (‖r'(0)‖ + ‖r'(1)‖ + θ_i² + θ_j²) / 2 along the segments. Elsewhere δ_i + δ_j (triangle
    inequality). Agents flying side by side thus get a bound of their relative speed, not
    of their speeds. Motions with leading axes (stacks of segments) broadcast.
    """
    if isinstance(M, Sphere):
        (vi, wi), (vj, wj) = mi, mj
        start, end = safe_norm(sum_last((vi - vj) ** 2)), safe_norm(sum_last((wi - wj) ** 2))
        return 0.5 * (start + end + sum_last(vi * vi) + sum_last(vj * vj))
    if M.position_size is not None:
        return safe_norm(sum_last((mi - mj) ** 2))
    return mi + mj


def pair_rate(M, col, xi, yi, xj, yj):
    """``motion_rate`` of the segments x_i → y_i and x_j → y_j."""
    return motion_rate(M, segment_motion(M, col, xi, yi), segment_motion(M, col, xj, yj))


def _motions(M, col, path, ratios=None):
    """``segment_motion`` of every agent's every segment (a pytree of (n, N, …) arrays).

    ``ratios`` (spheres): θ / sin θ of every segment, (n, N), where the caller has them (a
    Newton trial's J_h computed them for its windows, ``tangent.window_values``): the logs at
    both ends are then r P_x y and r P_y x, without the arc tangent of ``Sphere.log`` and the
    sine and cosine of ``_end_log`` (equal to rounding; where a segment is antipodal, the
    logs' convention, ``segment_motion``'s way for the whole path)."""

    def logs():
        return jax.vmap(jax.vmap(lambda x, y: segment_motion(M, col, x, y)))(path[:, :-1], path[:, 1:])

    if ratios is None or not isinstance(M, Sphere):
        return logs()
    x, y = path[:, :-1], path[:, 1:]
    each = jax.vmap(jax.vmap(projected))  # (single points)
    (v, s2), (w, _) = each(x, y), each(y, x)
    far = jnp.any(antipodal(s2, sum_last(x * y)))
    r = ratios[..., None].astype(v.dtype)
    return jax.lax.cond(far, logs, lambda: (r * v, r * w))


def over_points(M, f, *xs):
    """``f`` of single points over the leading axes of ``xs`` (each (*batch, *point_shape),
    batch shapes broadcast)."""
    ps = tuple(M.point_shape)
    batch = jnp.broadcast_shapes(*(x.shape[: x.ndim - len(ps)] for x in xs))
    xs = [jnp.broadcast_to(x, batch + ps) for x in xs]
    for _ in batch:
        f = jax.vmap(f)
    return f(*xs)


def _take(tree, *index):
    return jax.tree.map(lambda a: a[index], tree)


def all_pair_bounds(prob, path, ratios=None):
    """Lower bounds of ``pair_gap`` along every segment of every pair i < j: (pairs, N), the
    pairs in ``np.triu_indices`` order (``pair_segment_bound`` with ``motion_rate``;
    ``ratios``: ``_motions``')."""
    M, col = prob.manifold, prob.collision
    i, j = np.triu_indices(prob.n_agents, 1)
    motions = _motions(M, col, path, ratios)
    gap = lambda a, b: pair_gap(M, col, a, b)  # noqa: E731
    d0, d1 = over_points(M, gap, path[i, :-1], path[j, :-1]), over_points(M, gap, path[i, 1:], path[j, 1:])
    return pair_segment_bound(d0, d1, motion_rate(M, _take(motions, i), _take(motions, j)), 0.0)


def segments_settled(prob, path, obstacles: bool = True, ratios=None):
    """Traceable: every segment proven clear of obstacles and of every other agent by the
    Lipschitz bounds from its two ends (no sampling), or None where an obstacle has no
    such bound (``obstacles`` False: of the other agents only; ``ratios``: ``_motions``')."""
    settled = jnp.asarray(True)
    if prob.obstacles and obstacles:
        obstacles = obstacles_settled(prob, path)
        if obstacles is None:
            return None
        settled = settled & obstacles
    if prob.collision is not None and prob.n_agents > 1:
        settled = settled & jnp.all(all_pair_bounds(prob, path, ratios) > bound_margin(path))
    return settled


def _all_sampled(prob, path, samples, times=None, obstacles=True):
    """Obstacles as ``_obstacles_sampled`` (``obstacles`` False: none); every pair clear at
    the samples and proven clear between them (``pair_gap`` with ``pair_rate``)."""
    with_obstacles = prob.obstacles and obstacles
    ok = _obstacles_sampled(prob, path, samples, times) if with_obstacles else jnp.all(jnp.isfinite(path))
    if prob.collision is not None and prob.n_agents > 1:
        M, col = prob.manifold, prob.collision
        i, j = np.triu_indices(prob.n_agents, 1)
        pts = dense_points(M, path, samples)
        gap = over_points(M, lambda a, b: pair_gap(M, col, a, b), pts[i], pts[j])  # (pairs, N, S)
        motions = _motions(M, col, path)
        ok = ok & _pieces_proven(gap, motion_rate(M, _take(motions, i), _take(motions, j)), bound_margin(path))
    return ok


def segments_clear(prob, path, samples: int = SEGMENT_SAMPLES, ratios=None):
    """Traceable: True only where ``path`` is proven clear of every obstacle and every other
    agent along every geodesic segment (a NaN is never clear): by the Lipschitz bounds from
    the segments' ends (``segments_settled``), else at ``samples`` points of each segment
    with the pieces between them settled by the same bounds, else the same on a grid
    ``PIECES`` times finer. A path this test cannot prove clear (a gap below about 1/500 of
    the relative motion along a segment) counts as not clear: the solvers reject such a trial,
    they never accept one unproven (an ``Obstacle`` without ``lipschitz`` can only be
    sampled). Every pair is tested (O(n²) memory; many agents use ``listed_segments_clear``).
    ``ratios``: θ / sin θ of every segment on a sphere, (n, N), for the whole-segment bounds
    (``_motions``; a Newton trial's, from its J_h), or None."""
    if not prob.obstacles and prob.collision is None:
        return jnp.all(jnp.isfinite(path))
    if not (prob.obstacles and obstacles_exact(prob)):
        return _unless_settled(_all_sampled, segments_settled(prob, path, ratios=ratios), samples, prob, path)
    # the obstacles' exact minima decide them; only the pairs are sampled where unsettled
    clear = obstacles_clear(prob, path, samples)
    if prob.collision is None or prob.n_agents < 2:
        return clear
    pairs = lambda prob, path, samples, times: _all_sampled(prob, path, samples, times, obstacles=False)  # noqa: E731
    settled = segments_settled(prob, path, obstacles=False, ratios=ratios)
    return clear & _unless_settled(pairs, settled, samples, prob, path)


# -- listed pairs (many agents) -----------------------------------------------------------


def listed_pair_gaps(M, col, path, nb: nbm.Neighbors, samples: int):
    """Minimum over dense points of d_ij − 2d for every listed pair of every segment:
    (N, n, capacity) (+∞ in unused slots). Segment k uses the list of node k."""
    radius = col.radius if col is not None else 0.0

    def segment(k):
        P = jax.vmap(lambda a, b: segment_points(M, a, b, samples))(path[:, k], path[:, k + 1])  # (n, S, *ps)
        Q = P[nb.nbr[k]]  # (n, capacity, S, *ps)
        sq = jax.vmap(lambda p, qs: jax.vmap(lambda q: jax.vmap(lambda a, b: nbm.pair_sqdist(M, col, a, b))(p, q))(qs))
        gap = jnp.min(jnp.sqrt(jnp.maximum(sq(P, Q), 0.0)), axis=-1) - 2.0 * radius
        return jnp.where(nb.valid[k], gap, jnp.inf)

    return jax.lax.map(segment, jnp.arange(path.shape[1] - 1))


#: listed pair slots whose segment bounds ``listed_pair_bounds`` forms at once: that many slots'
#: segments together (a segment at a time paid a loop step per segment: 128 dense rings'
#: trials ran 10,862 of its kernels per warm solve)
LISTED_SLOTS_AT_ONCE = 1 << 17


def listed_pair_bounds(prob, path, nb: nbm.Neighbors):
    """Lower bounds of ``pair_gap`` along every segment of every listed pair: (N, n, capacity)
    (+∞ in unused slots; segment k uses the list of node k)."""
    M, col = prob.manifold, prob.collision
    motions = _motions(M, col, path)
    gap = lambda a, b: pair_gap(M, col, a, b)  # noqa: E731

    def bound(k):
        j = nb.nbr[k]
        d0 = over_points(M, gap, path[:, k, None], path[j, k])
        d1 = over_points(M, gap, path[:, k + 1, None], path[j, k + 1])
        rate = motion_rate(M, _take(motions, slice(None), k, None), _take(motions, j, k))  # (n, capacity)
        lb = pair_segment_bound(d0, d1, rate, 0.0)
        return jnp.where(nb.valid[k], lb, jnp.inf)

    N, (n, capacity) = path.shape[1] - 1, nb.nbr.shape[1:]
    batch = nbm.per_loop_step(N, n * capacity, LISTED_SLOTS_AT_ONCE)
    return jax.lax.map(bound, jnp.arange(N), batch_size=batch)


def _pair_segment_proven(M, col, x0, x1, y0, y1, mx, my, samples, margin):
    """One pair's segments x0 → x1, y0 → y1, with their ``segment_motion``s mx, my, proven clear
    at ``samples`` points and between them (on spheres the points reuse the motions' logs)."""
    vx, vy = (mx[0], my[0]) if isinstance(M, Sphere) else (None, None)
    P, Q = segment_points(M, x0, x1, samples, vx), segment_points(M, y0, y1, samples, vy)
    gap = jax.vmap(lambda a, b: pair_gap(M, col, a, b))(P, Q)
    return _pieces_proven(gap, motion_rate(M, mx, my), margin)


def _sub_arc(M, x, y, v, r):
    """Round r's part of the segment x → y (v = log_x y): the segment itself (r = 0), else its
    piece r − 1 of ``PIECES`` (the geodesic sub-arc between fractions (r − 1)/PIECES and r/PIECES)."""
    lo = (jnp.maximum(r, 1) - 1).astype(x.dtype) / PIECES
    a, b = M.exp(x, lo * v), M.exp(x, (lo + 1.0 / PIECES) * v)
    return jnp.where(r == 0, x, a), jnp.where(r == 0, y, b)


def _piece(M, col, x, y, v, r):
    """``_sub_arc``'s piece a → b with its ``segment_motion``: on spheres (log_a b, log_b a) in
    closed form from the segment's velocity, w γ'(lo) and −w γ'(lo + w), w the piece's fraction
    of the segment (no log per piece and round); elsewhere from the piece's ends."""
    a, b = _sub_arc(M, x, y, v, r)
    if not isinstance(M, Sphere):
        return a, b, segment_motion(M, col, a, b)
    lo = (jnp.maximum(r, 1) - 1).astype(x.dtype) / PIECES
    w = jnp.where(r == 0, 1.0, 1.0 / PIECES).astype(x.dtype)
    return a, b, (w * _velocity(x, v, lo), -w * _velocity(x, v, lo + w))


def listed_segments_clear(prob, path, nb: nbm.Neighbors, samples: int = SEGMENT_SAMPLES):
    """Traceable: every listed pair proven clear along every segment, as ``segments_clear``
    proves (the bound, else ``samples`` points and the pieces between them, else the finer
    grid). Pairs not listed are clear when the lists' reach covers 2d plus both agents'
    segment lengths (``neighbors.solver_reach``). Obstacles are ``obstacles_clear``'s.

    Only the pair segments the bound does not settle are sampled: they are taken in batches
    of ``_budget`` entries (a loop that stops at the first batch not proven). A batch runs in
    rounds of one sampled test (one copy of it in the program): round 0 the segments
    themselves, rounds 1 … ``PIECES`` the sub-arcs of the finer grid, only while some entry
    of the batch is open and none has failed; so a few close pairs among thousands cost a
    few hundred sampled segments, not a resampling of every slot.
    """
    (prob, path, nb) = jax.lax.stop_gradient((prob, path, nb))  # a yes/no answer
    M, col = prob.manifold, prob.collision
    margin = bound_margin(path)
    todo = (nb.valid[:-1] & ~(listed_pair_bounds(prob, path, nb) > margin)).reshape(-1)  # (N · n · capacity,)
    size = _budget(todo.size, prob.n_agents)
    rank = jnp.cumsum(todo, dtype=jnp.int32)  # the r-th open entry is where rank steps to r
    total = rank[-1]
    shape = nb.valid[:-1].shape
    proven = jax.vmap(lambda *e: _pair_segment_proven(M, col, *e, samples, margin))
    pieces = jax.vmap(lambda x, y, v, r: _piece(M, col, x, y, v, r), in_axes=(0, 0, 0, None))
    logs = jax.vmap(M.log)

    def batch(b):
        want = b * size + jnp.arange(1, size + 1, dtype=jnp.int32)
        k, i, s = jnp.unravel_index(jnp.minimum(jnp.searchsorted(rank, want), todo.size - 1), shape)
        j = nb.nbr[k, i, s]
        xi, yi, xj, yj = path[i, k], path[i, k + 1], path[j, k], path[j, k + 1]
        vi, vj = logs(xi, yi), logs(xj, yj)  # once per batch, not per round

        def more(c):
            r, open_, clear = c
            return clear & (r <= PIECES) & jnp.any(open_)

        def body(c):
            r, open_, clear = c
            (ai, bi, mi), (aj, bj, mj) = pieces(xi, yi, vi, r), pieces(xj, yj, vj, r)
            ok = proven(ai, bi, aj, bj, mi, mj)
            # round 0 leaves open what its samples do not prove; later rounds must prove every
            # piece of what is open
            return r + 1, jnp.where(r == 0, open_ & ~ok, open_), clear & ((r == 0) | jnp.all(ok | ~open_))

        init = (jnp.asarray(0, jnp.int32), want <= total, jnp.asarray(True))
        return jax.lax.while_loop(more, body, init)[2]

    def more(c):
        b, clear = c
        return clear & (b * size < total)

    def body(c):
        b, _ = c
        return b + 1, batch(b)

    _, clear = jax.lax.while_loop(more, body, (jnp.asarray(0, jnp.int32), jnp.asarray(True)))
    return jnp.all(jnp.isfinite(path)) & clear


def _budget(slots, n):
    """Open pair segments ``listed_segments_clear`` samples in one batch (a power of two)."""
    return int(min(max(64, 2 ** int(np.ceil(np.log2(max(1, 4 * n))))), max(64, slots)))


# -- "sampled unless settled" -------------------------------------------------------------


def _unless_settled(sampled, settled, samples, prob, path, *rest):
    """True where ``settled`` (the whole-segment bounds; None: never), else where
    ``sampled(prob, path, *rest, samples)`` proves the path clear, else where the same test
    proves every piece of a grid ``PIECES`` times finer clear, ``(samples − 1) · PIECES + 1``
    points per segment (the finer grid holds the coarser one); a NaN in the path is never
    clear.

    The finer grid is the same test run again on ``PIECES`` chunks of the refined path (each
    chunk N pieces, the geodesic sub-arcs between refined nodes, with their own Lipschitz
    constants), so the program holds one copy of the sampled test, in one loop of rounds: round 0
    the path itself, rounds 1 … PIECES the chunks, each round run only while some path (of a
    batch, under ``vmap``) is neither proven nor refuted.
    """
    if settled is None:
        settled = jnp.asarray(False)
    # a yes/no answer: no derivative flows through it
    (prob, path, rest), settled = jax.lax.stop_gradient(((prob, path, rest), settled))
    M = prob.manifold

    def round_ok(r):
        return sampled(prob, _chunk(M, path, r), *rest, samples, _chunk_times(prob, path, r))

    def more(c):
        r, done, _, _ = c
        return (r <= PIECES) & ~done

    def body(c):
        r, _, ok, fine = c
        res = round_ok(r)
        ok = ok | ((r == 0) & res)  # round 0 proves the path at ``samples`` points
        fine = fine & ((r == 0) | res)  # rounds 1 … PIECES: every chunk must be proven
        return r + 1, ok | ~fine, ok, fine

    init = (jnp.asarray(0), settled, settled, jnp.asarray(True))
    _, _, ok, fine = jax.lax.while_loop(more, body, init)
    return jnp.all(jnp.isfinite(path)) & (ok | fine)


def _chunk_times(prob, path, r):
    """The nodes' times of ``_chunk``'s round r (None where nothing depends on time)."""
    times = node_times(prob, path.dtype)
    if times is None:
        return None
    N = path.shape[1] - 1
    f = jnp.maximum(r - 1, 0) * N + jnp.arange(N + 1)
    return jnp.where(r == 0, times, f.astype(path.dtype) * (prob.horizon / (PIECES * N)))


def _chunk(M, path, r):
    """Round r's path: the path itself (r = 0), else chunk r − 1 of the path refined into
    PIECES pieces per segment (N + 1 refined nodes)."""
    N = path.shape[1] - 1
    f = jnp.maximum(r - 1, 0) * N + jnp.arange(N + 1)  # refined node indices 0 … PIECES · N
    seg = jnp.minimum(f // PIECES, N - 1)
    t = (f - seg * PIECES).astype(path.dtype) / PIECES
    along = jax.vmap(jax.vmap(lambda x, y, s: M.exp(x, s * M.log(x, y))), in_axes=(0, 0, None))
    refined = along(path[:, seg], path[:, seg + 1], t)
    return jnp.where(r == 0, path, refined)


# -- the certificate ----------------------------------------------------------------------


class Profile(NamedTuple):
    """Clearances at the dense points of every segment."""

    obstacle: jax.Array  # (n, N, samples): smallest obstacle clearance (+∞ without obstacles)
    pair_distance: jax.Array  # (pairs, N, samples): distance of every pair i < j (+∞: none)
    radius: jax.Array  # the collision radius d (0 without a collision term)


@program(static_argnames=("samples", "pairs"), once=True)
def clearance_profile(prob, path, samples: int = SEGMENT_SAMPLES, pairs: bool = True) -> Profile:
    """Obstacle clearance and pair distances at ``samples`` points of every segment
    (``pairs=False``: obstacles only). Every pair is evaluated: O(n²) memory."""
    M = prob.manifold
    pts = dense_points(M, path, samples)
    n = path.shape[0]
    obs = obstacle_clearance(prob, pts)
    none = jnp.full((1,) + pts.shape[1:3], jnp.inf, path.dtype)
    if not pairs:
        return Profile(obs, none, jnp.zeros((), path.dtype))
    if n == 1:
        return Profile(obs, none, jnp.zeros((), path.dtype))
    i, j = np.triu_indices(n, 1)
    col = prob.collision
    sq = jax.vmap(jax.vmap(jax.vmap(lambda a, b: nbm.pair_sqdist(M, col, a, b))))(pts[i], pts[j])
    radius = col.radius if col is not None else jnp.zeros((), path.dtype)
    return Profile(obs, jnp.sqrt(jnp.maximum(sq, 0.0)), radius)


# -- the certificate: a proof by subdivision ----------------------------------------------

#: a refinement round cuts every unsettled piece of a segment into this many pieces
PIECES = 16
#: the depth limit: after this many rounds (pieces of 16⁻¹⁰ ≈ 1e-12 of a segment) a piece
#: that is neither settled nor crossing leaves the path "uncertified"
MAX_ROUNDS = 10
#: at most this many open pieces in one round (beyond it the path is "uncertified")
MAX_PIECES = 1 << 16


def _along(M, x, y, lo, hi):
    """The PIECES + 1 points at fractions lo … hi of the geodesic segment x → y."""
    v = M.log(x, y)
    s = lo + (hi - lo) * jnp.linspace(0.0, 1.0, PIECES + 1, dtype=x.dtype)
    return jax.vmap(lambda t: M.exp(x, t * v))(s)


def _obstacle_piece(prob, path, group, a, k, o, s0, s1):
    """One item of ``_refine_obstacles``: fraction [s0, s1] of segment k of agent a against
    obstacle o of ``group``."""
    M, h = prob.manifold, prob.h
    ob = jax.tree.map(lambda leaf: leaf[o], group)
    x, y = path[a, k], path[a, k + 1]
    pts = _along(M, x, y, s0, s1)
    t = (k + s0 + (s1 - s0) * jnp.linspace(0.0, 1.0, PIECES + 1, dtype=x.dtype)) * h  # the points' times
    g = jax.vmap(lambda p, s: ob.at(M, s).lipschitz_gap(M, p))(pts, t)
    value = jax.vmap(lambda p, s: ob.at(M, s).clearance(M, p))(pts, t)
    rate = type(group).segment_length(M, x, y) + ob.motion(h)  # per unit fraction of the segment
    return g, value, pair_segment_bound(g[:-1], g[1:], rate * (s1 - s0) / PIECES, 0.0)


@program(static_argnames=("group", "batched"), once=True)
def _refine_obstacles(prob_b, path_b, group, owner, index, agent, seg, lo, hi, batched=True):
    """Pieces of segments against the obstacles of group number ``group`` (of
    ``obstacle_groups``), items of a stack of problems: at PIECES + 1 points of each item's
    fraction [lo, hi] of segment ``seg`` of ``agent`` of problem ``owner`` against obstacle
    ``index``, the 1-Lipschitz gap g, the clearance (the certificate's units) and the lower
    bound of g on each of the PIECES pieces. ``batched`` False: ``prob_b`` is one problem
    (not stacked; ``path_b`` is, with one path)."""

    def one(b, o, a, k, s0, s1):
        prob = problem_of(prob_b, b, batched)
        return _obstacle_piece(prob, path_b[b], obstacle_groups(prob.obstacles)[group], a, k, o, s0, s1)

    return jax.vmap(one)(owner, index, agent, seg, lo, hi)


def _pair_piece(prob, path, i, j, k, s0, s1):
    """One item of ``_refine_pairs``: fraction [s0, s1] of segment k of agents i and j."""
    M, col = prob.manifold, prob.collision
    P = _along(M, path[i, k], path[i, k + 1], s0, s1)
    Q = _along(M, path[j, k], path[j, k + 1], s0, s1)
    d = jnp.sqrt(jnp.maximum(jax.vmap(lambda a, b: nbm.pair_sqdist(M, col, a, b))(P, Q), 0.0))
    g = jax.vmap(lambda a, b: pair_gap(M, col, a, b))(P, Q)
    rate = pair_rate(M, col, path[i, k], path[i, k + 1], path[j, k], path[j, k + 1])
    return g, d, pair_segment_bound(g[:-1], g[1:], rate * (s1 - s0) / PIECES, 0.0)


@program(static_argnames=("batched",), once=True)
def _refine_pairs(prob_b, path_b, owner, first, second, seg, lo, hi, batched=True):
    """Pieces of segments of agent pairs, items of a stack of problems: at PIECES + 1 points
    of each item's fraction [lo, hi] of segment ``seg`` of problem ``owner``, the
    ``pair_gap``, the distance d_ij and the lower bound of the gap on each piece
    (``pair_rate``; ``batched`` as ``_refine_obstacles``')."""

    def one(b, i, j, k, s0, s1):
        return _pair_piece(problem_of(prob_b, b, batched), path_b[b], i, j, k, s0, s1)

    return jax.vmap(one)(owner, first, second, seg, lo, hi)


class _Proof(NamedTuple):
    verdict: str  # "proven clear", "crossing" or "uncertified"
    least: float  # the smallest value (clearance or distance) seen at the refined points
    at: tuple | None  # (*item, fraction) where it is


def _prove(refine, items, bounds, margins) -> list[_Proof]:
    """Subdivide the pieces whose whole-segment lower ``bounds`` do not exceed their
    problem's margin until every piece is settled, a point with a gap ≤ 0 is found, or the
    depth limit; one proof per problem.

    ``items``: int array (K, q), one row per segment item, its first column the problem
    (e.g. problem, agent, segment, obstacle); ``margins`` (problems,);
    ``refine(*columns, lo, hi)`` evaluates pieces as ``_refine_*`` do. Every round evaluates
    the open pieces of all problems together; a problem with a crossing stops there, one
    with more than ``MAX_PIECES`` open pieces or open pieces after ``MAX_ROUNDS`` rounds is
    "uncertified". A proof's ``at`` is (*item without the problem, fraction).
    """
    margins = np.asarray(margins, dtype=float)
    count = len(margins)
    items = np.asarray(items).reshape(-1, np.shape(items)[-1])
    open_ = np.flatnonzero(~(np.asarray(bounds) > margins[items[:, 0]]))  # NaN bounds stay open, and fail below
    rows = items[open_]
    lo = np.zeros(len(rows))
    hi = np.ones(len(rows))
    verdict = ["proven clear"] * count
    least, at = [math.inf] * count, [None] * count
    for _ in range(MAX_ROUNDS):
        crowded = np.flatnonzero(np.bincount(rows[:, 0], minlength=count) > MAX_PIECES)
        for b in crowded:
            verdict[b] = "uncertified"
        keep = ~np.isin(rows[:, 0], crowded)
        rows, lo, hi = rows[keep], lo[keep], hi[keep]
        if len(rows) == 0:
            break
        size = max(64, 1 << int(np.ceil(np.log2(len(rows)))))  # a few program shapes only
        pad = size - len(rows)
        cols = [jnp.asarray(np.pad(c, (0, pad), mode="edge")) for c in rows.T]
        g, value, lb = (
            np.asarray(a)[: len(rows)] for a in refine(*cols, *(np.pad(a, (0, pad), mode="edge") for a in (lo, hi)))
        )
        value = np.where(np.isnan(value), -np.inf, value)
        row_min = np.min(value, axis=1)
        crossing = np.zeros(count, bool)
        np.logical_or.at(crossing, rows[:, 0], ~np.all(g > 0, axis=1))  # a point inside (or a NaN)
        for b in np.unique(rows[:, 0]):
            mine = np.flatnonzero(rows[:, 0] == b)
            w = mine[np.argmin(row_min[mine])]
            q = int(np.argmin(value[w]))
            if value[w, q] < least[b]:
                fraction = lo[w] + (hi[w] - lo[w]) * q / PIECES
                least[b], at[b] = float(value[w, q]), (*(int(c) for c in rows[w, 1:]), float(fraction))
            if crossing[b]:
                verdict[b] = "crossing"
        item, piece = np.nonzero(~(lb > margins[rows[:, 0], None]) & ~crossing[rows[:, 0], None])
        width = (hi - lo)[item] / PIECES
        rows, lo = rows[item], lo[item] + width * piece
        hi = lo + width
    else:
        for b in np.unique(rows[:, 0]):
            verdict[b] = "uncertified"
    return [_Proof(v, lst, a) for v, lst, a in zip(verdict, least, at)]


def _certificate_arrays_one(prob, path, samples, pairs):
    M, col = prob.manifold, prob.collision
    profile = clearance_profile(prob, path, samples, pairs)
    times = node_times(prob, path.dtype)
    groups = tuple(
        group_segment_bounds(M, g, path, times) if g.has_bound() else None for g in obstacle_groups(prob.obstacles)
    )
    with_pairs = pairs and col is not None and prob.n_agents > 1
    return profile, groups, all_pair_bounds(prob, path) if with_pairs else None


@program(static_argnames=("samples", "pairs", "batched"), once=True)
def _certificate_arrays(prob_b, path_b, samples, pairs, batched=True):
    """The certificate's arrays of a stack of problems in one program: each one's
    ``clearance_profile``, the whole-segment bounds of every obstacle group with a
    1-Lipschitz gap (None for the others), and of every pair (None where ``pairs`` is False
    or there is no collision term). ``batched`` False: one problem, not stacked
    (``problem.per_problem``; vmapped, rv.clearance of the passing example took 8.4-8.8 ms
    against 5.1-6.3)."""
    return per_problem(lambda prob, path: _certificate_arrays_one(prob, path, samples, pairs), prob_b, path_b, batched)


def _prove_obstacles(prob_b, path_b, group_bounds, margins, batched) -> tuple[list[_Proof], bool]:
    """The obstacle part of the proofs of a stack of problems, and whether they are proofs
    (every obstacle has a 1-Lipschitz gap; obstacles without one are only sampled)."""
    per_group = []
    for group, bounds in enumerate(group_bounds):
        if bounds is None:
            continue
        bounds = np.asarray(bounds)  # (problems, o, n, N)
        items = np.stack(np.meshgrid(*(np.arange(d) for d in bounds.shape), indexing="ij"), -1).reshape(-1, 4)
        refine = lambda b, o, a, k, lo, hi, group=group: _refine_obstacles(  # noqa: E731
            prob_b, path_b, group, b, o, a, k, lo, hi, batched
        )
        per_group.append(_prove(refine, items, bounds.reshape(-1), margins))
    proofs = [_worst([p[b] for p in per_group]) for b in range(len(margins))]
    return proofs, all(b is not None for b in group_bounds)


def _worst(proofs) -> _Proof:
    """One verdict of several: a crossing over an uncertified piece over a proof."""
    rank = {"crossing": 0, "uncertified": 1, "proven clear": 2}
    verdict = min((p.verdict for p in proofs), key=rank.get, default="proven clear")
    least = min(proofs, key=lambda p: p.least, default=_Proof(verdict, math.inf, None))
    return _Proof(verdict, least.least, least.at)


@program(static_argnames=("capacity", "samples"))
def _listed_pair_minimum(prob, path, capacity, samples):
    """The certificate's pair part through lists in one program: the lists' largest count,
    the smallest gap d − 2d over ``samples`` points of every segment and where it is
    (i, j, k, sample), and every listed pair's whole-segment bound with its partner."""
    M, col = prob.manifold, prob.collision
    nb = nbm.build(M, col, path, nbm.certificate_reach(M, col, path), capacity)
    gaps = listed_pair_gaps(M, col, path, nb, samples)  # (N, n, capacity)
    k, i, slot = jnp.unravel_index(jnp.argmin(gaps), gaps.shape)
    j = nb.nbr[k, i, slot]
    P = segment_points(M, path[i, k], path[i, k + 1], samples)
    Q = segment_points(M, path[j, k], path[j, k + 1], samples)
    q = jnp.argmin(jax.vmap(lambda a, b: nbm.pair_sqdist(M, col, a, b))(P, Q))
    return jnp.max(nb.count), gaps[k, i, slot], jnp.stack([i, j, k, q]), listed_pair_bounds(prob, path, nb), nb.nbr[:-1]


#: the certificate's lists' first capacity (grown to the next power of two where short)
FIRST_CAPACITY = 16


def _pair_parts(probs, prob_b, path_b, samples, profiles, pair_bounds, margins, batched):
    """For each problem of a stack, (d_min, (i, j, k, s), proof) of the pairs: the sampled
    minimum and the proof by subdivision, over all pairs (few agents; the proofs of all
    problems refined together) or through the certificate's lists (many, problem by problem:
    every pair that can come closer than the sampled minimum is listed,
    ``neighbors.certificate_reach``)."""
    s = np.linspace(0.0, 1.0, samples)
    refine = lambda b, i, j, k, lo, hi: _refine_pairs(prob_b, path_b, b, i, j, k, lo, hi, batched)  # noqa: E731
    B = len(probs)
    if nbm.pairs_listed(probs[0]):
        out = []
        for b, prob in enumerate(probs):

            def run(cap, b=b, prob=prob):
                worst, gap, where, bounds, nbr = _listed_pair_minimum(prob, path_b[b], cap, samples)
                return (gap, where, bounds, nbr), worst

            gap, where, bounds, nbr = nbm.grow_until_complete(run, FIRST_CAPACITY)
            i, j, k, q = (int(v) for v in np.asarray(where))
            bounds, nbr = np.asarray(bounds), np.asarray(nbr)  # (N, n, capacity)
            kk, ii, slot = np.unravel_index(np.arange(bounds.size), bounds.shape)
            items = np.stack([np.full_like(ii, b), ii, nbr[kk, ii, slot], kk], -1)
            proof = _prove(refine, items, bounds.reshape(-1), margins)[b]
            out.append((float(gap) + 2.0 * float(prob.collision.radius), (min(i, j), max(i, j), k, float(s[q])), proof))
        return out
    i, j = np.triu_indices(probs[0].n_agents, 1)
    if pair_bounds is None:  # no collision term: distances are reported, nothing is a barrier
        proofs = [_Proof("proven clear", math.inf, None)] * B
    else:
        bounds = np.asarray(pair_bounds)  # (problems, pairs, N)
        bb, pp, kk = np.unravel_index(np.arange(bounds.size), bounds.shape)
        proofs = _prove(refine, np.stack([bb, i[pp], j[pp], kk], -1), bounds.reshape(-1), margins)
    out = []
    for b in range(B):
        dist = profiles[b].pair_distance
        p, k, q = np.unravel_index(np.argmin(dist), dist.shape)
        out.append((float(dist[p, k, q]), (int(i[p]), int(j[p]), int(k), float(s[q])), proofs[b]))
    return out


@dataclasses.dataclass(frozen=True)
class Clearance:
    """Clearance of a path along its segments: the certificate.

    The minima are taken over ``samples`` dense points of every segment (both ends) and the
    points the proof refined. ``feasible`` is a proof: every piece of every segment is shown
    clear by the Lipschitz bound of its two ends, pieces the bound does not settle being cut
    into ``PIECES`` until it does (or a point inside an obstacle or a collision is found, or
    the depth limit ``MAX_ROUNDS`` is reached: "uncertified", never "clear").

    Attributes:
      obstacle: min over obstacles of the barrier value B (> 0 in free space; +inf when
        there are no obstacles). Units are the obstacle's: ‖q − c‖² − (d + r)² for a
        ``Disk``, θ − r for a ``Cap``, B(x) for an ``Obstacle``.
      pair_distance: min distance d_ij between two agents at equal times (+inf for one agent).
      pair_gap: min of d_ij − 2d (d: ``collision.radius``; 0 without a collision term).
      feasible: the verdict is "proven clear" (or "sampled clear").
      obstacle_at: (agent, segment k, fraction s along it) of the obstacle minimum, or None.
      pair_at: (agent i, agent j, segment k, s) of the pair minimum, or None.
      samples: points per segment (both ends included).
      verdict: "proven clear"; "sampled clear" (clear at the samples, but an ``Obstacle``
        without ``lipschitz`` cannot be proven); "crossing" (a point inside an obstacle or a
        collision found); "uncertified" (neither, at the depth limit).
    """

    obstacle: float
    pair_distance: float
    pair_gap: float
    feasible: bool
    obstacle_at: tuple | None
    pair_at: tuple | None
    samples: int
    verdict: str

    @property
    def proven(self) -> bool:
        """Whether ``feasible`` is a proof along every segment."""
        return self.verdict == "proven clear"


def clearance(prob, path, samples: int = SEGMENT_SAMPLES) -> Clearance:
    """The certificate of ``path`` (n, N + 1, *ps) (``rv.clearance``): minima over ``samples``
    points of each segment, and the proof by subdivision that every segment is clear
    (``Clearance``). Above ``neighbors.DENSE_MAX_AGENTS`` agents with a collision term, the
    pairs come from lists of every pair that can attain a segment's closest approach, so the
    result is the all-pairs one with memory linear in the number of agents."""
    return clearances([prob], [path], samples)[0]


def clearances(probs, paths, samples: int = SEGMENT_SAMPLES, prob_b=None) -> list[Clearance]:
    """``clearance`` of each of ``probs`` (problems of one structure, as ``rv.solve_batch``
    takes them) at its path of ``paths``: the certificates' arrays of all of them in one
    program, their pieces refined together (one program call per round for the whole
    batch, not per problem). ``prob_b``: the problems already stacked, or None."""
    if int(samples) != samples or samples < 2:
        raise ValueError(f"samples: need an integer >= 2, got {samples!r}")
    samples = int(samples)
    probs = list(probs)
    if isinstance(paths, np.ndarray):  # stacked (a batch's solutions): checked at once
        host = np.asarray(check_path(probs[0], paths, batch=(len(probs),)))
    else:
        host = np.stack([np.asarray(check_path(p, x)) for p, x in zip(probs, paths)])
    batched = len(probs) > 1
    if not batched:
        last = _last_certificate(probs[0], host, samples)
        if last is not None:
            return [last]
        out = _clearances(probs, host, samples, prob_b, batched)
        _LAST[:] = [(probs[0], host.copy(), _settings(samples), out[0])]
        return out
    return _clearances(probs, host, samples, prob_b, batched)


#: the last certificate of one path: (problem, its path on the host, ``_settings``, Clearance).
#: A solve certifies its solution; ``rv.clearance(prob, sol.path)`` or ``rv.residual(sol)``
#: after it returns that result instead of computing it again (the same problem object, whose
#: arrays JAX never changes, an equal path, the same settings). Held strongly, so the object's
#: id is not reused.
_LAST: list = []


def _settings(samples):
    """What a certificate depends on besides its problem and path."""
    return samples, PIECES, MAX_ROUNDS, MAX_PIECES, FIRST_CAPACITY


def _last_certificate(prob, host, samples):
    if not _LAST:
        return None
    p, path, settings, result = _LAST[0]
    same = p is prob and settings == _settings(samples) and path.shape == host.shape and path.dtype == host.dtype
    return result if same and np.array_equal(path, host) else None


def _clearances(probs, host, samples, prob_b, batched):
    """``clearances`` of the checked paths ``host`` (problems, *path)."""
    path_b = jax.device_put(host)
    if not batched:
        prob_b = probs[0]
    elif prob_b is None:
        prob_b = stacked(tuple(probs))
    prob = probs[0]
    arrays = _certificate_arrays(prob_b, path_b, samples, not nbm.pairs_listed(prob), batched)
    (obs_b, dist_b, radius_b), group_bounds, pair_bounds = jax.tree.map(np.asarray, arrays)
    profiles = [Profile(obs_b[b], dist_b[b], radius_b[b]) for b in range(len(probs))]
    margins = np.array([float(bound_margin(path)) for path in host])
    s = np.linspace(0.0, 1.0, samples)
    obstacle_proofs, proven = (None, True)
    if prob.obstacles:
        obstacle_proofs, proven = _prove_obstacles(prob_b, path_b, group_bounds, margins, batched)
    pair_parts = None
    if prob.n_agents > 1:
        pair_parts = _pair_parts(probs, prob_b, path_b, samples, profiles, pair_bounds, margins, batched)
    out = []
    for b, (p, profile) in enumerate(zip(probs, profiles)):
        obs, dist = profile.obstacle, profile.pair_distance
        o_min, obstacle_at = float(np.min(obs)), None
        proofs = []
        if p.obstacles:
            a, k, q = np.unravel_index(np.argmin(obs), obs.shape)
            obstacle_at = (int(a), int(k), float(s[q]))
            proof = obstacle_proofs[b]
            if proof.least < o_min:
                o_min, obstacle_at = proof.least, proof.at[1:]
            proofs.append(proof)
        d_min, pair_at = math.inf, None
        if pair_parts is not None:
            d_min, pair_at, proof = pair_parts[b]
            if proof.least < d_min:
                i, j, *rest = proof.at
                d_min, pair_at = proof.least, (min(i, j), max(i, j), *rest)
            proofs.append(proof)
        gap = d_min - (0.0 if p.collision is None else 2.0 * float(p.collision.radius))
        verdict = _worst(proofs).verdict
        nan = not (np.all(np.isfinite(obs) | np.isposinf(obs)) and np.all(np.isfinite(dist) | np.isposinf(dist)))
        if nan or not ((o_min > 0) and (p.collision is None or gap > 0)):
            verdict = "crossing"  # at a sample (a NaN anywhere is never certified)
        elif verdict == "proven clear" and not proven:
            verdict = "sampled clear"
        feasible = verdict in ("proven clear", "sampled clear")
        out.append(Clearance(o_min, d_min, gap, feasible, obstacle_at, pair_at, samples, verdict))
    return out


def prefetch(prob, path, samples: int = SEGMENT_SAMPLES):
    """Build the programs ``clearance(prob, path)`` runs first in the background
    (``_programs``' ``prefetch``: traced here, compiled by a worker thread), so that a solve
    checking a user's start with the certificate compiles them beside its solver. The refinement
    rounds and grown lists that some paths need are built when they are."""
    path_b = jax.device_put(np.asarray(check_path(prob, path))[None])
    _certificate_arrays.prefetch(prob, path_b, samples, not nbm.pairs_listed(prob), False)
    if prob.n_agents > 1 and nbm.pairs_listed(prob):
        _listed_pair_minimum.prefetch(prob, path_b[0], FIRST_CAPACITY, samples)


def certified(prob, path) -> bool:
    """Whether ``path`` passes the certificate (``clearance(...).feasible``); trivially True
    without obstacles and collisions."""
    return certified_all([prob], [path])[0]


def certified_all(probs, paths, prob_b=None) -> list[bool]:
    """``certified`` of each problem of one structure at its path (``clearances``;
    ``prob_b``: the problems stacked, or None)."""
    if not probs[0].obstacles and probs[0].collision is None:
        return [True] * len(probs)
    return [c.feasible for c in clearances(probs, paths, prob_b=prob_b)]


__all__ = [
    "MAX_ROUNDS",
    "PIECES",
    "SEGMENT_SAMPLES",
    "Clearance",
    "Profile",
    "all_pair_bounds",
    "bound_margin",
    "certified",
    "certified_all",
    "clearance",
    "clearance_profile",
    "clearances",
    "dense_points",
    "listed_pair_bounds",
    "listed_segments_clear",
    "obstacles_clear",
    "obstacles_exact",
    "pair_segment_bound",
    "prefetch",
    "segment_points",
    "segments_clear",
    "segments_settled",
]
