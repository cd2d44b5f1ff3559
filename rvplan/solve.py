"""``rv.solve``: initial path, the compiled solver, and the ``Solution`` it returns."""

from __future__ import annotations

import dataclasses
import time

import jax
import jax.numpy as jnp
import numpy as np

from .energy import energy_of_path
from .manifolds import SE2, Euclidean
from .problem import Problem
from .solvers import lbfgs as _lbfgs
from .solvers import newton as _newton
from .solvers import tangent as tg

STATUS = {
    _newton.RUNNING: "running",
    _newton.CONVERGED: "converged",
    # the gradient's rounding floor (~ eps / h⁴) lies above tol: minimiser to working precision
    _newton.AT_FLOOR: "converged: rounding floor",
    _newton.MAX_ITER: "max_iter",
    _newton.STEP_FAILED: "step failed",
    _newton.NON_FINITE: "non-finite",
}
_CONVERGED_CODES = (_newton.CONVERGED, _newton.AT_FLOOR)


@dataclasses.dataclass
class Solution:
    """Result of ``rv.solve``.

    Attributes:
      path: (n_agents, steps + 1, *point_shape).
      times: (steps + 1,).
      energy: J_h at ``path``.
      converged: True only when ``grad_norm <= tol`` at a feasible path.
      iterations: solver iterations (Newton: accepted and rejected steps).
      grad_norm: max_k ‖Riemannian gradient at node k‖ / h.
      status: why the solver stopped.
      end_velocity: (n_agents, *point_shape): v_N (free in cases 1 and 3).
      history: per-iteration (energy, grad_norm, step length) rows (NaN after the end).
      compile_time, solve_time: seconds (compile only on the first call of a structure).
      problem: the Problem solved.
    """

    path: jax.Array
    times: jax.Array
    energy: jax.Array
    converged: bool
    iterations: int
    grad_norm: float
    status: str
    end_velocity: jax.Array
    history: np.ndarray
    compile_time: float
    solve_time: float
    problem: Problem
    method: str = "newton"

    def __repr__(self):
        return (
            f"Solution(status={self.status!r}, energy={float(self.energy):.10g}, iterations={self.iterations}, "
            f"grad_norm={float(self.grad_norm):.3g}, path.shape={tuple(self.path.shape)})"
        )


# -- the initial path ---------------------------------------------------------------------


def geodesic_start(prob: Problem) -> tg.Iterate:
    """Geodesic interpolation consistent with the boundary data (end projected onto S)."""
    M, N, T = prob.manifold, prob.steps, prob.horizon
    x0 = prob.start
    if prob.case in (1, 2):
        xN = prob.end
    else:
        guess = jax.vmap(M.exp)(x0, T * prob.start_velocity)
        xN = jax.vmap(lambda s, x: s.project(M, x, iterations=30))(prob.end_set, guess)
    s = jnp.linspace(0.0, 1.0, N + 1, dtype=x0.dtype)
    direction = jax.vmap(M.log)(x0, xN)
    path = jax.vmap(lambda x, d: jax.vmap(lambda t: M.exp(x, t * d))(s))(x0, direction)
    path = path.at[:, -1].set(xN)
    return tg.Iterate(path, _end_velocity_guess(prob, path))


def _end_velocity_guess(prob, path):
    M = prob.manifold
    if prob.case == 2:
        return prob.end_velocity
    if prob.case == 4:
        return jnp.zeros_like(prob.end_velocity)
    v = -jax.vmap(M.log)(path[:, -1], path[:, -2]) / prob.h
    return jax.vmap(lambda s, x, w: s.tangent_proj(M, x, w))(prob.end_set, path[:, -1], v)


def _normals(prob, path):
    """A unit tangent direction at every node, orthogonal to the path's direction."""
    M = prob.manifold

    def at(x, y):
        u = M.log(x, y)
        nu = M.norm(x, u)
        u = u / jnp.where(nu > 0, nu, 1.0)
        basis = M.tangent_basis(x)
        cand = jax.vmap(lambda b: b - M.inner(x, b, u) * u)(basis)
        if isinstance(M, SE2):
            cand = cand[:2]  # push positions, not the angle
        norms = jax.vmap(lambda c: M.norm(x, c))(cand)
        best = jnp.argmax(norms)
        return cand[best] / norms[best]

    target = jnp.concatenate([path[:, 1:], path[:, -2:-1]], axis=1)
    return jax.vmap(jax.vmap(at))(path, target)


@jax.jit
def _energy(prob, path, v_end):
    return energy_of_path(prob, path, v_end)


def _feasible(prob, path, v_end):
    return jnp.isfinite(_energy(prob, path, v_end))


def feasible_start(prob: Problem) -> tg.Iterate:
    """The geodesic start if feasible; otherwise the lowest-energy feasible sideways detour.

    Detours bend every agent's geodesic by a sine bump along a normal of the path, with
    several amplitudes and several side patterns (all left, all right, alternating); among
    the feasible ones the one with the lowest J_h is returned, which keeps the start away
    from the barriers (a start that only just clears them makes the first Newton steps tiny).
    """
    it = geodesic_start(prob)
    if bool(_feasible(prob, it.path, it.v_end)):
        return it
    M, N, n = prob.manifold, prob.steps, prob.n_agents
    normals = _normals(prob, it.path)
    bump = jnp.sin(jnp.pi * jnp.arange(N + 1) / N).astype(it.path.dtype)
    flat = isinstance(M, (SE2, Euclidean))
    scale = float(jnp.max(jax.vmap(M.dist)(prob.start, it.path[:, -1]))) if flat else 1.0
    scale = max(scale, 1e-3)
    patterns = [np.ones(n), -np.ones(n), (-1.0) ** np.arange(n), -((-1.0) ** np.arange(n))]
    best, best_energy = None, np.inf
    for amp in (0.05, 0.1, 0.2, 0.35, 0.5, 0.75, 1.0, 1.4):
        for signs in patterns:
            w = jnp.asarray(signs, it.path.dtype)[:, None] * amp * scale * bump[None, :]
            tangent = normals * w.reshape(w.shape + (1,) * (normals.ndim - 2))
            path = jax.vmap(jax.vmap(M.exp))(it.path, tangent)
            path = path.at[:, 0].set(it.path[:, 0]).at[:, -1].set(it.path[:, -1])
            cand = tg.Iterate(path, _end_velocity_guess(prob, path))
            J = float(_energy(prob, cand.path, cand.v_end))
            if np.isfinite(J) and J < best_energy:
                best, best_energy = cand, J
    if best is None:
        raise ValueError(
            "init: the geodesic start crosses an obstacle or a collision and no sideways detour is feasible; "
            "pass a feasible init= path"
        )
    return best


