"""Trust-region Newton–CG for many agents (neighbour lists, per-agent banded preconditioner).

With n agents the banded Newton of ``newton.py`` factors (n·m)-sized blocks at every node:
O(N (n m)³) work, hopeless for hundreds of agents. Here the Newton system is solved
inexactly by conjugate gradients (Steihaug–Toint) inside a trust region:

* Hessian-vector products are exact. Everything but the collision term is a sum over agents
  (without a user potential): each agent's gradient and banded Hessian are formed once per
  iteration as the banded Newton forms them (``agent_systems``: the one-agent problem's
  ``tangent.gradient_and_hessian``, written-out derivatives on the built-in spaces), and a CG
  step multiplies by them band by band (the 128 dense rings: the program 12,187 -> 11,606
  StableHLO ops, 1,023 -> 873 kernels, compile 7.6 -> 6.1 s, solve 0.69 -> 0.62 s, against
  ``jax.linearize`` of the pulled-back gradient, which a user potential still uses). The
  collision term is summed over neighbour lists (``rvplan.neighbors``; exact when the
  collision has a cutoff, since pairs beyond it contribute nothing) and written out pair by
  pair once per iteration (``pair_terms``: each
  listed pair's gradient and 2m × 2m Hessian in its nodes' tangent coordinates, closed-form
  distance derivatives on the built-in spaces), so that a CG step multiplies by it with a
  gather and a scatter over the slots (``pair_product``): O(N n · capacity) either way, but
  a linear pass through the pair potential's autodiff graph was 7× the work (measured on
  128 dense agents with 32 slots: 44 ms per product against 6.3 ms).
* The preconditioner is block-diagonal over agents: each agent's own block-banded part of
  the Hessian, factored by the banded Cholesky of ``linalg`` (vmapped over agents, an
  m-sized band; written-out factors, ``_WRITTEN_OUT``), shifted by a multiple of its mean
  diagonal where it is not numerically positive definite (``factor_agents``). Its bands are
  the exact ones ``agent_systems`` forms for the products (acceleration and velocity
  windows, start and end, obstacles) plus the diagonal blocks of the agent's pair terms by
  their Gauss–Newton parts G'' ∇s ∇sᵀ (``own_blocks``: the exact pair blocks, with a
  repulsive barrier's indefinite G' ∇²s, took 152 iterations against 21 on the 128 dense
  rings). Against the Gauss–Newton bands of every term (``agent_bands``, still used with a
  user potential, where there are no ``agent_systems``) the program is ~18 % smaller (the
  128 rings: 10,455 -> 8,551 StableHLO ops, 790 -> 649 kernels) at about the same
  iterations. It removes the O(N⁴) conditioning of J_h, leaving CG to resolve the coupling
  between agents; the Hessian-vector products themselves are exact.
* Steihaug's truncated PCG measures the trust region in the preconditioner's norm, stops at
  negative curvature or on the boundary, and otherwise at the forcing tolerance
  η = min(0.1, √(‖g‖ / ‖g₀‖)) (superlinear). The radius follows the ratio ρ of actual to
  predicted decrease; a trial whose nodes or segments are infeasible (the certificate's
  dense points: obstacles, and listed pairs, ``clearance.listed_segments_clear``) has J = +∞ and
  is rejected.
* Neighbour lists are built at every trial (so its J_h is exact) with the solver's reach
  (``neighbors.solver_reach``); a trial where an agent has more partners than slots is
  rejected (its J_h would be incomplete) and the radius shrunk, up to ``OVERFLOW_REJECTS``
  such trials since the last accepted step; after those, or at the start, the loop stops
  with status OVERFLOW and the driver (``rvplan.solve``) grows the capacity and resumes from
  the last accepted iterate, the radius shrunk as for a rejection: no pair is ever dropped.

The loop is ``driver.run``'s (one ``lax.while_loop``); status codes are ``status.py``'s.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .. import _pytree
from .. import neighbors as nbm
from ..clearance import listed_segments_clear, obstacles_clear
from ..energy import agent_end_terms, agent_start_terms, agent_window_terms, end_acceleration, energy_of_path
from ..manifolds._numerics import put
from ..manifolds.base import LOWER
from ..potentials import obstacle_groups
from ..problem import flag_axis, interior_times
from . import driver
from . import tangent as tg
from .linalg import banded_factor, banded_factor_solve, banded_matvec
from .status import AT_FLOOR, NON_FINITE, OVERFLOW, RUNNING

#: consecutive rejected trials after which the solve reports "step failed"
MAX_REJECTS = 40
#: a collapsed trust radius is the rounding floor, not a failure, where the gradient measure is
#: below this many times eps (1 + max |x|) / h⁴, its rounding noise's order (the sphere example
#: at N = 4,096: 1.1e-3 to 2.1e-3 at the floor, eps / h⁴ = 2.4e-4, the bound 9.8e-3); not scaled
#: by J_h, which grows with the agents while a node's noise does not
FLOOR_NOISE = 20.0
#: trials whose neighbour lists overflow that are rejected (the radius shrunk, as for an
#: infeasible trial) since the last accepted step before the solve resumes with more capacity
#: (``_step``: why)
OVERFLOW_REJECTS = 2
_SHIFTS = (0.0, 1e-8, 1e-6, 1e-4, 1e-2, 1e-1, 1.0, 10.0, 100.0)
#: the preconditioner's factors by written-out arithmetic (``factor_agents``); False: LAPACK's
_WRITTEN_OUT = True
#: a Newton–CG history row: the energy after the trial, the gradient measure before it, the
#: accepted step's length (0: rejected), CG steps, the radius it ran in, the ratio ρ of actual
#: to predicted decrease (−∞: the trial was infeasible), whether CG stopped on the boundary
#: and why an infeasible trial was (``trial_energy``: 1 a node, 2 an obstacle between nodes,
#: 3 a pair between nodes; 0 feasible)
HISTORY_COLUMNS = 8
#: a trial rejected at an iterate leaves the Newton system formed there for the next turn
#: (``Linear``); False forms it again every turn (read when a program is traced; for the test
#: that both give the same iterates)
KEEP_SYSTEM = True
#: pair slots ``pair_terms`` differentiates in one vectorised batch (``_node_batch``, ``neighbors.per_loop_step``)
PAIR_SLOTS_AT_ONCE = 1 << 18


def uses_lists(prob) -> bool:
    return prob.collision is not None and prob.n_agents > 1


def neighbour_lists(prob, path, capacity):
    """The solver's lists at ``path`` (None without a collision term)."""
    if not uses_lists(prob):
        return None
    return nbm.build(prob.manifold, prob.collision, path, nbm.solver_reach(prob, path), capacity)


