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
on the primal values; its start is chosen as ``feasible_start`` chooses it, in JAX.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from .energy import energy_of_path
from .solvers import lbfgs as _lbfgs
from .solvers import newton as _newton
from .solvers import tangent as tg
from .solvers.linalg import banded_matvec, banded_solve
from .verify import segments_clear


def _point(prob, it, fr, Z):
    """P(Z, θ): the iterate with tangent coordinates Z around ``it``, fixed data from ``prob``."""
    M, N = prob.manifold, prob.steps
    nodes = jnp.moveaxis(it.path, 1, 0)
    interior = jax.vmap(lambda x, b, z: tg._free(M, x, b, z))(nodes[1:N], fr.nodes[1:N], Z[: N - 1])
    end = prob.end if prob.case in (1, 2) else tg._end_node(prob, nodes[N], fr.end, Z[N - 1])
    v = tg._end_velocity(prob, end, it.v_end, fr.end, Z[N])
    path = jnp.concatenate([prob.start[None], interior, end[None]])
    return tg.Iterate(jnp.moveaxis(path, 0, 1), v)


def _run(config, prob, it0):
    method, tol, max_iter, max_step = config
    tol = jnp.asarray(tol, prob.start.dtype)
    if method == "newton":
        s = _newton.newton(prob, it0, tol, max_iter, max_step)
    else:
        s = _lbfgs.lbfgs(prob, it0, tol, max_iter)
    return s.it.path, s.it.v_end, s.energy, s.gnorm, s.iteration, s.status, s.history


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
    it = tg.Iterate(out[0], out[1])
    n, N, m = prob.n_agents, prob.steps, prob.manifold.dim
    K = N + 1
    fr = tg.frame(prob, it)
    _, H, used = tg.gradient_and_hessian(prob, it, fr)
    zero = jnp.zeros((K, n, m), it.path.dtype)

    def G(p):
        g = jax.grad(lambda Z: tg.energy_at(p, _point(p, it, fr, Z)))(zero)
        return g.reshape(K, n * m) * used

    _, dG = jax.jvp(G, (prob,), (dprob,))
    Zdot = jax.lax.custom_linear_solve(
        lambda x: banded_matvec(*H, x) * used,
        -dG,
        solve=lambda _, r: banded_solve(*H, r * used)[0] * used,
        symmetric=True,
    )
    _, dit = jax.jvp(lambda Z, p: _point(p, it, fr, Z), (zero, prob), (Zdot.reshape(K, n, m), dprob))
    _, dJ = jax.jvp(lambda p: tg.energy_at(p, _point(p, it, fr, zero)), (prob,), (dprob,))
    rest = tuple(_zero_tangent(a) for a in out[3:])
    return out, (dit.path, dit.v_end, dJ, *rest)


def traced_start(prob):
    """``feasible_start`` in JAX: the geodesic start if clear, else the lowest-energy detour."""
    from .solve import _detours, geodesic_start

    it = geodesic_start(prob)
    ok = jnp.isfinite(energy_of_path(prob, it.path, it.v_end)) & segments_clear(prob, it.path)
    paths, v_ends, E = _detours(prob, it)
    best = jnp.argmin(E)
    return tg.Iterate(jnp.where(ok, it.path, paths[best]), jnp.where(ok, it.v_end, v_ends[best]))


def _initial(prob, init):
    if init is None:
        return jax.lax.stop_gradient(traced_start(prob))
    from .solve import _end_velocity_guess

    M = prob.manifold
    path = jnp.asarray(init, prob.start.dtype)
    if prob.case in (1, 2):
        path = path.at[:, -1].set(prob.end)
    else:
        path = path.at[:, -1].set(jax.vmap(lambda s, x: s.project(M, x, iterations=30))(prob.end_set, path[:, -1]))
    path = path.at[:, 0].set(prob.start)
    return jax.lax.stop_gradient(tg.Iterate(path, _end_velocity_guess(prob, path)))


@functools.partial(jax.jit, static_argnums=(0,))
def _solve_jit(config, prob, init):
    it0 = _initial(prob, init)
    path, v_end, J, gn, k, status, history = _solve_arrays(config, prob, it0)
    good = (status == _newton.CONVERGED) | (status == _newton.AT_FLOOR)
    converged = good & jnp.isfinite(J) & segments_clear(prob, path)
    return path, v_end, J, gn, k, status, history, converged


def solve_traced(prob, init, method, tol, max_iter, max_step):
    """``rv.solve`` for a problem (or init) that is being traced (jit, grad, jvp, vmap)."""
    from .solve import Solution

    config = (method, float(tol), int(max_iter), max_step)
    path, v_end, J, gn, k, status, history, converged = _solve_jit(config, prob, init)
    return Solution(
        path=path,
        times=prob.times,
        energy=J,
        converged=converged,
        iterations=k,
        grad_norm=gn,
        status="traced",
        end_velocity=v_end,
        history=history,
        compile_time=0.0,
        solve_time=0.0,
        problem=prob,
        method=method,
    )


def solve_batch_traced(probs, init, method, tol, max_iter, max_step):
    """``rv.solve_batch`` for traced problems: the differentiable solve, vmapped."""
    from .solve import BatchSolution

    config = (method, float(tol), int(max_iter), max_step)
    prob_b = jax.tree.map(lambda *xs: jnp.stack(xs), *probs)
    if init is None:
        outs = jax.vmap(lambda p: _solve_jit(config, p, None))(prob_b)
    else:
        outs = jax.vmap(lambda p, i: _solve_jit(config, p, i))(prob_b, jnp.asarray(init))
    path, v_end, J, gn, k, status, history, converged = outs
    return BatchSolution(
        path=path,
        times=jnp.stack([p.times for p in probs]),
        energy=J,
        converged=converged,
        iterations=k,
        grad_norm=gn,
        status=["traced"] * len(probs),
        end_velocity=v_end,
        history=history,
        compile_time=0.0,
        solve_time=0.0,
        problems=probs,
        method=method,
    )
