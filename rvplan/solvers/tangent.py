"""Tangent coordinates around an iterate, and J_h's gradient and banded Hessian in them.

The unknowns are arranged time-major in K = N + 1 blocks of size b = n · m
(``Z``: (K, n, m)):

* block j − 1 for 1 ≤ j ≤ N − 1: interior node j, x_j = exp(x̄_j, B_j ξ);
* block N − 1: the end node, x_N = proj_S(exp(x̄_N, B^S η)) where it is free on S (cases 3,
  4), otherwise padding;
* block N: the end velocity, v_N = P_{T S}(v̄_N + B^S ζ) where it is free (cases 1, 3),
  otherwise padding.

Only the first dim S coordinates of the end blocks are used (an agent's own dim S where the
kinds of end set are mixed); the others carry an identity Hessian and a zero gradient. In a
problem of mixed cases each agent's blocks follow its own case (``Problem.agents_in``,
``pick``). At Z = 0 the pulled-back gradient and Hessian are the
Riemannian ones (up to the retraction's second-order term, which vanishes at critical
points), so Newton on them converges quadratically.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ..clearance import segments_clear
from ..energy import (
    agent_start,
    agent_window,
    end_kinetic,
    end_velocity_of,
    end_window,
    energy_of_path,
    has_potential,
    node_potential,
    potential_sum,
    potential_sum_and_gaps,
)
from ..manifolds import Sphere
from ..manifolds._numerics import put
from ..manifolds.base import LOWER
from ..potentials import obstacle_groups
from ..problem import flag_array, flag_axis, interior_times, pick
from ..sets import Mixed


class Iterate(NamedTuple):
    """A point of the search space: the full path and the end velocities."""

    path: jax.Array  # (n, N + 1, *ps)
    v_end: jax.Array  # (n, *ps)


class Scalars(NamedTuple):
    """What ``window_values`` hands a linearisation at the same iterate: the windows' scalars
    (``Manifold.window_scalars``', (n, N − 1) each) and the interior nodes' clearances and
    pair distances (``energy.node_gaps``', node axis first; None without obstacles and pairs or
    with a user V)."""

    windows: object
    nodes: object


class Frame(NamedTuple):
    """Orthonormal tangent bases at an iterate."""

    nodes: jax.Array  # (N + 1, n, m, *ps), time-major
    end: jax.Array  # (n, dim S, *ps)


def frame(prob, it: Iterate) -> Frame:
    M = prob.manifold
    nodes = jnp.moveaxis(it.path, 1, 0)
    B = jax.vmap(jax.vmap(M.tangent_basis))(nodes)
    if not prob.has_end_sets:
        Bs = jnp.zeros((prob.n_agents, 0, *M.point_shape), it.path.dtype)
    else:
        Bs = jax.vmap(lambda s, x: s.tangent_basis(M, x))(prob.end_set, nodes[-1])
    return Frame(B, Bs)


def _free(M, xbar, B, z, second_order=False):
    """Nodes exp(x̄, B z); with ``second_order`` the cheaper second-order retraction, which
    has the same derivatives up to order two at z = 0 (used where Hessians are formed)."""
    step = M.retraction if second_order else M.exp
    return jax.vmap(lambda x, b, zz: step(x, jnp.tensordot(zz, b, axes=1)))(xbar, B, z)


def end_flags(prob):
    """Each agent's (node free on S: cases 3, 4; velocity free in T S: cases 1, 3; velocity
    given: case 2) as ``agents_in`` flags, and their vmap axes."""
    flags = (prob.agents_in(3, 4), prob.agents_in(1, 3), prob.agents_in(2))
    return flags, tuple(flag_axis(f) for f in flags)


def agent_end_node(prob, S, x, B, z, free=None):
    """One agent's end node at coordinates z (the first dim S used) around x: where it is free
    on S (cases 3, 4) proj_S(exp(x, B z)), B (dim S, *ps) a basis of T_x S; else x. ``free``:
    the agent's flag (``end_flags``; None: the problem's own where all agents agree)."""
    free = prob.agents_in(3, 4) if free is None else free
    M = prob.manifold
    return pick(free, lambda: S.project(M, M.exp(x, jnp.tensordot(z[: B.shape[0]], B, axes=1))), x)


def agent_end_velocity(prob, S, x, v, B, z, flags=None):
    """One agent's end velocity at coordinates z around v: free in T S (cases 1, 3)
    P_{T S}(v + B z) at the end node x; the given v (case 2); none, 0 (case 4). ``flags``: the
    agent's (velocity free, velocity given) of ``end_flags`` (None: the problem's)."""
    free, given = (prob.agents_in(1, 3), prob.agents_in(2)) if flags is None else flags
    fixed = lambda: pick(given, v, lambda: jnp.zeros_like(v))  # noqa: E731
    return pick(free, lambda: S.tangent_proj(prob.manifold, x, v + jnp.tensordot(z[: B.shape[0]], B, axes=1)), fixed)


def _end_node(prob, xbar, Bs, z):
    """The end nodes (n, *ps): moved on S where free, else the fixed end (from ``prob``, so that
    it carries its own derivative)."""
    free = prob.agents_in(3, 4)
    if free is False:
        return prob.end
    moved = jax.vmap(lambda s, x, b, zz: agent_end_node(prob, s, x, b, zz, True))(prob.end_set, xbar, Bs, z)
    return pick(free, moved, prob.end)


def _end_velocity(prob, X, vbar, Bs, z):
    free = prob.agents_in(1, 3)
    if free is False:  # from the problem, so that it carries its own derivative
        return end_velocity_of(prob, None)
    moved = jax.vmap(lambda s, x, v, b, zz: agent_end_velocity(prob, s, x, v, b, zz, (True, False)))(
        prob.end_set, X, vbar, Bs, z
    )
    return end_velocity_of(prob, moved)


def retract(prob, it: Iterate, fr: Frame, Z) -> Iterate:
    """P(Z, θ): the iterate with tangent coordinates Z (K, n, m) around ``it``.

    The fixed data, the start and a fixed end (cases 1, 2), are read from ``prob`` (the
    iterate holds the same values), so that the path carries their derivatives with respect
    to the problem's arrays θ (``rvplan.implicit``).
    """
    M, N = prob.manifold, prob.steps
    nodes = jnp.moveaxis(it.path, 1, 0)
    interior = jax.vmap(lambda x, b, z: _free(M, x, b, z))(nodes[1:N], fr.nodes[1:N], Z[: N - 1])
    end = _end_node(prob, nodes[N], fr.end, Z[N - 1])
    v = _end_velocity(prob, end, it.v_end, fr.end, Z[N])
    path = jnp.concatenate([prob.start[None], interior, end[None]])
    return Iterate(jnp.moveaxis(path, 0, 1), v)


def _shifted(a, N):
    """Blocks c − 1, c and c + 1 of ``a`` for c = 1 … N − 1, as slices (indexing with an
    ``arange`` compiles to XLA gathers: nine per turn of the banded Newton)."""
    return a[: N - 1], a[1:N], a[2 : N + 1]


def window_data(prob, it: Iterate, fr: Frame):
    """Per-window data of the windows c = 1 … N − 1 (blocks c − 1, c, c + 1).

    All of them share one code path (so one Hessian is compiled): a node that is fixed
    (the start in window 1, a fixed end in window N − 1) gets a zero mask on its
    coordinates and a free end on S gets projected. ``free`` is (N − 1, 3) and ``on_set``
    (N − 1,) where all agents share a case, (N − 1, 3, n) and (N − 1, n) where they do not.

    Tried and not kept (issue 19, stop 48): the arrays agent-major, (n, N − 1, 3, …), as the
    windows' vmap reads them. Compiled alone the windows' program then lost a dozen layout
    copies (and, with ``gram_window_derivatives``' sums over its three pairs written term by term,
    ran 433 -> 239 µs a call, mostly thunk dispatch), but inside the solver's whole-loop kernel
    gradient + Hessian took 0.987 of the time and the whole solve 0.998 / 1.006 (paper's /
    passing, N = 128): there the copies cost next to nothing.
    """
    N, n = prob.steps, prob.n_agents
    nodes = jnp.moveaxis(it.path, 1, 0)
    xs = jnp.stack(_shifted(nodes, N), axis=1)  # (N − 1, 3, n, *ps)
    bs = jnp.stack(_shifted(fr.nodes, N), axis=1)
    fixed_end, on_end = prob.agents_in(1, 2), prob.agents_in(3, 4)
    if prob.case is None:
        free = put(jnp.ones((N - 1, 3, n), it.path.dtype), (0, 0), 0.0)
        free = put(free, (N - 2, 2), 1.0 - flag_array(fixed_end, n, it.path.dtype))
        on_set = put(jnp.zeros((N - 1, n), bool), N - 2, flag_array(on_end, n, bool))
        return xs, bs, free, on_set
    free = put(jnp.ones((N - 1, 3), it.path.dtype), (0, 0), 0.0)
    if fixed_end:
        free = put(free, (N - 2, 2), 0.0)
    on_set = put(jnp.zeros(N - 1, bool), N - 2, on_end)
    return xs, bs, free, on_set


def window_axes(prob):
    """The agents' axes of ``window_data``'s (xs, bs, free, on_set)."""
    return (2, 2, 2, 1) if prob.case is None else (2, 2, None, None)


def agent_window_points(prob, z, xs, bs, free, on_set, end_set, b_end):
    """One agent's nodes x_{c−1}, x_c, x_{c+1} of window c at its tangent coordinates z (3, m)."""
    M = prob.manifold
    X = [M.retraction(xs[i], jnp.tensordot(free[i] * z[i], bs[i], axes=1)) for i in range(3)]
    if prob.agents_in(3, 4) is not False:
        X[2] = jnp.where(on_set, agent_end_node(prob, end_set, xs[2], b_end, z[2], True), X[2])
    return X