def energy(prob, it: tg.Iterate, nb):
    return energy_of_path(prob, it.path, it.v_end, nb)


def trial_energy(prob, it: tg.Iterate, nb, segments=True):
    """(J_h, +∞ unless clear of obstacles and of the listed pairs along every segment;
    why not: 0 clear, 1 infeasible at a node, 2 an obstacle between nodes, 3 a pair between
    nodes). ``segments`` (a traced bool): False skips the segment tests (the start, which
    ``rvplan.starts`` checked)."""
    J = energy(prob, it, nb)
    finite = jnp.isfinite(J)

    def tests():  # only for a trial feasible at its nodes
        pairs = jnp.asarray(True) if nb is None else listed_segments_clear(prob, it.path, nb)
        return obstacles_clear(prob, it.path), pairs

    def skipped():
        return jnp.asarray(True), jnp.asarray(True)

    # nested, so that the first turn (``segments`` False) skips the tests whatever J_h is
    obstacles, pairs = jax.lax.cond(segments, lambda: jax.lax.cond(finite, tests, skipped), skipped)
    why = jnp.where(~finite, 1, jnp.where(~obstacles, 2, jnp.where(~pairs, 3, 0)))
    return jnp.where(finite & obstacles & pairs, J, jnp.inf), why


# -- the per-agent preconditioner ---------------------------------------------------------


def _agent_end_terms_z(prob, z, xp, xN, v, Bp, Bs, S, flags):
    """One agent's share of window N as weighted squares (``energy.agent_end_terms``) in the
    coordinates z (3, m) of x_{N−1}, x_N, v_N; ``flags``: the agent's (node free, velocity
    free, velocity given, a_N term) (``tangent.end_flags``, ``energy.end_acceleration``)."""
    M = prob.manifold
    on_set, free, given, acc = flags
    Xp = M.retraction(xp, jnp.tensordot(z[0], Bp, axes=1))
    XN = tg.agent_end_node(prob, S, xN, Bs, z[1], on_set)
    V = tg.agent_end_velocity(prob, S, XN, v, Bs, z[2], (free, given))
    return agent_end_terms(M, prob.h, prob.kappa, Xp, XN, V, acc)


def gauss_newton(M, x, B, terms_of_z, z):
    """Gauss–Newton Hessian Σ w Jᵀ J at z of Σ ½ w ‖v(z)‖², v ∈ T_x M (``terms_of_z`` gives
    the terms ((w, v), …)); J: the Jacobian of v's coordinates in the orthonormal basis B
    of T_x M. Positive semidefinite, shaped (*z.shape, *z.shape), forward mode only."""

    def vectors(zz):
        terms = terms_of_z(zz)
        return tuple(v for _, v in terms), tuple(w for w, _ in terms)

    jacs, weights = jax.jacfwd(vectors, has_aux=True)(z)
    q, nz = z.size, z.ndim
    H = jnp.zeros((q, q), z.dtype)
    for w, J in zip(weights, jacs):
        cols = jnp.moveaxis(J.reshape(J.shape[: J.ndim - nz] + (q,)), -1, 0)  # (q, *ps)
        C = jax.vmap(lambda b: jax.vmap(lambda u: M.inner(x, b, u))(cols))(B)  # (m, q) coordinates
        H = H + w * (C.T @ C)
    return H.reshape(z.shape + z.shape)


def barrier_gauss_newton(potential_of_gap, gap_of_z, z):
    """(G''(s), ∇s) at z for a barrier V = G(s(z)): its Gauss–Newton part is G'' ∇s ∇sᵀ.

    G'' ≥ 0 for rvplan's barriers (convex in the gap, their C² cut-offs too); the dropped
    G'(s) ∇²s is small near contact, where the barrier's stiffness is. Zero where s ≤ 0.
    """
    s, g = jax.value_and_grad(gap_of_z)(z)
    apart = s > 0
    G2 = jax.grad(jax.grad(potential_of_gap))(jnp.where(apart, s, 1.0))
    return jnp.where(apart & jnp.isfinite(G2), G2, 0.0), g


