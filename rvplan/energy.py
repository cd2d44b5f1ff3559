"""The discrete energy J_h of DESIGN.md §2 — the only place it is written.

Notation and shapes (n agents, N steps, manifold of dimension m, points ``ps``):

* ``path``: (n, N + 1, *ps), nodes x_{i,k} at t_k = k h, h = T / N;
* ``v_end``: (n, *ps), the end velocities v_N (given in case 2, unknowns in T S in cases
  1 and 3, unused in case 4);
* accelerations by geometric finite differences,
  a_k = (log_{x_k} x_{k+1} + log_{x_k} x_{k−1}) / h²  (0 < k < N),
  a_0 = 2 (log_{x_0} x_1 − h v_0) / h²  (ghost node eliminated),
  a_N = 2 (log_{x_N} x_{N−1} + h v_N) / h²  (no a_N term in case 4);
* trapezoid weights w_0 = w_N = h / 2, w_k = h;

    J_h = Σ_i [ Σ_k w_k ½‖a_{i,k}‖² + Σ_{k<N} κ/(2h) d(x_{i,k}, x_{i,k+1})² ] + Σ_k w_k V(x_{·,k}).

For its derivatives J_h is organised as a sum of *windows*: window c (1 ≤ c ≤ N) holds the
terms centred on node c — its acceleration term, the κ term of the segment (c − 1, c) and
the potential at node c — and depends on nodes c − 1, c, c + 1 only (window N on x_{N−1},
x_N, v_N; window 1 also holds a_0). The banded Newton differentiates windows separately,
which gives the Hessian's block-pentadiagonal structure for free; ``energy_of_path`` sums
the same terms as kinetic terms per agent plus the trapezoid sum of V.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from ._programs import program
from .manifolds import Product
from .neighbors import pair_potential
from .potentials import obstacle_groups, obstacles_value
from .problem import check_path, flag_axis, node_times, pick


def node_potential(prob, X, pairs=None, collisions=True, t=None):
    """V(x_{1,k}, …, x_{n,k}, t_k) at one time t: obstacles (where they stand at t) +
    collision pairs (once each) + user V (``V(X)`` or ``V(X, t)``).

    ``pairs``: None (every pair) or this node's neighbour list ``(nbr, valid)``
    (``rvplan.neighbors``), which must hold every pair closer than the collision's cutoff.
    ``collisions=False`` leaves the pair terms out (Newton–CG differentiates them itself).
    ``t`` may be None only where nothing depends on time (``prob.time_dependent``).
    """
    M = prob.manifold
    total = jnp.zeros((), dtype=X.dtype)
    if prob.obstacles:
        total = total + jnp.sum(jax.vmap(lambda x: obstacles_value(M, prob.obstacles, x, t))(X))
    with_pairs = collisions and prob.collision is not None and X.shape[0] > 1
    if with_pairs and pairs is not None:
        total = total + pair_potential(M, prob.collision, X, *pairs)
    elif with_pairs:
        n = X.shape[0]
        i, j = jnp.triu_indices(n, 1)
        total = total + jnp.sum(jax.vmap(lambda a, b: prob.collision.value(M, a, b))(X[i], X[j]))
    if prob.potential is not None:
        total = total + user_potential(prob, X, t)
    return total


def user_potential(prob, X, t):
    """The user's V at the agents' points X and time t (``V(X)`` or ``V(X, t)``); on a
    product X is given as the tuple of the factors' stacked points."""
    X = prob.unpacked(X)
    if not prob.potential_takes_time:
        return prob.potential(X)
    if t is None:
        raise ValueError("potential: V(X, t) is evaluated without a time")
    return prob.potential(X, jnp.asarray(t, X.dtype))


def _half_squares(M, x, terms):
    """Σ ½ w ‖v‖² over the terms ((w, v), …), v ∈ T_x M."""
    return sum(0.5 * w * M.inner(x, v, v) for w, v in terms)


def agent_window_terms(M, h, kappa, xp, x, xn):
    """One agent's share of window c (1 ≤ c < N) as weighted squares ((w, v), …) of tangent
    vectors at x_c: h ½‖a_c‖² + κ/(2h) d(x_{c−1}, x_c)² (the form Gauss–Newton uses)."""
    back = M.log(x, xp)
    acc = (M.log(x, xn) + back) / h**2
    # d(x_{c−1}, x_c)² = ‖log_{x_c} x_{c−1}‖²: the log is already at hand
    return (h, acc), (kappa / h, back)


def agent_window(M, h, kappa, xp, x, xn):
    """One agent's share of window c (1 ≤ c < N): h ½‖a_c‖² + κ/(2h) d(x_{c−1}, x_c)²."""
    return _half_squares(M, x, agent_window_terms(M, h, kappa, xp, x, xn))