def _agent_window_z(prob, z, xs, bs, free, on_set, end_set, b_end):
    """One agent's share of window c in its tangent coordinates z (3, m)."""
    X = agent_window_points(prob, z, xs, bs, free, on_set, end_set, b_end)
    return agent_window(prob.manifold, prob.h, prob.kappa, *X)


def _start_z(prob, z, x1, B1):
    """w_0 ½‖a_0‖² of all agents in the tangent coordinates z (n, m) of x_1."""
    M = prob.manifold
    X1 = _free(M, x1, B1, z, second_order=True)
    return jnp.sum(jax.vmap(lambda x0, v0, x: agent_start(M, prob.h, x0, v0, x))(prob.start, prob.start_velocity, X1))


def _node_potential_z(prob, z, x, B, t=None):
    """h V at an interior node (time t) in the tangent coordinates z (n, m) of all agents."""
    return prob.h * node_potential(prob, _free(prob.manifold, x, B, z, second_order=True), t=t)


def _end_window_z(prob, it, fr, Zw):
    M, N = prob.manifold, prob.steps
    nodes = jnp.moveaxis(it.path, 1, 0)
    XN = _end_node(prob, nodes[N], fr.end, Zw[1])
    Xp = _free(M, nodes[N - 1], fr.nodes[N - 1], Zw[0], second_order=True)
    return end_window(prob, Xp, XN, _end_velocity(prob, XN, it.v_end, fr.end, Zw[2]))