def agent_bands(prob, it: tg.Iterate, fr: tg.Frame, pair_diag=None):
    """Each agent's own block-pentadiagonal Hessian: (diag, sub1, sub2), each (n, K, m, m).

    The kinetic terms (accelerations, velocity term, start and end) enter by their
    Gauss–Newton blocks: the part they drop, Σ w ⟨v, ∇²v⟩, is O(h²) relative to the kept
    one (the residuals are accelerations of size O(1), their derivatives O(1/h²)), and a
    forward-mode Jacobian is a much smaller program than a second derivative. Obstacles and
    the agent's own blocks of its pair terms, barriers V = G(s) of a gap s, enter by their
    Gauss–Newton parts G''(s) ∇s ∇sᵀ (``barrier_gauss_newton``: first derivatives of the
    gap only; the pairs' come as ``pair_diag`` (N, n, m, m), nodes 1 … N, from
    ``pair_terms``). Every block is positive semidefinite; ``factor_agents`` still shifts a
    band that is numerically singular. The preconditioner's bands where a user potential
    leaves no exact ones (``agent_systems``; otherwise ``own_blocks``).
    """
    M, h = prob.manifold, prob.h
    n, N, m = prob.n_agents, prob.steps, M.dim
    dtype = it.path.dtype
    xs, bs, free, on_set = tg.window_data(prob, it, fr)

    def agent(xs_a, bs_a, free_a, on_a, end_set, b_end):
        def one(x, B, fr_, on):
            def terms(z):
                X = tg.agent_window_points(prob, z, x, B, fr_, on, end_set, b_end)
                return agent_window_terms(M, h, prob.kappa, *X)

            return gauss_newton(M, x[1], B[1], terms, jnp.zeros((3, m), dtype))

        return jax.vmap(one)(xs_a, bs_a, free_a, on_a)

    axes = (*tg.window_axes(prob), 0, 0)
    H_a = jax.vmap(agent, in_axes=axes)(xs, bs, free, on_set, prob.end_set, fr.end)  # (n, N − 1, 3, m, 3, m)
    H_w = {ij: H_a[:, :, ij[0], :, ij[1], :] for ij in LOWER}
    nodes = jnp.moveaxis(it.path, 1, 0)

    # potentials at the interior nodes 1 … N − 1: obstacles, and the own blocks of pair terms
    pot = jnp.zeros((N - 1, n, m, m), dtype)
    if prob.obstacles:

        def obs(x, B, t):
            H = jnp.zeros((m, m), dtype)
            for group in obstacle_groups(prob.obstacles):

                def one(ob):
                    ob = ob.at(M, t)
                    c = lambda z: ob.clearance(M, M.retraction(x, jnp.tensordot(z, B, axes=1)))  # noqa: E731
                    G2, g = barrier_gauss_newton(ob.of_clearance, c, jnp.zeros(m, dtype))
                    return G2 * jnp.outer(g, g)

                H = H + h * jnp.sum(jax.vmap(one)(group), axis=0)
            return H

        times = interior_times(prob, dtype)
        at_node = lambda X, B, t: jax.vmap(lambda x, b: obs(x, b, t))(X, B)  # noqa: E731
        pot = pot + jax.vmap(at_node)(nodes[1:N], fr.nodes[1:N], times)
    H_w[1, 1] = H_w[1, 1] + jnp.moveaxis(pot, 0, 1)

    # the start term a_0 (node 1 only)
    def start(x0, B0, v0, x1, B1):
        def terms(z):
            return agent_start_terms(M, h, x0, v0, M.retraction(x1, jnp.tensordot(z, B1, axes=1)))

        return gauss_newton(M, x0, B0, terms, jnp.zeros(m, dtype))

    H_s = jax.vmap(start)(prob.start, fr.nodes[0], prob.start_velocity, nodes[1], fr.nodes[1])
    H_w[1, 1] = put(H_w[1, 1], (slice(None), 0), H_s, add=True)

    # window N, each agent's share (its terms are tangent vectors at the moving end node; their
    # coordinates are taken in the basis at the current end node)
    flags, flag_axes = tg.end_flags(prob)
    acc = end_acceleration(prob)
    flags, flag_axes = (*flags, acc), (*flag_axes, flag_axis(acc))

    def end(xp, xN, v, Bp, BN, bs_, S, fl):
        def terms(z):
            return _agent_end_terms_z(prob, z, xp, xN, v, Bp, bs_, S, fl)

        return gauss_newton(M, xN, BN, terms, jnp.zeros((3, m), dtype))

    H_e = jax.vmap(end, in_axes=(0, 0, 0, 0, 0, 0, 0, flag_axes))(
        nodes[N - 1], nodes[N], it.v_end, fr.nodes[N - 1], fr.nodes[N], fr.end, prob.end_set, flags
    )  # (n, 3, m, 3, m)
    H_all = {ij: jnp.concatenate([H, H_e[:, None, ij[0], :, ij[1], :]], axis=1) for ij, H in H_w.items()}

    def place(blocks, before, after):
        return jnp.pad(blocks, [(0, 0), (before, after), (0, 0), (0, 0)])

    diag = sum(place(H_all[i, i], i, 2 - i) for i in range(3))[:, 1:]
    sub1 = (place(H_all[1, 0], 1, 1) + place(H_all[2, 1], 2, 0))[:, 1:]
    sub2 = place(H_all[2, 0], 2, 0)[:, 1:]
    sub2 = put(sub2, (slice(None), slice(None, 2)), 0.0)
    sub1 = put(sub1, (slice(None), slice(None, 1)), 0.0)
    used = _used(prob, fr, dtype)  # (K, n, m)
    if pair_diag is not None:  # (N, n, m, m): nodes 1 … N, blocks 0 … N − 1
        mask = used[:N, :, :, None] * used[:N, :, None, :]
        diag = put(diag, (slice(None), slice(None, N)), jnp.moveaxis(pair_diag * mask, 0, 1), add=True)
    diag = diag + jax.vmap(jax.vmap(jnp.diag))(jnp.moveaxis(1.0 - used, 1, 0))
    return diag, sub1, sub2


# -- the collision term, differentiated pair by pair -----------------------------------------


class PairTerms(NamedTuple):
    """The listed pairs' collision terms' derivatives in the tangent coordinates of nodes
    1 … N (blocks 0 … N − 1 of the unknowns), written out once per iteration."""

    grad: jax.Array  # (N, n, m)
    diag: jax.Array  # (N, n, m, m): each agent's own block, summed over its pairs
    gauss_newton: jax.Array  # (N, n, m, m): the same from G''(s) ∇s ∇sᵀ only (for the preconditioner)
    off: jax.Array  # (m, m, N, n, capacity): entry [a, b] of block (i, j) of slot (i, s), j = nbr[i, s]; 0 if unused
    nbr: jax.Array  # (N, n, capacity)


