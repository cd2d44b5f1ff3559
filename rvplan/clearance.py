"""Clearance along the segments of a path: the one test the solvers, the starts and the
certificate share (DESIGN.md §3, "tunnelling").

Nodes outside every obstacle do not make a path safe: the geodesic segment between two
nodes can cross an obstacle or another agent. Every segment is therefore checked at
``SEGMENT_SAMPLES`` points (both ends included), unless a Lipschitz bound from its two ends
proves it clear:

* an obstacle gap g that is 1-Lipschitz in the distance a constant-speed segment of length δ
  covers is ≥ (g(x_k) + g(x_{k+1}) − δ) / 2 along the whole segment
  (``potentials.obstacles_segment_bound``);
* a pair distance along segments of lengths δ_i, δ_j is ≥ (d_0 + d_1 − δ_i − δ_j) / 2
  (``pair_segment_bound``; triangle inequality from both ends).

The bounds are sufficient, not necessary: a segment they do not settle is sampled, so a
path the bounds settle passes the sampled test too. Callers:

* the solvers accept no trial step whose segments are not clear (``segments_clear``, all
  pairs; ``listed_segments_clear`` for the pairs of neighbour lists, many agents);
* the starts keep only candidate paths that are clear;
* ``rv.clearance`` (``clearance``) reports the minima at the same dense points: the
  certificate a converged solution must pass.

Shapes: ``path`` (n, N + 1, *ps); dense points (n, N, samples, *ps).
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from . import neighbors as nbm
from ._programs import program
from .potentials import obstacles_clearance, obstacles_segment_bound
from .problem import check_path

#: dense points per segment in the solvers' step acceptance, the starts and ``rv.clearance``
#: (one number, so that a path the solver accepts is one the certificate passes)
SEGMENT_SAMPLES = 16


def segment_points(M, x, y, samples: int):
    """``samples`` points along the geodesic segment from x to y, both ends included."""
    s = jnp.linspace(0.0, 1.0, samples, dtype=x.dtype)
    v = M.log(x, y)
    return jax.vmap(lambda t: M.exp(x, t * v))(s)


def dense_points(M, path, samples: int):
    """Points along every geodesic segment of every agent: (n, N, samples, *ps)."""
    return jax.vmap(jax.vmap(lambda x, y: segment_points(M, x, y, samples)))(path[:, :-1], path[:, 1:])


def bound_margin(path):
    """How far above zero a Lipschitz lower bound must be to settle a segment: well above
    the rounding of the distances it is made of (in the path's precision)."""
    return 64.0 * jnp.finfo(path.dtype).eps * (1.0 + jnp.max(jnp.abs(path)))


def pair_segment_bound(d0, d1, length_i, length_j):
    """Lower bound of a pair's distance along a segment from the distances d0, d1 at its ends
    and the agents' segment lengths: (d0 + d1 − δ_i − δ_j) / 2 (triangle inequality from both
    ends, constant-speed segments)."""
    return 0.5 * (d0 + d1 - length_i - length_j)


# -- obstacles ----------------------------------------------------------------------------


def obstacle_clearance(prob, points):
    """Smallest obstacle clearance at every dense point (n, N, samples) (+∞ without obstacles)."""
    M = prob.manifold
    if not prob.obstacles:
        return jnp.full(points.shape[:3], jnp.inf, points.dtype)
    flat = points.reshape((-1,) + tuple(M.point_shape))
    return jax.vmap(lambda x: obstacles_clearance(M, prob.obstacles, x))(flat).reshape(points.shape[:3])


def obstacles_settled(prob, path):
    """Traceable: every segment proven clear of every obstacle by the Lipschitz bound, or
    None where an obstacle has none (a general ``Obstacle``)."""
    lb = obstacles_segment_bound(prob.manifold, prob.obstacles, path)
    return None if lb is None else jnp.all(lb > bound_margin(path))


def _obstacles_sampled(prob, path, samples):
    return jnp.all(obstacle_clearance(prob, dense_points(prob.manifold, path, samples)) > 0)


def obstacles_clear(prob, path, samples: int = SEGMENT_SAMPLES):
    """Traceable: every dense point of every segment is outside every obstacle (a NaN is
    never clear); sampled only where the Lipschitz bound does not settle every segment."""
    if not prob.obstacles:
        return jnp.all(jnp.isfinite(path))
    return _unless_settled(_obstacles_sampled, obstacles_settled(prob, path), samples, prob, path)


# -- all pairs (few agents) ---------------------------------------------------------------


def segments_settled(prob, path):
    """Traceable: every segment proven clear of obstacles and of every other agent by the
    Lipschitz bounds from its two ends (no sampling), or None where an obstacle has no
    such bound."""
    M = prob.manifold
    settled = jnp.asarray(True)
    if prob.obstacles:
        obstacles = obstacles_settled(prob, path)
        if obstacles is None:
            return None
        settled = settled & obstacles
    if prob.collision is not None and prob.n_agents > 1:
        col = prob.collision
        i, j = np.triu_indices(prob.n_agents, 1)
        d = jnp.sqrt(jnp.maximum(jax.vmap(jax.vmap(lambda a, b: col.sqdist(M, a, b)))(path[i], path[j]), 0.0))
        lengths = nbm.segment_lengths(M, col, path)
        lb = pair_segment_bound(d[:, :-1], d[:, 1:], lengths[i], lengths[j])
        settled = settled & jnp.all(lb > 2.0 * col.radius + bound_margin(path))
    return settled


def _all_sampled(prob, path, samples):
    profile = clearance_profile(prob, path, samples)
    ok = jnp.all(profile.obstacle > 0)  # False on NaN
    if prob.collision is not None and prob.n_agents > 1:
        ok = ok & jnp.all(profile.pair_distance - 2.0 * profile.radius > 0)
    return ok


def segments_clear(prob, path, samples: int = SEGMENT_SAMPLES):
    """Traceable: True where ``path`` stays clear of every obstacle and every other agent at
    ``samples`` points of each geodesic segment (a NaN is never clear). Every pair is tested
    (O(n²) memory; many agents use ``listed_segments_clear``). Sampled only when some
    segment is not settled by the Lipschitz bounds (``segments_settled``)."""
    if not prob.obstacles and prob.collision is None:
        return jnp.all(jnp.isfinite(path))
    return _unless_settled(_all_sampled, segments_settled(prob, path), samples, prob, path)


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


def _listed_settled(prob, path, nb):
    """Traceable: every listed pair of every segment settled by ``pair_segment_bound``."""
    M, col = prob.manifold, prob.collision
    lengths = nbm.segment_lengths(M, col, path)  # (n, N)
    margin = bound_margin(path)

    def bound(k):
        X0, X1 = path[:, k], path[:, k + 1]
        j = nb.nbr[k]
        d0 = jax.vmap(lambda x, ys: jax.vmap(lambda y: nbm.pair_sqdist(M, col, x, y))(ys))(X0, X0[j])
        d1 = jax.vmap(lambda x, ys: jax.vmap(lambda y: nbm.pair_sqdist(M, col, x, y))(ys))(X1, X1[j])
        lb = pair_segment_bound(
            jnp.sqrt(jnp.maximum(d0, 0.0)), jnp.sqrt(jnp.maximum(d1, 0.0)), lengths[:, k, None], lengths[j, k]
        )
        return jnp.all((lb > 2.0 * col.radius + margin) | ~nb.valid[k])

    return jnp.all(jax.lax.map(bound, jnp.arange(path.shape[1] - 1)))


def _listed_sampled(prob, path, nb, samples):
    return jnp.all(listed_pair_gaps(prob.manifold, prob.collision, path, nb, samples) > 0)


def listed_segments_clear(prob, path, nb: nbm.Neighbors, samples: int = SEGMENT_SAMPLES):
    """Traceable: no listed pair comes within 2d at ``samples`` points of any segment
    (sampled only when some listed pair is not settled by ``pair_segment_bound``). Pairs not
    listed are clear when the lists' reach covers 2d plus both agents' segment lengths
    (``neighbors.solver_reach``). Obstacles are ``obstacles_clear``'s."""
    return _unless_settled(_listed_sampled, _listed_settled(prob, path, nb), samples, prob, path, nb)


# -- "sampled unless settled" -------------------------------------------------------------


def _unless_settled(sampled, settled, samples, prob, path, *rest):
    """``sampled(prob, path, *rest, samples)`` unless ``settled`` (None: always sampled); a
    NaN in the path is never clear."""
    if settled is None:
        return sampled(prob, path, *rest, samples)
    # a yes/no answer: no derivative flows through it (and custom_vmap has no reverse mode)
    operands, settled = jax.lax.stop_gradient(((prob, path, *rest), settled))
    return jnp.all(jnp.isfinite(path)) & _sampled_unless_settled(sampled, samples)(settled, *operands)


@functools.cache
def _sampled_unless_settled(sampled, samples: int):
    """True where settled, else the sampled test; batched (``vmap``), the sampling runs for
    the whole batch only when some member is not settled (a plain ``lax.cond`` would become
    a select and sample every time)."""

    @jax.custom_batching.custom_vmap
    def test(settled, *operands):
        return jax.lax.cond(settled, lambda: jnp.asarray(True), lambda: sampled(*operands, samples))

    @test.def_vmap
    def rule(axis_size, in_batched, settled, *operands):
        settled_b, *operands_b = in_batched
        settled = settled if settled_b else jnp.broadcast_to(settled, (axis_size,))
        axes = tuple(jax.tree.map(lambda b: 0 if b else None, ob) for ob in operands_b)

        def sample_all():
            return settled | jax.vmap(lambda *ops: sampled(*ops, samples), in_axes=axes)(*operands)

        return jax.lax.cond(jnp.all(settled), lambda: jnp.ones(axis_size, bool), sample_all), True

    return test


# -- the certificate ----------------------------------------------------------------------


class Profile(NamedTuple):
    """Clearances at the dense points of every segment."""

    obstacle: jax.Array  # (n, N, samples): smallest obstacle clearance (+∞ without obstacles)
    pair_distance: jax.Array  # (pairs, N, samples): distance of every pair i < j (+∞: none)
    radius: jax.Array  # the collision radius d (0 without a collision term)


@program(static_argnames=("samples", "pairs"))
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


@program(static_argnames=("capacity", "samples"))
def _listed_pair_minimum(M, col, path, capacity, samples):
    """The certificate's pair part in one program: the lists' largest count, the smallest
    gap d − 2d over ``samples`` points of every segment, and where it is (i, j, k, sample)."""
    nb = nbm.build(M, col, path, nbm.certificate_reach(M, col, path), capacity)
    gaps = listed_pair_gaps(M, col, path, nb, samples)  # (N, n, capacity)
    k, i, slot = jnp.unravel_index(jnp.argmin(gaps), gaps.shape)
    j = nb.nbr[k, i, slot]
    P = segment_points(M, path[i, k], path[i, k + 1], samples)
    Q = segment_points(M, path[j, k], path[j, k + 1], samples)
    q = jnp.argmin(jax.vmap(lambda a, b: nbm.pair_sqdist(M, col, a, b))(P, Q))
    return jnp.max(nb.count), gaps[k, i, slot], jnp.stack([i, j, k, q])


def listed_pair_clearance(M, col, path, samples: int, capacity: int = 16):
    """(d_min, (i, j, k, s_index)) over dense points of all segments, via lists of the pairs
    that can attain the minimum (``neighbors.certificate_reach``; the capacity grows until
    none overflows)."""

    def run(cap):
        worst, gap, where = _listed_pair_minimum(M, col, path, cap, samples)
        return (gap, where), worst

    gap, where = nbm.grow_until_complete(run, capacity)
    i, j, k, q = (int(v) for v in np.asarray(where))
    radius = 0.0 if col is None else float(col.radius)
    return float(gap) + 2.0 * radius, (min(i, j), max(i, j), k, q)


@dataclasses.dataclass(frozen=True)
class Clearance:
    """Minimum clearance over dense points of every segment of a path.

    Attributes:
      obstacle: min over obstacles of the barrier value B (> 0 in free space; +inf when
        there are no obstacles). Units are the obstacle's: ‖q − c‖² − (d + r)² for a
        ``Disk``, θ − r for a ``Cap``, B(x) for an ``Obstacle``.
      pair_distance: min distance d_ij between two agents at equal times (+inf for one agent).
      pair_gap: min of d_ij − 2d (d: ``collision.radius``; 0 without a collision term).
      feasible: obstacle > 0 and (without a collision term, or pair_gap > 0).
      obstacle_at: (agent, segment k, fraction s along it) of the obstacle minimum, or None.
      pair_at: (agent i, agent j, segment k, s) of the pair minimum, or None.
      samples: points per segment (both ends included).
    """

    obstacle: float
    pair_distance: float
    pair_gap: float
    feasible: bool
    obstacle_at: tuple | None
    pair_at: tuple | None
    samples: int


def clearance(prob, path, samples: int = SEGMENT_SAMPLES) -> Clearance:
    """Clearance of ``path`` (n, N + 1, *ps) along ``samples`` points of each segment
    (``rv.clearance``). Above ``neighbors.DENSE_MAX_AGENTS`` agents with a collision term,
    the pairs come from lists of every pair that can attain a segment's closest approach, so
    the reported minimum is the all-pairs one with memory linear in the number of agents."""
    if int(samples) != samples or samples < 2:
        raise ValueError(f"samples: need an integer >= 2, got {samples!r}")
    path = check_path(prob, path)
    listed = nbm.pairs_listed(prob)
    obs, dist, radius = (np.asarray(a) for a in clearance_profile(prob, path, int(samples), pairs=not listed))
    s = np.linspace(0.0, 1.0, samples)
    o_min = float(np.min(obs))
    obstacle_at = None
    if prob.obstacles:
        a, k, q = np.unravel_index(np.argmin(obs), obs.shape)
        obstacle_at = (int(a), int(k), float(s[q]))
    pair_at, d_min = None, math.inf
    if listed:
        d_min, (i, j, k, q) = listed_pair_clearance(prob.manifold, prob.collision, path, int(samples))
        pair_at, radius = (i, j, k, float(s[q])), float(prob.collision.radius)
    elif prob.n_agents > 1:
        p, k, q = np.unravel_index(np.argmin(dist), dist.shape)
        i, j = np.triu_indices(prob.n_agents, 1)
        pair_at = (int(i[p]), int(j[p]), int(k), float(s[q]))
        d_min = float(dist[p, k, q])
    gap = d_min - 2.0 * float(radius)
    feasible = (o_min > 0) and (prob.collision is None or gap > 0)
    if not (np.all(np.isfinite(obs) | np.isposinf(obs)) and np.all(np.isfinite(dist) | np.isposinf(dist))):
        feasible = False  # a NaN anywhere is never certified
    return Clearance(o_min, d_min, gap, bool(feasible), obstacle_at, pair_at, int(samples))


def certified(prob, path) -> bool:
    """Whether ``path`` passes the certificate (``clearance(...).feasible``); trivially True
    without obstacles and collisions."""
    if not prob.obstacles and prob.collision is None:
        return True
    return clearance(prob, path).feasible


__all__ = [
    "SEGMENT_SAMPLES",
    "Clearance",
    "Profile",
    "bound_margin",
    "certified",
    "clearance",
    "clearance_profile",
    "dense_points",
    "listed_pair_clearance",
    "listed_segments_clear",
    "obstacles_clear",
    "pair_segment_bound",
    "segment_points",
    "segments_clear",
    "segments_settled",
]