def _windows_autodiff(prob, xs, bs, free, on_set, fr):
    """Every agent's window gradients (n, N − 1, 3, m) and Hessians (n, N − 1, 3, m, 3, m)
    by forward-over-reverse autodiff through the retraction and log (any manifold)."""
    m, dtype = prob.manifold.dim, xs.dtype

    def agent(xs_a, bs_a, free_a, on_a, end_set, b_end):
        def one(x, B, fr_, on):
            f = lambda z: _agent_window_z(prob, z, x, B, fr_, on, end_set, b_end)  # noqa: E731
            return grad_and_hessian(f, jnp.zeros((3, m), dtype))

        return jax.vmap(one)(xs_a, bs_a, free_a, on_a)

    return jax.vmap(agent, in_axes=(*window_axes(prob), 0, 0))(xs, bs, free, on_set, prob.end_set, fr.end)


def _windows_closed_form(prob, xs, bs, free, on_set, fr, scalars=None):
    """Every agent's window gradients (n, N − 1, 3, m) and Hessians, the blocks of ``LOWER``
    (n, N − 1, 6, m, m), from the manifold's closed form (``Manifold.window_derivatives``): the
    nodes' derivatives from the retraction (zero for a fixed node) and, for an end node free on
    S, from autodiff of its projection (one point per agent). Without such an end node every node's second
    derivatives are the retraction's own, which the manifold writes without forming them
    (on Sⁿ T = −I x, an (m, m, n + 1) array per node: the paper's example's Hessian at N = 128
    11 % faster). ``scalars``: ``window_values``' (n, N − 1) per window, or None."""
    M, N = prob.manifold, prob.steps
    D, T = jax.vmap(jax.vmap(jax.vmap(M.retraction_derivatives)))(xs, bs)  # (N − 1, 3, n, m, [m,] *ps)
    lift = lambda f, a: f.reshape(f.shape + (1,) * (a.ndim - f.ndim))  # noqa: E731
    D = D * lift(free, D)
    on_end = prob.agents_in(3, 4)
    if on_end is False:
        windows = jax.vmap(lambda X, D_, f, S: M.window_derivatives(prob.h, prob.kappa, X, D_, None, f, S, lower=True))
        return jax.vmap(windows, in_axes=(2, 2, 2 if free.ndim == 3 else None, 0))(xs, D, free, scalars)
    T = T * lift(free, T)
    m = M.dim

    def end(S, x, B):
        f = lambda z: agent_end_node(prob, S, x, B, z, True)  # noqa: E731
        z = jnp.zeros(m, x.dtype)
        return jnp.moveaxis(jax.jacfwd(f)(z), -1, 0), jnp.moveaxis(jax.hessian(f)(z), (-2, -1), (0, 1))

    D_end, T_end = jax.vmap(end)(prob.end_set, xs[N - 2, 2], fr.end)
    D = D.at[N - 2, 2].set(pick(on_end, D_end, D[N - 2, 2]))
    T = T.at[N - 2, 2].set(pick(on_end, T_end, T[N - 2, 2]))
    del on_set  # the end node's window is the last one (``window_data``)
    windows = jax.vmap(lambda X, D_, T_, S: M.window_derivatives(prob.h, prob.kappa, X, D_, T_, scalars=S, lower=True))
    return jax.vmap(windows, in_axes=(2, 2, 2, 0))(xs, D, T, scalars)


