"""Riemannian L-BFGS: the first-order baseline (DESIGN.md §2: it needs ~N² iterations).

Search directions come from the two-loop recursion on the last ``memory`` pairs (s, y),
kept in tangent coordinates and carried to each new iterate by projecting the ambient
vectors onto the new tangent spaces (vector transport by projection). Steps are accepted
by backtracking until the Armijo condition holds with a finite (feasible) energy.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from ..clearance import segments_clear
from . import driver
from . import tangent as tg
from .status import BLOCKED, CONVERGED, MAX_ITER, NON_FINITE, RUNNING, STEP_FAILED


class Pairs(NamedTuple):
    """The last ``memory`` pairs (s, y) of steps and gradient changes, in tangent coordinates
    at the current iterate (a ring buffer)."""

    S: jax.Array  # (memory, K, b)
    Y: jax.Array  # (memory, K, b)
    count: jax.Array  # pairs stored so far (the newest at (count − 1) % memory)


class State(NamedTuple):
    it: tg.Iterate
    energy: jax.Array
    grad: jax.Array
    gnorm: jax.Array
    pairs: Pairs
    iteration: jax.Array
    status: jax.Array
    history: jax.Array


def _recoord(prob, fr_old, fr_new, it_new, Z):
    """Coordinates (…, K, b) in the old frame → coordinates in the new frame."""
    M, N, n, m = prob.manifold, prob.steps, prob.n_agents, prob.manifold.dim
    ms = fr_old.end.shape[1]
    nodes_new = jnp.moveaxis(it_new.path, 1, 0)

    def node(x, b_old, b_new, z):
        v = M.proj(x, jnp.tensordot(z, b_old, axes=1))
        return jax.vmap(lambda b: M.inner(x, b, v))(b_new)

    def one(Zk):  # Zk: (K, n, m)
        inner = jax.vmap(jax.vmap(node))(nodes_new[1:N], fr_old.nodes[1:N], fr_new.nodes[1:N], Zk[: N - 1])
        ends = []
        for j in (N - 1, N):
            if ms == 0:
                ends.append(Zk[j])
                continue
            e = jax.vmap(node)(nodes_new[N], fr_old.end, fr_new.end, Zk[j][:, :ms])
            ends.append(Zk[j].at[:, :ms].set(e))
        return jnp.concatenate([inner, ends[0][None], ends[1][None]])

    shape = Z.shape
    Z = Z.reshape((-1, N + 1, n, m))
    return jax.vmap(one)(Z).reshape(shape)


def lbfgs(prob, it0: tg.Iterate, tol, max_iter: int, max_step=None, memory: int = 20) -> driver.Result:
    """Run L-BFGS from a feasible iterate (``max_step`` is not used: the line search bounds
    the steps)."""
    dtype = it0.path.dtype
    n, N, m = prob.n_agents, prob.steps, prob.manifold.dim
    K, b = N + 1, n * m
    fr0 = tg.frame(prob, it0)
    g0 = tg.gradient(prob, it0, fr0)
    J0 = tg.energy_at(prob, it0)
    gn0 = tg.node_gradient_norm(prob, g0)
    status0 = jnp.where(jnp.isfinite(J0) & jnp.isfinite(gn0), RUNNING, NON_FINITE)
    status0 = jnp.where((status0 == RUNNING) & driver.converged(gn0, tol), CONVERGED, status0)
    history = driver.write(jnp.full((max_iter + 1, 3), jnp.nan, dtype), 0, jnp.stack([J0, gn0, jnp.zeros_like(J0)]))
    zeros = jnp.zeros((memory, K, b), dtype)
    state = State(
        it=it0,
        energy=J0,
        grad=g0,
        gnorm=gn0,
        pairs=Pairs(zeros, zeros, jnp.asarray(0)),
        iteration=jnp.asarray(0),
        status=status0,
        history=history,
    )

    def direction(s):
        q, (S, Y, count) = s.grad, s.pairs
        idx = (count - 1 - jnp.arange(memory)) % memory  # newest first
        valid = jnp.arange(memory) < jnp.minimum(count, memory)

        def first_loop(q, i):
            si, yi = S[idx[i]], Y[idx[i]]
            rho = 1.0 / jnp.where(valid[i], jnp.sum(yi * si), 1.0)
            a = jnp.where(valid[i], rho * jnp.sum(si * q), 0.0)
            return q - a * yi, a

        q, alphas = jax.lax.scan(first_loop, q, jnp.arange(memory))
        newest = idx[0]
        sy, yy = jnp.sum(S[newest] * Y[newest]), jnp.sum(Y[newest] ** 2)
        gamma = jnp.where(count > 0, sy / jnp.where(yy > 0, yy, 1.0), 1.0 / jnp.maximum(jnp.max(jnp.abs(s.grad)), 1.0))
        r = gamma * q

        def second_loop(r, i):
            j = memory - 1 - i
            si, yi = S[idx[j]], Y[idx[j]]
            rho = 1.0 / jnp.where(valid[j], jnp.sum(yi * si), 1.0)
            beta = rho * jnp.sum(yi * r)
            return r + jnp.where(valid[j], si * (alphas[j] - beta), 0.0), None

        r, _ = jax.lax.scan(second_loop, r, jnp.arange(memory))
        return -r

    def body(s):
        fr = tg.frame(prob, s.it)
        p = direction(s)
        slope = jnp.sum(p * s.grad)
        p = jnp.where(slope < 0, p, -s.grad)  # safeguard: always a descent direction
        slope = jnp.sum(p * s.grad)

        def ls_cond(c):
            alpha, J_t, _, tries = c
            return (~(jnp.isfinite(J_t) & (J_t <= s.energy + 1e-4 * alpha * slope))) & (tries < 40)

        def ls_body(c):
            alpha, _, _, tries = c
            alpha = alpha * 0.5
            t = tg.retract(prob, s.it, fr, (alpha * p).reshape(K, n, m))
            return alpha, tg.trial_energy(prob, t), t, tries + 1

        t1 = tg.retract(prob, s.it, fr, p.reshape(K, n, m))
        alpha, J_t, trial, tries = jax.lax.while_loop(
            ls_cond, ls_body, (jnp.asarray(1.0, dtype), tg.trial_energy(prob, t1), t1, 0)
        )
        ok = jnp.isfinite(J_t) & (J_t <= s.energy + 1e-4 * alpha * slope)
        fr_t = tg.frame(prob, trial)
        g_t = tg.gradient(prob, trial, fr_t)
        step = alpha * p
        s_new = _recoord(prob, fr, fr_t, trial, step)
        y_new = g_t - _recoord(prob, fr, fr_t, trial, s.grad)
        S_old = _recoord(prob, fr, fr_t, trial, s.pairs.S)
        Y_old = _recoord(prob, fr, fr_t, trial, s.pairs.Y)
        good_pair = jnp.sum(s_new * y_new) > 1e-12 * jnp.sqrt(jnp.sum(s_new**2) * jnp.sum(y_new**2))
        slot = s.pairs.count % memory
        S = jnp.where(good_pair, S_old.at[slot].set(s_new), S_old)
        Y = jnp.where(good_pair, Y_old.at[slot].set(y_new), Y_old)
        count = s.pairs.count + good_pair.astype(s.pairs.count.dtype)
        it = jax.tree.map(lambda a, c: jnp.where(ok, a, c), trial, s.it)
        J = jnp.where(ok, J_t, s.energy)
        g = jnp.where(ok, g_t, s.grad)
        gn = tg.node_gradient_norm(prob, g)
        k = s.iteration + 1
        status = jnp.where(driver.converged(gn, tol), CONVERGED, RUNNING)
        status = jnp.where(~(jnp.isfinite(J) & jnp.isfinite(gn)), NON_FINITE, status)
        # a failed line search whose last trial was feasible at the nodes but not between them
        between = jnp.isfinite(tg.energy_at(prob, trial)) & ~segments_clear(prob, trial.path)
        status = jnp.where((status == RUNNING) & ~ok, jnp.where(between, BLOCKED, STEP_FAILED), status)
        status = jnp.where((status == RUNNING) & (k >= max_iter), MAX_ITER, status)
        history = driver.write(s.history, k, jnp.stack([J, gn, jnp.sqrt(jnp.sum(step**2))]))
        return State(
            it=it, energy=J, grad=g, gnorm=gn, pairs=Pairs(S, Y, count), iteration=k, status=status, history=history
        )

    return driver.result(driver.run(body, state))