def _node_pairs(prob, X, P, nbr, valid, w, derivatives):
    """One node's ``PairTerms`` rows. ``derivatives(x, px, y, py)``: the gap's gradient (2, m)
    and Hessian (2, m, 2, m) in the pair's coordinates, px, py the agents' frame data (a
    pytree per agent; ``P`` stacked over agents)."""

    def pair(x, px, y, py, ok):
        gs, Hs = derivatives(x, px, y, py)
        s = jnp.where(ok, prob.collision.gap(prob.manifold, x, y), 1.0)  # an unused slot holds the agent itself
        _, G1, G2 = prob.collision.barrier_derivatives(s)
        g1, g2 = w * G1, w * G2
        gn = g2 * gs[:, :, None, None] * gs[None, None]  # (2, m, 2, m)
        H = gn + g1 * Hs
        keep = lambda a: jnp.where(ok, a, 0.0)  # noqa: E731
        return tuple(map(keep, (g1 * gs[0], g1 * gs[1], H[0, :, 0], H[1, :, 1], H[0, :, 1], gn[0, :, 0], gn[1, :, 1])))

    Pj = jax.tree.map(lambda a: a[nbr], P)
    rows = jax.vmap(lambda x, px, ys, pys, ok: jax.vmap(lambda y, py, o: pair(x, px, y, py, o))(ys, pys, ok))
    gi, gj, Hii, Hjj, Hij, Gii, Gjj = rows(X, P, X[nbr], Pj, valid)
    flat = nbr.reshape(-1)

    def both(own, other):  # Σ over an agent's own slots + what its partners' slots give it
        back = other.reshape(flat.shape + own.shape[2:])
        return jnp.sum(own, axis=1) + jnp.zeros_like(own[:, 0]).at[flat].add(back)

    return both(gi, gj), both(Hii, Hjj), both(Gii, Gjj), Hij


def _node_batch(nb):
    """Nodes whose pair slots are processed together: about 2¹⁸ slots at a time (whole
    stacks of every slot at once run from memory, node by node pays a loop step per node)."""
    return nbm.per_loop_step(nb.nbr.shape[0], nb.nbr.shape[1] * nb.nbr.shape[2], PAIR_SLOTS_AT_ONCE)


def pair_terms(prob, it: tg.Iterate, fr: tg.Frame, nb) -> PairTerms:
    """The collision term's gradient and Hessian from the lists ``nb``, pair by pair.

    Each listed pair's V(s) of its gap s is differentiated in the 2m coordinates of its two
    nodes (∇V = G'(s) ∇s, ∇²V = G''(s) ∇s ∇sᵀ + G'(s) ∇²s; nodes on the retraction, the end
    node on S in cases 3 and 4, as ``tangent.retract`` places them): exact, and with the
    blocks at hand a Hessian-vector product is two small gathers and a scatter per CG step
    instead of a linear pass through the pair potential's autodiff graph (its gathers and
    scatters over every slot).
    """
    M, h, N = prob.manifold, prob.h, prob.steps
    nodes = jnp.moveaxis(it.path, 1, 0)

    def interior(x, bx, y, by):  # on the retraction: closed forms for the built-in spaces
        return prob.collision.gap_derivatives(M, x, bx, y, by)

    inner = jax.lax.map(
        lambda a: _node_pairs(prob, *a, h, interior),
        (nodes[1:N], fr.nodes[1:N], nb.nbr[1:N], nb.valid[1:N]),
        batch_size=_node_batch(nb),
    )
    free = prob.agents_in(3, 4)
    if free is not False:  # the end node, free on S (autodiff); in cases 1 and 2 it is no unknown
        flags = None if free is True else jnp.asarray(free)  # each agent's, where the cases are mixed

        def on_set(x, px, y, py):
            def gap(z):
                fx, fy = (True, True) if flags is None else (px[2], py[2])
                a = tg.agent_end_node(prob, px[0], x, px[1], z[0], fx)
                return prob.collision.gap(M, a, tg.agent_end_node(prob, py[0], y, py[1], z[1], fy))

            return tg.grad_and_hessian(gap, jnp.zeros((2, M.dim), x.dtype))

        P = (prob.end_set, fr.end, flags)
        last = _node_pairs(prob, nodes[N], P, nb.nbr[N], nb.valid[N], 0.5 * h, on_set)
    else:
        last = jax.tree.map(lambda a: jnp.zeros_like(a[0]), inner)
    g, D, G, O = (jnp.concatenate([a, b[None]]) for a, b in zip(inner, last))
    return PairTerms(g, D, G, jnp.moveaxis(O, (3, 4), (0, 1)), nb.nbr[1:])


def agent_systems(prob, it: tg.Iterate, fr: tg.Frame):
    """The gradient (K, n, m) and per-agent banded Hessians ((n, K, m, m) × 3) of J_h without
    its pair terms and without a user potential (which would couple the agents): each agent's
    share is the banded Newton's system (``tangent.gradient_and_hessian``) of the one-agent
    problem with its data, the obstacles and no collision, vmapped over agents. Where the
    agents' cases differ, each one's problem carries its case as arrays (``case_flags``), so
    that one program serves them all."""
    mixed = prob.case is None
    onehot = jnp.asarray(np.eye(4, dtype=bool)[np.array(prob.cases) - 1]) if mixed else None

    def one(start, v0, end, v_end, end_set, path, v_it, B_nodes, B_end, case):
        first = lambda x: jax.tree.map(lambda a: a[None], x)  # noqa: E731
        sub = prob.replace(
            start=start[None], start_velocity=v0[None], end=end[None], end_velocity=v_end[None],
            end_set=first(end_set), collision=None,
        )  # fmt: skip
        if mixed:
            sub = _pytree.replace(sub, cases=(None,), case_flags=case[None])
        g, bands, _ = tg.gradient_and_hessian(
            sub, tg.Iterate(path[None], v_it[None]), tg.Frame(B_nodes[:, None], B_end[None])
        )
        return g, bands

    g, bands = jax.vmap(one, in_axes=(0, 0, 0, 0, 0, 0, 0, 1, 0, 0 if mixed else None))(
        prob.start, prob.start_velocity, prob.end, prob.end_velocity, prob.end_set, it.path, it.v_end, fr.nodes, fr.end,
        onehot,
    )  # fmt: skip
    return jnp.moveaxis(g, 0, 1), bands