def _potential_derivatives(prob, X, B, t=None, gaps=None):
    """h V at one node (time t): gradient (n, m) and Hessian (n, m, n, m) in the agents' tangent
    coordinates, V = Σ obstacles G(s(x_i)) + Σ_{i<j} G(s(x_i, x_j)) composed by the chain rule
    from the clearances' and gaps' derivatives (``clearance_derivatives``, the collision's
    ``gap_derivatives``; written out for the built-in shapes and spaces) and the barriers'
    scalar derivatives (no user potential: that is differentiated by autodiff). ``gaps``: the
    node's ``energy.node_gaps`` where the caller has them (J_h's at the same nodes), or None: on the
    sphere they spare the caps' and the pairs' arctangents."""
    M, h = prob.manifold, prob.h
    n, m = B.shape[0], M.dim
    D, T = jax.vmap(M.retraction_derivatives)(X, B)
    g = jnp.zeros((n, m), X.dtype)
    diag = jnp.zeros((n, m, m), X.dtype)
    groups = obstacle_groups(prob.obstacles)
    clear, sq = (None, None) if gaps is None else gaps
    clear = [None] * len(groups) if clear is None else clear
    for group, known in zip(groups, clear):

        def one(ob, x, b, d, t2, s):
            s, gs, Hs = ob.clearance_derivatives(M, x, b, d, t2, clearance=s)
            _, G1, G2 = ob.barrier_derivatives(s)
            return G1 * gs, G2 * gs[:, None] * gs[None] + G1 * Hs

        per = jax.vmap(lambda ob, s: jax.vmap(lambda *a: one(ob.at(M, t), *a))(X, B, D, T, s))(group, known)
        g, diag = g + jnp.sum(per[0], axis=0), diag + jnp.sum(per[1], axis=0)
    H = _per_agent(diag)
    col = prob.collision
    if col is not None and n > 1:
        i, j = np.triu_indices(n, 1)

        def pair(xa, ba, xb, bb, q):
            gs, Hs = col.gap_derivatives(M, xa, ba, xb, bb, sqdist=q)
            _, G1, G2 = col.barrier_derivatives(col.gap(M, xa, xb) if q is None else col.gap_of_sqdist(q))
            return G1 * gs, G2 * gs[:, :, None, None] * gs[None, None] + G1 * Hs

        gp, Hp = jax.vmap(pair)(X[i], B[i], X[j], B[j], sq)  # (P, 2, m), (P, 2, m, 2, m)
        eye = jnp.eye(n, dtype=X.dtype)
        E = jnp.stack([eye[i], eye[j]], axis=1)  # (P, 2, n): the pair's agents, one-hot
        g = g + jnp.sum(E[:, :, :, None] * gp[:, :, None, :], axis=(0, 1))
        H = H + jnp.einsum("pai,paxby,pbj->ixjy", E, Hp, E)
    return h * g, h * H


