"""Differentiable solutions: derivatives of the optimal path by the implicit function theorem.

At a converged solution the pulled-back gradient of J_h vanishes,

    G(Z, θ) = ∇_Z J_h(P(Z, θ); θ) = 0  at Z = 0,

where θ is every array of the ``Problem`` and P(Z, θ) the path with tangent coordinates Z
around the solution (``tangent.retract``, with the start, and a fixed end, read from θ so
that they carry their own derivatives). Differentiating, H Ż = −∂_θG θ̇ with H the Newton
Hessian, and the path moves by Ṗ = ∂_Z P Ż + ∂_θ P θ̇, along T M. One extra banded solve per
tangent (forward mode) or cotangent (reverse mode, through ``lax.custom_linear_solve``,
whose transpose is the same symmetric solve); the Newton iterations are never unrolled.
The energy's derivative is the envelope theorem's ∂_θ J_h at the fixed solution.

The solve itself runs as the same traceable program as ``rv.solve`` (one ``lax.while_loop``)
on the primal values; its start is chosen as ``feasible_start`` chooses it, in JAX
(``starts.traced_initial``).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from .clearance import segments_clear
from .problem import check_path
from .solution import BatchSolution, Solution, converged, result_fields
from .solvers import minimise
from .solvers import tangent as tg
from .solvers.linalg import banded_matvec, banded_solve
from .solvers.status import TRACED
from .starts import traced_initial


def _run(config, prob, it0):
    solver, tol, max_iter, max_step, batched = config
    # Newton hands back its last linearisation (at the final iterate) for the JVP to reuse
    options = {"linearisation": True, "batched": batched} if solver == "newton" else {}
    return minimise(solver, prob, it0, jnp.asarray(tol, prob.start.dtype), max_iter, max_step, **options)


def _zero_tangent(x):
    x = jnp.asarray(x)
    if jnp.issubdtype(x.dtype, jnp.inexact):
        return jnp.zeros_like(x)
    return np.zeros(x.shape, dtype=jax.dtypes.float0)


@functools.partial(jax.custom_jvp, nondiff_argnums=(0,))
def _solve_arrays(config, prob, it0):
    return _run(config, prob, it0)


@_solve_arrays.defjvp
def _solve_arrays_jvp(config, primals, tangents):
    prob, it0 = primals
    dprob, _ = tangents  # the start's own tangent plays no part: the solution does not depend on it
    out = _run(config, prob, it0)
    it = out.it
    n, N, m = prob.n_agents, prob.steps, prob.manifold.dim
    K = N + 1
    if "hess" in out.stats:  # Newton's own, formed at ``it``: not a second Hessian in the program
        fr, H = out.stats["frame"], out.stats["hess"]
        used = tg.used_mask(prob, fr, it.path.dtype)
    else:
        fr = tg.frame(prob, it)
        _, H, used = tg.gradient_and_hessian(prob, it, fr)
    zero = jnp.zeros((K, n, m), it.path.dtype)

    def G(p):
        g = jax.grad(lambda Z: tg.energy_at(p, tg.retract(p, it, fr, Z)))(zero)
        return g.reshape(K, n * m) * used

    _, dG = jax.jvp(G, (prob,), (dprob,))
    Zdot = jax.lax.custom_linear_solve(
        lambda x: banded_matvec(*H, x) * used,
        -dG,
        solve=lambda _, r: banded_solve(*H, r * used)[0] * used,
        symmetric=True,
    )
    _, dit = jax.jvp(lambda Z, p: tg.retract(p, it, fr, Z), (zero, prob), (Zdot.reshape(K, n, m), dprob))
    _, dJ = jax.jvp(lambda p: tg.energy_at(p, tg.retract(p, it, fr, zero)), (prob,), (dprob,))
    rest = jax.tree.map(_zero_tangent, out._replace(it=None, energy=None))
    return out, rest._replace(it=dit, energy=dJ)


@functools.partial(jax.jit, static_argnums=(0,))
def _solve_jit(config, prob, init):
    out = _solve_arrays(config, prob, traced_initial(prob, init))
    ok = converged(out.status, out.energy, out.it.path, lambda: segments_clear(prob, out.it.path))
    return out, ok


def solve_traced(prob, init, solver, tol, max_iter, max_step) -> Solution:
    """``rv.solve`` for a problem (or init) that is being traced (jit, grad, jvp, vmap)."""
    out, ok = _solve_jit((solver, float(tol), int(max_iter), max_step, False), prob, init)
    return Solution(
        **result_fields(out, prob), converged=ok, times=prob.times, status=TRACED, compile_time=0.0, solve_time=0.0,
        problem=prob, method=solver,
    )  # fmt: skip


def solve_batch_traced(probs, init, solver, tol, max_iter, max_step) -> BatchSolution:
    """``rv.solve_batch`` for traced problems: the differentiable solve, vmapped."""
    config = (solver, float(tol), int(max_iter), max_step, True)
    prob_b = jax.tree.map(lambda *xs: jnp.stack(xs), *probs)
    if init is None:
        out, ok = jax.vmap(lambda p: _solve_jit(config, p, None))(prob_b)
    else:
        init = check_path(probs[0], init, "init", batch=(len(probs),))
        out, ok = jax.vmap(lambda p, i: _solve_jit(config, p, i))(prob_b, init)
    return BatchSolution(
        **result_fields(out, probs[0]), converged=ok, times=jnp.stack([p.times for p in probs]),
        status=(TRACED,) * len(probs), compile_time=0.0, solve_time=0.0, problems=tuple(probs), method=solver,
    )  # fmt: skip