def pair_product(pt: PairTerms, v):
    """The collision term's Hessian times v (K, n, m) (zero on the end-velocity block).

    Component by component over the slots of every node at once (flat indices into the
    (N · n) rows: gathers and scatters of scalars, products of (N, n, capacity) planes): in a
    compiled loop 38.6 ms a product for 1,024 rings with 40 slots (1.6 ms for 128 with 16),
    against 113 ms (5.1 ms) for the same sums over (n, capacity, m, m) blocks node by node."""
    N, n, m = pt.grad.shape
    u = v[:N]
    rows = (pt.nbr + n * jnp.arange(N, dtype=pt.nbr.dtype)[:, None, None]).reshape(-1)  # slot → row of j
    at_j = [u[..., b].reshape(-1)[rows].reshape(pt.nbr.shape) for b in range(m)]  # u_j, component b
    out = []
    for a in range(m):
        own = sum(pt.diag[..., a, b] * u[..., b] for b in range(m))
        partners = jnp.sum(sum(pt.off[a, b] * at_j[b] for b in range(m)), axis=-1)
        # (O_{ij}ᵀ u_i)_a = Σ_b O_{ij}[b, a] u_i[b], added into row j
        back = sum(pt.off[b, a] * u[..., b, None] for b in range(m)).reshape(-1)
        out.append(own + partners + jnp.zeros(N * n, u.dtype).at[rows].add(back).reshape(N, n))
    return jnp.concatenate([jnp.stack(out, axis=-1), jnp.zeros_like(v[N:])])


def _used(prob, fr, dtype):
    n, N, m = prob.n_agents, prob.steps, prob.manifold.dim
    return tg.used_mask(prob, fr, dtype).reshape(N + 1, n, m)


def own_blocks(bands, pair_diag, used):
    """The preconditioner's bands (diag, sub1, sub2), each (n, K, m, m): each agent's exact
    bands (``agent_systems``) plus the Gauss–Newton diagonal blocks of its pair terms
    (``pair_diag`` (N, n, m, m), nodes 1 … N, or None), restricted to the unknowns (identity
    on the fixed coordinates). Not positive definite in general (the exact kinetic and
    obstacle curvature away from a minimum): ``factor_agents`` shifts where it is not."""
    diag, sub1, sub2 = bands  # (n, K, m, m)
    U = jnp.moveaxis(used, 1, 0)  # (n, K, m)
    N = diag.shape[1] - 1
    if pair_diag is not None:
        diag = put(diag, (slice(None), slice(None, N)), jnp.moveaxis(pair_diag, 0, 1), add=True)

    def mask(a, lag):
        prev = jnp.pad(U, [(0, 0), (lag, 0), (0, 0)])[:, : U.shape[1]]
        return a * U[..., :, None] * prev[..., None, :]

    diag = mask(diag, 0) + jax.vmap(jax.vmap(jnp.diag))(1.0 - U)
    return diag, mask(sub1, 1), mask(sub2, 2)


def factor_agents(bands):
    """Per-agent banded Cholesky, each with the smallest shift (× its mean |diagonal|) in
    ``_SHIFTS`` that makes it positive definite, by written-out arithmetic (``linalg``'s
    ``written_out``: the inverse factors W = L⁻¹ of the super-blocks, products written out;
    128 agents, 65 nodes of S²: factorisation 2.2 -> 0.8 ms, a solve 1.17 -> 0.26 ms against
    LAPACK's factors and triangular solves, batched over the agents). Returns
    ``((F, C), bands)``: the factors of every agent and the shifted bands they factorise (P,
    for ``_apply_P``)."""
    diag, sub1, sub2 = bands
    m = diag.shape[-1]

    def one(d, s1, s2):
        scale = jnp.maximum(jnp.mean(jnp.abs(jnp.diagonal(d, axis1=1, axis2=2))), 1e-300)
        eye = jnp.eye(m, dtype=d.dtype)
        shifts = jnp.asarray(_SHIFTS, d.dtype) * scale

        def attempt(k):
            return banded_factor(d + shifts[k] * eye, s1, s2, written_out=_WRITTEN_OUT)

        # one traced factorisation: the loop starts before the first shift
        L0, C0, _ = jax.eval_shape(attempt, 0)
        init = (jnp.asarray(-1), jnp.zeros(L0.shape, L0.dtype), jnp.zeros(C0.shape, C0.dtype), jnp.asarray(False))

        def cond(c):
            return ~c[3] & (c[0] < len(_SHIFTS) - 1)

        def body(c):
            k = c[0] + 1
            L, C, ok = attempt(k)
            return k, L, C, ok

        k, L, C, _ = jax.lax.while_loop(cond, body, init)
        return (L, C), (d + shifts[k] * eye, s1, s2)

    return jax.vmap(one)(diag, sub1, sub2)


def precondition(factors, r):
    """P⁻¹ r for r (K, n, m): one banded solve per agent."""
    (L, C), _ = factors
    x = jax.vmap(lambda f, c, rr: banded_factor_solve(f, c, rr, written_out=_WRITTEN_OUT))(L, C, jnp.moveaxis(r, 1, 0))
    return jnp.moveaxis(x, 0, 1)


# -- Steihaug–Toint truncated PCG ---------------------------------------------------------