def _per_agent(H):
    """Per-agent blocks (n, m, m) as the block-diagonal (n, m, n, m) of all agents."""
    return H[:, :, None, :] * jnp.eye(H.shape[0], dtype=H.dtype)[:, None, :, None]


def _one_node_terms(prob, x0, v0, x1, B1, kappa=0.0):
    """Every agent's ‖log_{x₀} x₁ − h v₀‖² / h³ + κ/(2h) d(x₀, x₁)² in the coordinates of x₁
    (``Manifold.start_derivatives``): gradient (n, m), block-diagonal Hessian (n, m, n, m)."""
    M = prob.manifold
    D, T = jax.vmap(M.retraction_derivatives)(x1, B1)
    g, H = jax.vmap(lambda *a: M.start_derivatives(prob.h, *a, kappa=kappa))(x0, v0, x1, D, T)
    return g, _per_agent(H)


def _start_closed_form(prob, x1, B1):
    """The start terms' gradient (n, m) and Hessian (n, m, n, m) in the coordinates of node 1."""
    return _one_node_terms(prob, prob.start, prob.start_velocity, x1, B1)


def _fixed_end_closed_form(prob, x, B):
    """Window N with the end node and velocity fixed (case 2): gradient (3, n, m) and Hessian
    (3, n, m, 3, n, m) over its blocks (node N − 1, end node, end velocity), only node N − 1's
    nonzero: the start term's form of (x_N, −v_N, x_{N−1}) with the κ term (V at the fixed
    end node has no derivative)."""
    g, H = _one_node_terms(prob, prob.end, -prob.end_velocity, x, B, prob.kappa)
    n, m = g.shape
    G = put(jnp.zeros((3, n, m), g.dtype), 0, g)
    return G, put(jnp.zeros((3, n, m, 3, n, m), H.dtype), (0, slice(None), slice(None), 0), H)


def grad_and_hessian(f, z, *args):
    """Gradient and Hessian in one forward-over-reverse pass."""

    def g(zz):
        gz = jax.grad(f)(zz, *args)
        return gz, gz

    H, gz = jax.jacfwd(g, has_aux=True)(z)
    return gz, H