# -- the compiled solver ------------------------------------------------------------------

_COMPILED: dict = {}


def _program(method, max_iter, max_step):
    def run(prob, it0, tol):
        if method == "newton":
            s = _newton.newton(prob, it0, tol, max_iter, max_step)
        else:
            s = _lbfgs.lbfgs(prob, it0, tol, max_iter)
        return s.it, s.energy, s.gnorm, s.iteration, s.status, s.history

    return run


def compiled(prob, it0, tol, method, max_iter, max_step):
    """The compiled solver for this problem structure (built and timed once)."""
    args = (prob, it0, tol)
    leaves, treedef = jax.tree.flatten(args)
    key = (treedef, tuple((jnp.shape(a), jnp.result_type(a)) for a in leaves), method, max_iter, max_step)
    if key in _COMPILED:
        return _COMPILED[key], 0.0
    t0 = time.perf_counter()
    exe = jax.jit(_program(method, max_iter, max_step)).lower(*args).compile()
    _COMPILED[key] = exe
    return exe, time.perf_counter() - t0


def _default_max_step(prob):
    return None if isinstance(prob.manifold, (SE2, Euclidean)) else 0.5 * np.pi


def _initial_iterate(prob, init):
    if init is None:
        return feasible_start(prob)
    path = jnp.asarray(init, dtype=prob.start.dtype)
    expected = (prob.n_agents, prob.steps + 1, *prob.manifold.point_shape)
    if path.shape != expected:
        raise ValueError(f"init: expected shape {expected}, got {path.shape}")
    if not bool(jnp.all(jnp.isfinite(path))):
        raise ValueError("init: contains NaN or inf")
    M = prob.manifold
    on = jax.vmap(jax.vmap(lambda x: M.belongs(x, atol=1e-6)))(path)
    if not bool(jnp.all(on)):
        raise ValueError(f"init: some nodes are not points of {M!r}")
    if float(jnp.max(jax.vmap(M.dist)(path[:, 0], prob.start))) > 1e-8:
        raise ValueError("init: the first node of every agent must be its start")
    if prob.case in (1, 2):
        path = path.at[:, -1].set(prob.end)
    else:
        path = path.at[:, -1].set(jax.vmap(lambda s, x: s.project(M, x, iterations=30))(prob.end_set, path[:, -1]))
    it = tg.Iterate(path, _end_velocity_guess(prob, path))
    if not bool(_feasible(prob, it.path, it.v_end)):
        raise ValueError("init: the path is infeasible (a node is inside an obstacle or in collision)")
    return it


def solve(prob: Problem, init=None, method="newton", tol=1e-9, max_iter=200, max_step="auto") -> Solution:
    """Minimise J_h (DESIGN.md §2) for ``prob``.

    Args:
      prob: the ``Problem``.
      init: None (a feasible start is built) or a path shaped like ``sol.path``.
      method: ``"newton"`` (banded Levenberg–Marquardt Newton) or ``"lbfgs"``.
      tol: stop when max_k ‖Riemannian gradient at node k‖ / h ≤ tol.
      max_iter: iteration limit.
      max_step: cap on the tangent step of one node ("auto": π/2 on curved spaces).

    Returns:
      A ``Solution``; ``converged`` is False whenever tol was not reached.
    """
    if method not in ("newton", "lbfgs"):
        raise ValueError(f"method: expected 'newton' or 'lbfgs', got {method!r}")
    if int(max_iter) != max_iter or max_iter < 1:
        raise ValueError(f"max_iter: must be a positive integer, got {max_iter!r}")
    if not float(tol) > 0:
        raise ValueError(f"tol: must be > 0, got {tol!r}")
    if max_step == "auto":
        max_step = _default_max_step(prob)
    it0 = _initial_iterate(prob, init)
    tol_arr = jnp.asarray(tol, dtype=prob.start.dtype)
    exe, compile_time = compiled(prob, it0, tol_arr, method, int(max_iter), max_step)
    t0 = time.perf_counter()
    it, J, gn, k, status, history = jax.block_until_ready(exe(prob, it0, tol_arr))
    solve_time = time.perf_counter() - t0
    code = int(status)
    path_ok = bool(jnp.all(jnp.isfinite(it.path)))
    return Solution(
        path=it.path,
        times=prob.times,
        energy=J,
        converged=(code in _CONVERGED_CODES) and path_ok and bool(jnp.isfinite(J)),
        iterations=int(k),
        grad_norm=float(gn),
        status=STATUS[code],
        end_velocity=it.v_end,
        history=np.asarray(history)[: int(k) + 1],
        compile_time=compile_time,
        solve_time=solve_time,
        problem=prob,
        method=method,
    )