def _dot(a, b):
    return jnp.sum(a * b)


def steihaug(g, hvp, prec, delta, eta, max_cg):
    """Approximate argmin gᵀp + ½pᵀHp over ‖p‖_P ≤ Δ. Returns (p, Hp, CG steps, on boundary)."""
    z = prec(g)
    rz = _dot(g, z)
    target = eta * jnp.sqrt(jnp.maximum(rz, 0.0))
    zero = jnp.zeros_like(g)
    # p, Hp, r, d, rz, pPp, pPd, dPd, k, done, boundary
    init = (zero, zero, g, -z, rz, jnp.zeros_like(rz), jnp.zeros_like(rz), rz, jnp.asarray(0), rz <= 0, False)

    def cond(c):
        return ~c[9] & (c[8] < max_cg)

    def body(c):
        p, Hp, r, d, rz, pPp, pPd, dPd, k, _, _ = c
        Hd = hvp(d)
        kap = _dot(d, Hd)
        alpha = rz / jnp.where(kap > 0, kap, 1.0)
        pPp_new = pPp + 2.0 * alpha * pPd + alpha**2 * dPd
        edge = (kap <= 0) | (pPp_new >= delta**2)
        tau = (-pPd + jnp.sqrt(jnp.maximum(pPd**2 + dPd * (delta**2 - pPp), 0.0))) / jnp.maximum(dPd, 1e-300)
        step = jnp.where(edge, tau, alpha)
        p_new, Hp_new = p + step * d, Hp + step * Hd
        r_new = r + alpha * Hd
        z_new = prec(r_new)
        rz_new = _dot(r_new, z_new)
        small = jnp.sqrt(jnp.maximum(rz_new, 0.0)) <= target
        beta = rz_new / jnp.where(rz > 0, rz, 1.0)
        d_new = -z_new + beta * d
        pPd_new = beta * (pPd + alpha * dPd)
        dPd_new = rz_new + beta**2 * dPd
        keep = lambda a, b: jnp.where(edge, a, b)  # noqa: E731
        return (
            p_new,
            Hp_new,
            keep(r, r_new),
            keep(d, d_new),
            keep(rz, rz_new),
            keep(pPp, pPp_new),
            keep(pPd, pPd_new),
            keep(dPd, dPd_new),
            k + 1,
            edge | small,
            edge,
        )

    p, Hp, *_, k, _, boundary = jax.lax.while_loop(cond, body, init)
    return p, Hp, k, boundary


# -- the trust-region loop ----------------------------------------------------------------


class State(NamedTuple):
    it: tg.Iterate
    energy: jax.Array
    nb: object  # Neighbors at ``it`` (None without collisions)
    grad: jax.Array  # (K, n, m)
    gnorm: jax.Array
    delta: jax.Array  # trust-region radius (preconditioner norm); ≤ 0: set at the first iteration
    iteration: jax.Array
    status: jax.Array
    history: jax.Array  # (max_iter + 1, HISTORY_COLUMNS): see ``HISTORY_COLUMNS``
    blocked: jax.Array
    rejects: jax.Array
    cg_total: jax.Array
    need: jax.Array  # the largest partner count seen (for growing the capacity)
    overflows: jax.Array  # trials rejected for overflowing lists since the last accepted step
    g0: jax.Array  # ‖g‖_{P⁻¹} at the first iteration (forcing sequence)
    first: jax.Array  # before the first turn (which evaluates the start: ``_step``)
    lin: object  # the Newton system at ``it`` (``Linear``; None with a user potential)
    lin_ok: jax.Array  # whether ``lin`` is at ``it`` (after a rejected trial: no re-linearising)


class Linear(NamedTuple):
    """Newton–CG's system at an iterate: what a trial rejected there leaves valid for the next
    turn, which runs CG again in a smaller radius at the same iterate (kept in the loop's state,
    so that a rejection costs CG and a trial, not the Hessian's pair terms and bands again)."""

    grad: jax.Array  # (K, n, m)
    gnorm: jax.Array
    bands: tuple  # the agents' banded Hessians without pair terms (``agent_systems``)
    pairs: object  # ``PairTerms`` (None without a collision term)
    factors: tuple  # the preconditioner's (``factor_agents``)


class Resume(NamedTuple):
    """Where a solve stopped on OVERFLOW resumes: the radius, the iteration, the history
    (a fresh solve: radius −1, iteration 0, NaN history)."""

    delta: jax.Array
    iteration: jax.Array
    history: jax.Array


def _init(prob, it0: tg.Iterate, capacity, resume: Resume) -> State:
    """The state before the first turn: J_h (NaN) and the lists (empty) at the start are the
    first turn's to evaluate, with the trial's code (``_step``), so that the program holds one
    copy of J_h and of the list search, not a second one for the start."""
    dtype = it0.path.dtype
    n, N, m = prob.n_agents, prob.steps, prob.manifold.dim
    nb0 = None
    if uses_lists(prob):
        shape = (N + 1, n, capacity)
        nb0 = nbm.Neighbors(jnp.zeros(shape, jnp.int32), jnp.zeros(shape, bool), jnp.zeros(shape[:2], jnp.int32))
    return State(
        it=it0,
        energy=jnp.asarray(jnp.nan, dtype),
        nb=nb0,
        grad=jnp.zeros((N + 1, n, m), dtype),
        gnorm=jnp.asarray(jnp.inf, dtype),
        delta=jnp.asarray(resume.delta, dtype),
        iteration=jnp.asarray(resume.iteration),
        status=jnp.asarray(RUNNING),
        history=resume.history,
        blocked=jnp.asarray(False),
        rejects=jnp.asarray(0),
        cg_total=jnp.asarray(0),
        need=jnp.asarray(0) if nb0 is None else jnp.max(nb0.count),  # (the loop's dtype: no retrace)
        overflows=jnp.asarray(0),
        g0=jnp.asarray(-1.0, dtype),
        first=jnp.asarray(True),
        lin=_no_linear(prob, dtype, capacity),
        lin_ok=jnp.asarray(False),
    )