def _place(blocks, before, after):
    """Stack of per-window blocks shifted into the block index space (zero-padded, no scatter)."""
    return jnp.pad(blocks, [(before, after)] + [(0, 0)] * (blocks.ndim - 1))


def gradient_and_hessian(prob, it: Iterate, fr: Frame, closed_form=True, scalars=None):
    """Gradient (K, b) and block-pentadiagonal Hessian of J_h at Z = 0.

    J_h is split by structure (DESIGN.md §2): each agent's share of window c depends on its
    own three nodes only, so its local Hessian is 3m × 3m (vmapped over windows and agents)
    and enters the bands block-diagonally over agents; the potential at node c couples the
    agents at one time only (an nm × nm Hessian per node), and so does the start term a_0
    (node 1 only); the end window (end node, end
    velocity, half-weight potential) is differentiated whole. Local gradients and Hessians
    come from forward-over-reverse autodiff and are added into the bands by shifted
    padding. Returns ``(grad, (diag, sub1, sub2), used)`` where ``used`` (K, b) marks the
    coordinates that are real unknowns.

    On the sphere and flat spaces the windows' and the start term's derivatives are written
    out (``Manifold.window_derivatives``, ``start_derivatives``: a much smaller program than
    autodiff through log), and without a user potential the interior nodes' potentials are
    composed from the clearances' and gaps' derivatives (``_potential_derivatives``);
    ``closed_form=False`` differentiates all of them by autodiff (the tests' oracle).
    ``scalars``: ``window_values``' at ``it`` (``Scalars``), or None.
    """
    n, N, m = prob.n_agents, prob.steps, prob.manifold.dim
    b = n * m
    dtype = it.path.dtype
    xs, bs, free, on_set = window_data(prob, it, fr)
    scalars = Scalars(None, None) if scalars is None else scalars

    # (n, N − 1, 3, m) and (n, N − 1, 3, m, 3, m), or its blocks below the diagonal
    if closed_form and prob.manifold.closed_form_windows:  # the blocks of ``LOWER``: (n, N − 1, 6, m, m)
        g_a, H_a = _windows_closed_form(prob, xs, bs, free, on_set, fr, scalars.windows)
        block = lambda i, j: H_a[:, :, LOWER.index((i, j))]  # noqa: E731
    else:
        g_a, H_a = _windows_autodiff(prob, xs, bs, free, on_set, fr)
        block = lambda i, j: H_a[:, :, i, :, j, :]  # noqa: E731
    eye_n = jnp.eye(n, dtype=dtype)

    def blockdiag(i, j):  # window blocks (i, j) of all agents: (N − 1, b, b)
        return jnp.einsum("awpq,ac->wapcq", block(i, j), eye_n).reshape(N - 1, b, b)

    g_w = jnp.moveaxis(g_a, 0, 2).reshape(N - 1, 3, b)
    H_w = {ij: blockdiag(*ij) for ij in LOWER}
    nodes = jnp.moveaxis(it.path, 1, 0)
    times = interior_times(prob, dtype)
    if has_potential(prob) and closed_form and prob.potential is None:
        g_p, H_p = jax.vmap(lambda x, B, t, q: _potential_derivatives(prob, x, B, t, q))(
            nodes[1:N], fr.nodes[1:N], times, scalars.nodes
        )
        g_w = put(g_w, (slice(None), 1), g_p.reshape(N - 1, b), add=True)
        H_w[1, 1] = H_w[1, 1] + H_p.reshape(N - 1, b, b)
    elif has_potential(prob):
        g_p, H_p = jax.vmap(
            lambda x, B, t: grad_and_hessian(lambda z: _node_potential_z(prob, z, x, B, t), jnp.zeros((n, m), dtype))
        )(nodes[1:N], fr.nodes[1:N], times)
        g_w = put(g_w, (slice(None), 1), g_p.reshape(N - 1, b), add=True)
        H_w[1, 1] = H_w[1, 1] + H_p.reshape(N - 1, b, b)

    if closed_form and prob.manifold.closed_form_windows:
        g_s, H_s = _start_closed_form(prob, nodes[1], fr.nodes[1])
    else:
        g_s, H_s = grad_and_hessian(lambda z: _start_z(prob, z, nodes[1], fr.nodes[1]), jnp.zeros((n, m), dtype))
    g_w = put(g_w, (0, 1), g_s.reshape(b), add=True)
    H_w[1, 1] = put(H_w[1, 1], 0, H_s.reshape(b, b), add=True)

    if closed_form and prob.manifold.closed_form_windows and prob.agents_in(2) is True:
        g_e, H_e = _fixed_end_closed_form(prob, nodes[N - 1], fr.nodes[N - 1])
    else:
        z3 = jnp.zeros((3, n, m), dtype)
        g_e, H_e = grad_and_hessian(lambda z: _end_window_z(prob, it, fr, z), z3)
    g_e, H_e = g_e.reshape(3, b), H_e.reshape(3, b, 3, b)
    g_all = jnp.concatenate([g_w, g_e[None]])  # (N, 3, b): window c = 1 … N
    H_all = {ij: jnp.concatenate([H, H_e[None, ij[0], :, ij[1], :]]) for ij, H in H_w.items()}

    # Window c spans blocks c − 1, c, c + 1 of an index space of N + 2 blocks in which block
    # 0 is the (fixed) start and is dropped at the end.
    grad = sum(_place(g_all[:, i], i, 2 - i) for i in range(3))[1:]
    diag = sum(_place(H_all[i, i], i, 2 - i) for i in range(3))[1:]
    sub1 = (_place(H_all[1, 0], 1, 1) + _place(H_all[2, 1], 2, 0))[1:]
    sub2 = _place(H_all[2, 0], 2, 0)[1:]
    sub2 = put(sub2, slice(None, 2), 0.0)
    sub1 = put(sub1, slice(None, 1), 0.0)

    used = used_mask(prob, fr, dtype)
    diag = diag + jax.vmap(jnp.diag)(1.0 - used)
    return grad * used, (diag, sub1, sub2), used


