"""Riemannian Newton with Levenberg–Marquardt damping on the banded Hessian.

Each iteration pulls J_h back to tangent coordinates at the current iterate, forms the
exact gradient and block-pentadiagonal Hessian (``tangent.gradient_and_hessian``) and
solves ``(H + λ s I) p = −g`` by banded Cholesky (s: the mean Hessian diagonal). A failed
factorisation (H not positive definite) or a trial point with any infinite potential,
non-finite energy or a segment that crosses an obstacle or another agent between nodes
(``tangent.trial_energy``) is rejected and λ raised; accepted iterates therefore stay
feasible along their segments, not only at their nodes.
λ starts at 0 and is updated from the ratio ρ of actual to predicted decrease (Nielsen's
rule). Every iteration first tries the pure Newton step (taken when ρ > 1/4) and only then,
in the next turn of the loop and only if λ > 0, the damped one: one linear solve and one trial
per turn. The tail is quadratic however large λ grew far from the solution. When
the Newton step and its decrement are at the rounding level the iterate is the minimiser
to working precision and the loop stops (status AT_FLOOR). The gradient and Hessian are
formed at one place in the program, after accepted steps only. The whole loop is one
``lax.while_loop``.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from . import tangent as tg
from .linalg import banded_matvec, banded_solve

# status codes (see rvplan.solve.STATUS)
RUNNING, CONVERGED, MAX_ITER, STEP_FAILED, NON_FINITE, AT_FLOOR, BLOCKED = 0, 1, 2, 3, 4, 5, 6


class State(NamedTuple):
    it: tg.Iterate
    energy: jax.Array
    grad: jax.Array
    hess: tuple
    gnorm: jax.Array
    lam: jax.Array
    nu: jax.Array
    iteration: jax.Array
    status: jax.Array
    history: jax.Array  # (max_iter + 1, 3): energy, gradient measure, step length
    fresh: jax.Array  # the iterate changed: frame, gradient and Hessian must be formed again
    frame: tg.Frame  # tangent bases at ``it``
    blocked: jax.Array  # the last trials were feasible at the nodes but crossed a barrier between them
    newton_next: jax.Array  # the next turn tries the pure Newton step (else the damped one, same iteration)
    between_newton: jax.Array  # this iteration's Newton trial crossed a barrier between nodes


def _linearise(prob, it):
    fr = tg.frame(prob, it)
    g, H, _ = tg.gradient_and_hessian(prob, it, fr)
    return fr, g, H


def newton(prob, it0: tg.Iterate, tol, max_iter: int, max_step=None):
    """Run damped Newton from a feasible iterate. Returns the final ``State``."""
    dtype = it0.path.dtype
    n, N, m = prob.n_agents, prob.steps, prob.manifold.dim
    eps = jnp.finfo(dtype).eps
    K, b = N + 1, n * m
    J0 = tg.energy_at(prob, it0)
    zero_hess = (jnp.zeros((K, b, b), dtype),) * 3
    history = jnp.full((max_iter + 1, 3), jnp.nan, dtype)
    status0 = jnp.where(jnp.isfinite(J0), RUNNING, NON_FINITE)
    state = State(
        it0,
        J0,
        jnp.zeros((K, b), dtype),
        zero_hess,
        jnp.asarray(jnp.inf, dtype),
        jnp.zeros((), dtype),
        jnp.asarray(2.0, dtype),
        jnp.asarray(0),
        status0,
        history,
        jnp.asarray(True),
        jax.tree.map(lambda a: jnp.zeros(a.shape, a.dtype), jax.eval_shape(lambda it: tg.frame(prob, it), it0)),
        jnp.asarray(False),
        jnp.asarray(True),
        jnp.asarray(False),
    )

    def cond(s):
        return s.status == RUNNING

    def linearise(s):
        # One place in the program where the Hessian is formed: only after an accepted step.
        fr, g, H = jax.lax.cond(s.fresh, lambda _: _linearise(prob, s.it), lambda _: (s.frame, s.grad, s.hess), None)
        gn = tg.node_gradient_norm(prob, g)
        history = s.history.at[s.iteration, 1].set(gn).at[s.iteration, 0].set(s.energy)
        return s._replace(frame=fr, grad=g, hess=H, gnorm=gn, history=history, fresh=jnp.asarray(False))

    def candidate(s, fr, lam, scale, size):
        """The step solving (H + λ s I) p = −g, capped, tried and scored."""
        diag, sub1, sub2 = s.hess
        eye = jnp.eye(diag.shape[-1], dtype=dtype)
        p, ok = banded_solve(diag + (lam * scale) * eye, sub1, sub2, -s.grad)
        p = jnp.where(ok, p, 0.0)
        if max_step is not None:
            node = jnp.max(jnp.linalg.norm(p.reshape(N + 1, n, m), axis=-1))
            p = p * jnp.minimum(1.0, max_step / jnp.maximum(node, 1e-300))
        pred = -(jnp.sum(s.grad * p) + 0.5 * jnp.sum(p * banded_matvec(diag, sub1, sub2, p)))
        trial = tg.retract(prob, s.it, fr, p.reshape(N + 1, n, m))
        J_nodes = tg.energy_at(prob, trial)
        clear = tg.segments_clear(prob, trial.path)
        J_t = jnp.where(clear, J_nodes, jnp.inf)
        between = ok & jnp.isfinite(J_nodes) & ~clear
        actual = s.energy - J_t
        rho = actual / jnp.where(pred > 0, pred, 1.0)
        # At the rounding floor ρ is noise (J_h itself is only known to ~1e-13 relative):
        # a step the model calls negligible is acceptable unless J rises beyond that noise.
        negligible = (pred <= 100.0 * eps * size) & (actual >= -1e4 * eps * size)
        usable = ok & jnp.isfinite(J_t)
        return p, ok, trial, J_t, rho, usable, negligible, between

    def body(s):
        s = linearise(s)
        done = s.gnorm <= tol
        diag = s.hess[0]
        fr = s.frame
        size = jnp.maximum(jnp.abs(s.energy), 1.0)
        scale = jnp.mean(jnp.abs(jnp.diagonal(diag, axis1=1, axis2=2)))
        # One candidate per turn: the pure Newton step (λ = 0), taken whenever it is good
        # (ρ > 1/4), which makes convergence quadratic however large λ became; when it is
        # not and λ > 0, the damped step at the same iterate in the next turn (same
        # iteration). At λ = 0 the two coincide and the Newton step is judged as the damped.
        newton_try = s.newton_next
        lam_try = jnp.where(newton_try, 0.0, s.lam)
        p, ok, trial, J_t, rho, usable, negl, between = candidate(s, fr, lam_try, scale, size)
        # A pure Newton step at the rounding level with a rounding-level decrement means
        # the iterate is the minimiser to working precision (the gradient's rounding floor,
        # ~ eps / h⁴ in the stopping measure, may lie above a small tol for large N).
        path_scale = 1.0 + jnp.max(jnp.abs(s.it.path))
        done_floor = (
            ~done
            & newton_try
            & ok
            & (jnp.max(jnp.abs(p)) <= 1e3 * eps * path_scale)
            & (jnp.abs(jnp.sum(p * s.grad)) <= 1e3 * eps * size)
        )
        # The iteration limit is checked here, after the linearisation, so that the final
        # gradient is always the one at the returned iterate.
        limit = ~done & ~done_floor & (s.iteration >= max_iter)
        go = ~done & ~done_floor & ~limit
        take_n = go & newton_try & usable & ((rho > 0.25) | negl)
        take_d = go & ~take_n & (~newton_try | (s.lam == 0)) & usable & ((rho > 1e-4) | negl)
        accept = take_n | take_d
        fall_through = go & ~accept & newton_try & (s.lam > 0)  # the damped step next turn
        decided = go & ~fall_through

        lam_up = jnp.maximum(s.lam * s.nu, 1e-4)
        lam_down = s.lam * jnp.maximum(1.0 / 3.0, 1.0 - (2.0 * jnp.clip(rho, 0.0, 1.0) - 1.0) ** 3)
        lam = jnp.where(accept, jnp.where(lam_down < 1e-12, 0.0, lam_down), jnp.where(decided, lam_up, s.lam))
        nu = jnp.where(accept, 2.0, jnp.where(decided, s.nu * 2.0, s.nu))
        it = jax.tree.map(lambda a, c: jnp.where(accept, a, c), trial, s.it)
        J = jnp.where(accept, J_t, s.energy)
        stop = done | done_floor | limit
        k = jnp.where(stop | fall_through, s.iteration, s.iteration + 1)
        status = jnp.where(done, CONVERGED, jnp.where(done_floor, AT_FLOOR, jnp.where(limit, MAX_ITER, RUNNING)))
        status = jnp.where(~jnp.isfinite(s.gnorm), NON_FINITE, status)
        # Either trial of this iteration was feasible at the nodes but crossed a barrier between
        # them: when the solve then stalls (λ runs away, or max_iter), that is the reason.
        between_iter = between | (~newton_try & s.between_newton)
        blocked = jnp.where(decided, between_iter, s.blocked)
        failed = (status == RUNNING) & (lam > 1e12)
        status = jnp.where(failed, STEP_FAILED, status)
        status = jnp.where(((status == STEP_FAILED) | (status == MAX_ITER)) & blocked, BLOCKED, status)
        step_len = jnp.where(accept, jnp.sqrt(jnp.sum(p * p)), 0.0)
        history = jnp.where(stop | fall_through, s.history, s.history.at[k].set(jnp.stack([J, jnp.nan, step_len])))
        return State(
            it, J, s.grad, s.hess, s.gnorm, lam, nu, k, status, history, accept, s.frame, blocked,
            ~fall_through, fall_through & between,
        )  # fmt: skip

    state = jax.lax.while_loop(cond, body, state)
    # Every exit happens right after a linearisation at the final iterate (or after rejected
    # steps, which leave it unchanged): state.grad and state.gnorm belong to state.it.
    final = jnp.where(~(jnp.isfinite(state.energy) & jnp.isfinite(state.gnorm)), NON_FINITE, state.status)
    return state._replace(status=final)