def _no_linear(prob, dtype, capacity):
    """A ``Linear`` of zeros (the loop's state before the first linearisation), or None where
    the system is not kept (a user potential: its linear map is ``jax.linearize``'s)."""
    if prob.potential is not None:
        return None
    n, N, m = prob.n_agents, prob.steps, prob.manifold.dim
    K = N + 1
    band = jnp.zeros((n, K, m, m), dtype)
    factors = jax.tree.map(lambda a: jnp.zeros(a.shape, a.dtype), jax.eval_shape(factor_agents, (band,) * 3))
    pairs = None
    if uses_lists(prob):
        z = lambda *shape: jnp.zeros(shape, dtype)  # noqa: E731
        pairs = PairTerms(
            z(N, n, m), z(N, n, m, m), z(N, n, m, m), z(m, m, N, n, capacity), jnp.zeros((N, n, capacity), jnp.int32)
        )
    return Linear(jnp.zeros((K, n, m), dtype), jnp.asarray(jnp.inf, dtype), (band,) * 3, pairs, factors)


def _step(prob, tol, max_iter: int, max_step, capacity, s: State) -> State:
    """One trust-region iteration: linearise, truncated PCG, one trial. The first turn only
    evaluates the start as a trial (J_h and the lists there, no segment tests: the start is
    checked) and takes it, or ends NON_FINITE or OVERFLOW; it is no iteration."""
    dtype = s.it.path.dtype
    n, N, m = prob.n_agents, prob.steps, prob.manifold.dim
    K = N + 1
    eps = jnp.finfo(dtype).eps
    max_cg = int(min(250, 2 * K * m + 10))
    it, nb = s.it, s.nb
    # the first turn linearises nothing (a branch; under vmap a cond would run both sides)
    fresh = s.first
    fr = tg.frame(prob, it)
    used = _used(prob, fr, dtype)
    Z0 = jnp.zeros((K, n, m), dtype)

    def linearisation(bands, grad_but_pairs):
        """The ``Linear`` system at ``it`` from J_h's but the pair terms' banded Hessians and gradient."""
        pairs = None if nb is None else pair_terms(prob, it, fr, nb)
        g = grad_but_pairs
        if pairs is not None:
            g = g + jnp.concatenate([pairs.grad, jnp.zeros_like(g[N:])]) * used
        gn = tg.node_gradient_norm(prob, g.reshape(K, n * m))
        pair_gn = None if pairs is None else pairs.gauss_newton
        if bands is None:  # a user potential: the agents' bands by Gauss–Newton
            factors = factor_agents(agent_bands(prob, it, fr, pair_gn))
        else:
            factors = factor_agents(own_blocks(bands, pair_gn, used))
        return Linear(g, gn, bands, pairs, factors)

    def linearised():
        """(g, ‖g‖ measure, p, Hp, gᵀp, CG steps, on boundary, ‖p‖_P, radius, g0, rounding floor, system)."""
        if prob.potential is None:
            # J_h but the pair terms is a sum over agents: every agent's gradient and banded
            # Hessian as the banded Newton forms them (written-out derivatives), one linear map
            # per agent. After a rejected trial the system at ``it`` is the state's.
            def formed():
                g, bands = agent_systems(prob, it, fr)
                return linearisation(bands, g * used)

            L = jax.lax.cond(s.lin_ok, lambda: s.lin, formed) if KEEP_SYSTEM else formed()

            def lin(v):
                return agent_products(L.bands, v)

        else:  # a user potential couples the agents: autodiff of J_h but the pair terms

            def grad_fn(Z):  # J_h but the pair terms, which ``pair_terms`` differentiates
                return (
                    jax.grad(lambda z: energy_of_path(prob, *tg.retract(prob, it, fr, z), collisions=False))(Z) * used
                )

            g, lin = jax.linearize(grad_fn, Z0)
            L = linearisation(None, g)
        g, gn, pairs, factors = L.grad, L.gnorm, L.pairs, L.factors

        def prec(r):
            return precondition(factors, r) * used

        def hvp(v):
            Hv = lin(v * used)
            if pairs is not None:
                Hv = Hv + pair_product(pairs, v * used)
            return Hv * used + v * (1.0 - used)

        gP = jnp.sqrt(jnp.maximum(_dot(g, prec(g)), 0.0))
        g0 = jnp.where(s.g0 > 0, s.g0, jnp.maximum(gP, 1e-300))
        delta = jnp.where(s.delta > 0, s.delta, jnp.maximum(gP, 1e-12))
        eta = jnp.minimum(0.1, jnp.sqrt(gP / g0))
        p, Hp, k_cg, boundary = steihaug(g, hvp, prec, delta, eta, max_cg)
        if max_step is not None:
            c = driver.cap_step(p, max_step, p.shape)
            p, Hp = c * p, c * Hp
        pP = jnp.sqrt(jnp.maximum(_dot(p, _apply_P(factors, p, used)), 0.0))
        gp = _dot(g, p)
        floor = driver.at_rounding_floor(p, gp, it.path, s.energy)
        return g, gn, p, Hp, gp, k_cg, boundary, pP, delta, g0, floor, (None if prob.potential is not None else L)

    def first():
        zero, no = jnp.zeros_like(Z0), jnp.asarray(False)
        inf = jnp.asarray(jnp.inf, dtype)
        nil = jnp.zeros((), dtype)
        return zero, inf, zero, zero, nil, jnp.asarray(0), no, nil, s.delta, s.g0, no, s.lin

    g, gn, p, Hp, gp, k_cg, boundary, pP, delta, g0, floor, lin_now = jax.lax.cond(fresh, first, linearised)
    history = jnp.where(fresh, s.history, driver.record(s.history, s.iteration, s.energy, gn))
    pred = -(gp + 0.5 * _dot(p, Hp))
    stop = driver.stopping(gn, tol, ~boundary & floor, s.iteration, max_iter)
    stop = driver.Stop(stop.done & ~fresh, stop.floor & ~fresh, stop.limit & ~fresh, stop.go | fresh)

    trial = driver.select(fresh, it, tg.retract(prob, it, fr, p))
    nb_t = neighbour_lists(prob, trial.path, capacity)
    over = jnp.asarray(False) if nb_t is None else nb_t.overflow()
    # A trial whose lists overflow has an incomplete J_h. Growing the capacity means a second
    # program (its compile) and every later iteration's pair work over the larger slots, for
    # what is often a long trial step that would be rejected anyway (the 1,024 rings: a trial
    # with 61 partners for one agent where the path needs ~30, capacity 36 -> 80 and a second
    # compile). So such a trial is rejected like an infeasible one, the radius shrunk, up to
    # OVERFLOW_REJECTS since the last accepted step; an overflow after them, or at the start,
    # resumes the solve with more capacity.
    retry = over & ~fresh & (s.overflows < OVERFLOW_REJECTS)
    grow_lists = over & ~retry
    J_t, why = trial_energy(prob, trial, nb_t, segments=~fresh)
    between = why >= 2
    rho, negligible = driver.model_ratio(s.energy, J_t, pred)
    usable = jnp.isfinite(J_t) & ~over
    accept = jnp.where(fresh, usable, stop.go & usable & ((rho > 1e-4) | negligible))
    shrink = ~usable | (rho < 0.25)
    grow = usable & (rho > 0.75) & boundary
    delta_new = jnp.where(shrink, 0.25 * jnp.minimum(delta, pP), jnp.where(grow, 2.0 * delta, delta))
    J = jnp.where(accept | fresh, J_t, s.energy)
    rejects = jnp.where(accept | fresh, 0, s.rejects + 1)
    # a trial feasible at the nodes but not between them since the last real decrease:
    # when the solve then stalls, that is the reason
    real = accept & ~negligible & ~fresh
    blocked = jnp.where(stop.go & ~fresh, jnp.where(real, between, s.blocked | between), s.blocked)
    # the radius at the rounding level of the path: no step can change anything any more
    path_scale = 1.0 + jnp.max(jnp.abs(it.path))
    tiny = delta_new <= 1e3 * eps * path_scale
    failing = ~fresh & ((rejects >= MAX_REJECTS) | (stop.go & tiny & ~real))
    # ... unless the gradient measure is at its rounding noise (~ eps / h⁴, the README's
    # "Stopping"): trials at the floor have a ρ of noise, and the radius collapses on them
    # (the sphere example at N = 4,096: 25 iterations, "step failed" at the minimiser)
    noise = FLOOR_NOISE * eps * path_scale / prob.h**4
    at_floor = failing & ~blocked & (gn <= noise)
    status = driver.next_status(stop, jnp.where(fresh, 0.0, gn), failing & ~at_floor, blocked, overflow=grow_lists)
    status = jnp.where(at_floor & (status == RUNNING), AT_FLOOR, status)
    status = jnp.where(fresh & ~over & ~jnp.isfinite(J_t), NON_FINITE, status)
    # an overflow that grows the lists is not an iteration: the trial is redone with more capacity
    # (a ``retry`` is one: a rejected trial)
    step_len = jnp.where(accept, jnp.sqrt(_dot(p, p)), 0.0)
    row = jnp.stack(
        [
            J,
            jnp.nan,
            step_len,
            k_cg.astype(dtype),
            delta,
            jnp.where(usable, rho, -jnp.inf),
            boundary.astype(dtype),
            why.astype(dtype),
        ]
    )
    k, history = driver.advance(s.iteration, history, fresh | stop.any | (status == OVERFLOW), row)
    return State(
        it=driver.select(accept, trial, it),
        energy=J,
        nb=None if nb is None else driver.select(accept | fresh, nb_t, nb),
        grad=g,
        gnorm=gn,
        delta=jnp.where(stop.go & ~fresh, delta_new, delta),
        iteration=k,
        status=status,
        history=history,
        blocked=blocked,
        rejects=rejects,
        cg_total=s.cg_total + jnp.where(stop.go, k_cg, 0),
        need=s.need if nb_t is None else jnp.where(retry, s.need, jnp.maximum(s.need, jnp.max(nb_t.count))),
        overflows=jnp.where(accept, 0, s.overflows + retry.astype(s.overflows.dtype)),
        g0=g0,
        first=jnp.asarray(False),
        lin=lin_now,
        lin_ok=~fresh & ~accept,  # a rejected trial leaves the iterate, and its system, as they were
    )


def newton_cg(prob, it0: tg.Iterate, tol, max_iter: int, max_step, capacity: int, resume: Resume) -> driver.Result:
    """Run trust-region Newton–CG from a feasible iterate (``resume``: where a solve that
    stopped on OVERFLOW goes on). The result's stats: "delta" (the radius to resume with),
    "need" (the largest partner count seen) and "cg_steps"."""
    state = driver.run(lambda s: _step(prob, tol, max_iter, max_step, capacity, s), _init(prob, it0, capacity, resume))
    return driver.result(state, delta=state.delta, need=state.need, cg_steps=state.cg_total)


def agent_products(bands, v):
    """Every agent's banded matrix (bands (n, K, m, m) each) times its part of v (K, n, m)."""
    return jnp.moveaxis(jax.vmap(banded_matvec, in_axes=(0, 0, 0, 1))(*bands, v), 0, 1)


def _apply_P(factors, p, used):
    """P p (P the shifted bands ``factor_agents`` factorised), for the step's preconditioner norm."""
    _, bands = factors
    return agent_products(bands, p) * used