def used_mask(prob, fr: Frame, dtype):
    """(K, n · m): 1 on the coordinates that are unknowns, 0 on the end blocks' padding."""
    n, N, m = prob.n_agents, prob.steps, prob.manifold.dim
    ms = fr.end.shape[1]
    part = (jnp.arange(m) < ms).astype(dtype)
    if prob.case is not None and not isinstance(prob.end_set, Mixed):
        node_end = part if prob.agents_in(3, 4) else jnp.zeros(m, dtype)
        vel_end = part if prob.agents_in(1, 3) else jnp.zeros(m, dtype)
        rows = jnp.concatenate([jnp.ones((N - 1, m), dtype), node_end[None], vel_end[None]])
        return jnp.repeat(rows[:, None, :], n, axis=1).reshape(N + 1, n * m)
    # per agent: its own dim S (a padded basis row is zero) and its own case
    own = jnp.pad(jnp.sum(fr.end**2, axis=tuple(range(2, fr.end.ndim))) > 0.25, [(0, 0), (0, m - ms)]).astype(dtype)
    node_end = own * flag_array(prob.agents_in(3, 4), n, dtype)[:, None]
    vel_end = own * flag_array(prob.agents_in(1, 3), n, dtype)[:, None]
    rows = jnp.concatenate([jnp.ones((N - 1, n, m), dtype), node_end[None], vel_end[None]])
    return rows.reshape(N + 1, n * m)


def gradient(prob, it: Iterate, fr: Frame):
    """Gradient (K, b) of J_h at Z = 0 by reverse mode through ``retract``."""
    n, N, m = prob.n_agents, prob.steps, prob.manifold.dim
    Z = jnp.zeros((N + 1, n, m), it.path.dtype)
    g = jax.grad(lambda z: energy_at(prob, retract(prob, it, fr, z)))(Z)
    return g.reshape(N + 1, n * m) * used_mask(prob, fr, it.path.dtype)