def agent_start_terms(M, h, x0, v0, x1):
    """One agent's w_0 ½‖a_0‖² as weighted squares of tangent vectors at x_0."""
    return ((0.5 * h, 2.0 * (M.log(x0, x1) - h * v0) / h**2),)


def agent_start(M, h, x0, v0, x1):
    """One agent's w_0 ½‖a_0‖² with the ghost node eliminated (depends on x_1 only)."""
    return _half_squares(M, x0, agent_start_terms(M, h, x0, v0, x1))


def agent_end_terms(M, h, kappa, xp, x, v, with_acc):
    """One agent's share of window N as weighted squares of tangent vectors at x_N.
    ``with_acc``: whether the a_N term is there (not in case 4): a bool, or a traced 0/1 flag
    of a mixed problem's agent (``end_acceleration``) that weights it."""
    back = M.log(x, xp)
    terms = ((kappa / h, back),)
    if with_acc is not False:
        w = 0.5 * h if with_acc is True else 0.5 * h * jnp.asarray(with_acc, x.dtype)
        terms = terms + ((w, 2.0 * (back + h * v) / h**2),)
    return terms


def agent_end(M, h, kappa, xp, x, v, with_acc):
    """One agent's share of window N: w_N ½‖a_N‖² (``with_acc``) + κ/(2h) d(x_{N−1}, x_N)²."""
    return _half_squares(M, x, agent_end_terms(M, h, kappa, xp, x, v, with_acc))


def end_acceleration(prob):
    """Whether each agent's window N has the a_N term (every case but 4): ``agents_in``'s flag."""
    return prob.agents_in(1, 2, 3)


def end_kinetic(prob, Xp, X, V):
    """Window N's kinetic terms: the agents' shares (``agent_end``)."""
    M, h = prob.manifold, prob.h
    acc = end_acceleration(prob)
    kin = jax.vmap(lambda a, b, v, f: agent_end(M, h, prob.kappa, a, b, v, f), in_axes=(0, 0, 0, flag_axis(acc)))(
        Xp, X, V, acc
    )
    return jnp.sum(kin)


def end_window(prob, Xp, X, V, pairs=None):
    """Window N: the agents' shares + w_N V(X_N, T)."""
    return end_kinetic(prob, Xp, X, V) + 0.5 * prob.h * node_potential(prob, X, pairs, t=prob.horizon)


def has_potential(prob) -> bool:
    """Whether V is not identically zero (obstacles, a collision between agents, a user V)."""
    return bool(prob.obstacles) or prob.potential is not None or (prob.collision is not None and prob.n_agents > 1)


def trapezoid_weights(prob, dtype):
    """w_0 = w_N = h / 2, w_k = h: (N + 1,)."""
    N = prob.steps
    return jnp.concatenate([jnp.full(1, 0.5), jnp.ones(N - 1), jnp.full(1, 0.5)]).astype(dtype) * prob.h


def agent_kinetic(prob, x0, v0, p, v, with_acc):
    """One agent's kinetic terms (its nodes p (N + 1, *ps), start x0, v0, end velocity v):
    windows 1 … N − 1, a_0 and window N's (``with_acc``: its flag of ``end_acceleration``)."""
    M, h, N, kappa = prob.manifold, prob.h, prob.steps, prob.kappa
    windows = jax.vmap(lambda a, b, c: agent_window(M, h, kappa, a, b, c))(p[: N - 1], p[1:N], p[2:])
    ends = agent_start(M, h, x0, v0, p[1]) + agent_end(M, h, kappa, p[N - 1], p[N], v, with_acc)
    return jnp.sum(windows) + ends


def kinetic(prob, path, v_end):
    """Σ_i of every agent's kinetic terms (``agent_kinetic``)."""
    acc = end_acceleration(prob)
    per = jax.vmap(lambda *a: agent_kinetic(prob, *a), in_axes=(0, 0, 0, 0, flag_axis(acc)))(
        prob.start, prob.start_velocity, path, v_end, acc
    )
    return jnp.sum(per)


def energy_of_path(prob, path, v_end, nb=None, collisions=True):
    """J_h for a path (n, N + 1, *ps) and end velocities (n, *ps).

    ``nb``: None (every agent pair at every node) or ``rvplan.neighbors.Neighbors`` of this
    path holding every pair within the collision's cutoff. ``collisions=False``: J_h without
    the pair terms.

    The kinetic terms and the trapezoid sum of V over the nodes are each one vmapped
    expression (V at the fixed start X_0 included, from ``prob.start``), so that every
    program holding J_h or its derivatives holds V's code once.
    """
    J = kinetic(prob, path, v_end)
    if not has_potential(prob):
        return J
    return J + potential_sum(prob, path, nb, collisions)


def _trapezoid_nodes(prob, path):
    """A path's nodes (N + 1, n, *ps) with the fixed start X_0 from ``prob.start``, their
    trapezoid weights and their times (``node_times``)."""
    nodes = jnp.concatenate([prob.start[None], jnp.moveaxis(path, 1, 0)[1:]])
    return nodes, trapezoid_weights(prob, path.dtype), node_times(prob, path.dtype)