def energy_at(prob, it: Iterate):
    return energy_of_path(prob, it.path, it.v_end)


def window_values(prob, it: Iterate):
    """J_h at ``it`` with the windows c = 1 … N − 1 written out (``Manifold.window_scalars``), and
    the ``Scalars`` for ``gradient_and_hessian`` at ``it`` to reuse; ``energy_at`` and None
    where the manifold has no closed-form windows. The same J_h to rounding: a Newton trial
    scored by it passes the windows' transcendental work (on the sphere θ / sin θ and its
    derivatives, two of each window's logs) and, without a user V, the nodes' clearances and
    pair distances (``energy.node_gaps``: on the sphere the caps' and pairs' arctangents) to its
    linearisation, where it is taken."""
    M, N, h = prob.manifold, prob.steps, prob.h
    if not M.closed_form_windows:
        return energy_at(prob, it), None
    nodes = jnp.moveaxis(it.path, 1, 0)  # (N + 1, n, *ps)
    xs = jnp.stack(_shifted(nodes, N), axis=2)  # (N − 1, n, 3, *ps)
    F, scalars = M.window_scalars(h, prob.kappa, xs)  # all windows at once
    scalars = jax.tree.map(lambda a: a.T, scalars)  # (n, N − 1), as the windows' vmaps
    starts = jax.vmap(lambda x0, v0, x1: agent_start(M, h, x0, v0, x1))(prob.start, prob.start_velocity, nodes[1])
    J = jnp.sum(F) + jnp.sum(starts)
    J = J + end_kinetic(prob, nodes[N - 1], nodes[N], it.v_end)
    gaps = None
    if has_potential(prob) and prob.potential is None:
        V, every = potential_sum_and_gaps(prob, it.path)
        J, gaps = J + V, jax.tree.map(lambda a: a[1:N], every)
    elif has_potential(prob):
        J = J + potential_sum(prob, it.path)
    return J, Scalars(scalars, gaps)


def clear_where_feasible(prob, path, J, scalars=None):
    """``clearance.segments_clear`` of a path whose J_h at the nodes is J, run only where J is
    finite (a node inside a barrier already settles it, and a refuted segment test runs all
    its refinement rounds); False otherwise. ``scalars``: ``window_values``' at ``path`` (on a
    sphere its windows' θ / sin θ are the segments' own: the test's logs then take no arc
    tangent; not under ``vmap``, where ``_motions``' cond computes both ways), or None."""
    ratios = segment_ratios(prob, scalars)
    return jax.lax.cond(jnp.isfinite(J), lambda: segments_clear(prob, path, ratios=ratios), lambda: jnp.asarray(False))


def segment_ratios(prob, scalars):
    """θ / sin θ of every agent's segments x_k → x_{k+1}, k = 0 … N − 1, (n, N), from the
    sphere windows' scalars (``Sphere.window_scalars``' r, r', r'' of sides 0 and 2: side 0 of
    window c is segment c − 1, side 2 of the last window segment N − 1), or None."""
    if scalars is None or scalars.windows is None or not isinstance(prob.manifold, Sphere):
        return None
    r0, r2 = scalars.windows[0], scalars.windows[3]
    return jnp.concatenate([r0, r2[:, -1:]], axis=1)


def trial_energy(prob, it: Iterate):
    """J_h of a trial iterate, +∞ unless its path is clear of obstacles and of the other
    agents at dense points of every segment (``clearance.segments_clear``, the certificate's
    test): the solvers accept no step that tunnels between nodes."""
    J = energy_at(prob, it)
    return jnp.where(clear_where_feasible(prob, it.path, J), J, jnp.inf)


def node_gradient_norm(prob, grad):
    """max over (block, agent) of the gradient norm, divided by h (the stopping measure)."""
    n, m = prob.n_agents, prob.manifold.dim
    per = jnp.linalg.norm(grad.reshape(grad.shape[0], n, m), axis=-1)
    return jnp.max(per) / prob.h