def potential_sum(prob, path, nb=None, collisions=True):
    """The trapezoid sum Σ_k w_k V(x_{·,k}, t_k) of J_h over a path's nodes (V at the fixed
    start X_0 from ``prob.start``), one vmapped expression; ``nb`` and ``collisions`` as
    ``energy_of_path``'s."""
    nodes, w, times = _trapezoid_nodes(prob, path)
    if nb is None:
        V = jax.vmap(lambda X, t: node_potential(prob, X, collisions=collisions, t=t))(nodes, times)
    else:
        V = jax.vmap(lambda X, q, v, t: node_potential(prob, X, (q, v), collisions, t))(nodes, nb.nbr, nb.valid, times)
    return jnp.sum(w * V)


def node_gaps(prob, X, t=None):
    """One node's clearances (an (o, n) array for each of ``obstacle_groups``) and its pairs'
    squared distances (P,) (the pairs i < j; None without pairs): its V is a function of
    them (``gaps_value``), and the Newton Hessian reuses them (``tangent._potential_derivatives``)."""
    M = prob.manifold
    clear = tuple(
        jax.vmap(lambda ob: jax.vmap(lambda x: ob.at(M, t).clearance(M, x))(X))(group)
        for group in obstacle_groups(prob.obstacles)
    )
    col, n = prob.collision, X.shape[0]
    if col is None or n < 2:
        return clear, None
    i, j = np.triu_indices(n, 1)
    return clear, jax.vmap(lambda a, b: col.sqdist(M, a, b))(X[i], X[j])


def gaps_value(prob, gaps):
    """V (no user V) at one node from its ``node_gaps``: ``node_potential``'s to rounding."""
    clear, sq = gaps
    groups = obstacle_groups(prob.obstacles)
    V = sum(jnp.sum(jax.vmap(lambda ob, c: ob.of_clearance(c))(g, c)) for g, c in zip(groups, clear))
    if sq is not None:
        V = V + jnp.sum(prob.collision.of_gap(prob.collision.gap_of_sqdist(sq)))
    return V


def potential_sum_and_gaps(prob, path):
    """``potential_sum`` (all pairs, no user V) through every node's ``node_gaps``, and those
    (node axis first): the Newton trials' J_h hands them to the Hessian at the same nodes."""
    nodes, w, times = _trapezoid_nodes(prob, path)
    gaps = jax.vmap(lambda X, t: node_gaps(prob, X, t))(nodes, times)
    return jnp.sum(w * jax.vmap(lambda q: gaps_value(prob, q))(gaps)), gaps


def energy(prob, path, end_velocity=None):
    """J_h of DESIGN.md §2 for any path shaped like ``sol.path``.

    Args:
      prob: the ``Problem``.
      path: (n_agents, steps + 1, *point_shape); its first node must be the start.
      end_velocity: (n_agents, *point_shape), the free end velocities in cases 1 and 3
        (ignored in cases 2, where the given one is used, and 4).

    Returns:
      The scalar J_h (+∞ where a node is infeasible).
    """
    path = check_path(prob, path)
    free = prob.agents_in(1, 3)
    if free is not False:
        if end_velocity is None:
            cases = " and ".join(str(c) for c in sorted({c for c in prob.cases if c in (1, 3)}))
            raise ValueError(f"end_velocity: case {cases} leaves the end velocity free; pass it")
        if isinstance(end_velocity, (tuple, list)) and isinstance(prob.space, Product):
            end_velocity = prob.manifold.product.pack(end_velocity)
        given = jnp.asarray(end_velocity)
        if given.shape != prob.start.shape:
            raise ValueError(f"end_velocity: expected shape {prob.start.shape}, got {given.shape}")
    return _energy_program(prob, path, end_velocity_of(prob, given if free is not False else None))


@program(once=True)
def _energy_program(prob, path, end_velocity):
    """``energy_of_path`` as one compiled program (cached per problem structure): run op by op
    it took 6.7 s on its first call and 126 ms on every later one (the paper's example at N =
    64: hundreds of small operations, each dispatched, the first time each compiled)."""
    return energy_of_path(prob, path, end_velocity)


def end_velocity_of(prob, free):
    """The end velocities (n, *ps): ``free`` for the agents whose v_N is an unknown (cases 1,
    3), the given one in case 2 and zero in case 4 (not used there)."""
    zero = lambda: jnp.zeros_like(prob.end_velocity)  # noqa: E731
    fixed = pick(prob.agents_in(2), lambda: prob.end_velocity, zero)
    return pick(prob.agents_in(1, 3), lambda: free, lambda: fixed)


__all__ = ["energy", "energy_of_path", "node_potential"]
