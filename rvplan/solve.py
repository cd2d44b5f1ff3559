"""``rv.solve``: initial path, the compiled solver, and the ``Solution`` it returns."""

from __future__ import annotations

import dataclasses
import time

import jax
import jax.numpy as jnp
import numpy as np

from . import _programs
from ._programs import program
from .energy import agent_kinetic, energy_of_path, trapezoid_weights
from .manifolds import SE2, Euclidean
from .problem import Problem, _is_concrete
from .solvers import lbfgs as _lbfgs
from .solvers import newton as _newton
from .solvers import newton_cg as _newton_cg
from .solvers import tangent as tg
from .verify import segments_clear

STATUS = {
    _newton.RUNNING: "running",
    _newton.CONVERGED: "converged",
    # the gradient's rounding floor (~ eps / h⁴) lies above tol: minimiser to working precision
    _newton.AT_FLOOR: "converged: rounding floor",
    _newton.MAX_ITER: "max_iter",
    _newton.STEP_FAILED: "step failed",
    _newton.NON_FINITE: "non-finite",
    # every step the solver tried would carry a segment through an obstacle or another agent
    # between nodes (feasible at the nodes only): the grid is too coarse for the barriers
    _newton.BLOCKED: "blocked between nodes (refine steps)",
}
_CONVERGED_CODES = (_newton.CONVERGED, _newton.AT_FLOOR)
# a stationary path whose segments (not nodes) cross an obstacle or each other
UNCERTIFIED = "infeasible between nodes"


def _certified(prob, path) -> bool:
    """Clearance along dense points of every segment (``rv.clearance``); trivially true
    without obstacles and collisions."""
    if not prob.obstacles and prob.collision is None:
        return True
    from .verify import clearance

    return clearance(prob, path).feasible


@dataclasses.dataclass
class Solution:
    """Result of ``rv.solve``.

    Attributes:
      path: (n_agents, steps + 1, *point_shape).
      times: (steps + 1,).
      energy: J_h at ``path``.
      converged: True only when ``grad_norm <= tol`` (or the rounding floor is reached) at a
        path that is certified clear along dense points of every segment (``rv.clearance``);
        the solvers accept no step whose segments cross an obstacle or another agent, and a
        solve stopped by that has status "blocked between nodes (refine steps)".
      iterations: solver iterations (Newton: accepted and rejected steps).
      grad_norm: max_k ‖Riemannian gradient at node k‖ / h.
      status: why the solver stopped.
      end_velocity: (n_agents, *point_shape): v_N (free in cases 1 and 3).
      history: per-iteration (energy, grad_norm, step length) rows (NaN after the end).
      compile_time, solve_time: seconds (compile only on the first call of a structure).
      problem: the Problem solved.
      alternatives: with ``init="multistart"``, the other distinct local solutions found
        (``Solution`` objects, lowest energy first); empty otherwise.
      method: the solver that ran ("newton" banded, "newton-cg", "lbfgs").
      cg_iterations, capacity, capacity_grown: Newton–CG only: CG steps in all, neighbour
        slots per agent at the end, and the capacities it grew to on overflow.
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
    alternatives: tuple = ()
    cg_iterations: int = 0
    capacity: int | None = None
    capacity_grown: tuple = ()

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


@program
def _feasible(prob, path, v_end):
    """Finite J_h at the nodes and clear along dense points of every segment."""
    return jnp.isfinite(energy_of_path(prob, path, v_end)) & segments_clear(prob, path)


def _pairs_listed(prob) -> bool:
    from .neighbors import DENSE_MAX_AGENTS

    return prob.collision is not None and prob.n_agents > DENSE_MAX_AGENTS


@program
def _feasible_listed(prob, path, v_end, nb):
    from . import neighbors as nbm
    from .verify import SEGMENT_SAMPLES, obstacles_clear

    J = energy_of_path(prob, path, v_end, nb)
    return jnp.isfinite(J) & obstacles_clear(prob, path) & nbm.segments_clear(prob, path, nb, SEGMENT_SAMPLES)


def _is_feasible(prob, path, v_end) -> bool:
    """Finite J_h at the nodes and clear along dense points of every segment.

    Many agents: the certificate itself (``rv.clearance``, through neighbour lists, so memory
    stays linear in the number of agents), whose programs the solution's certificate reuses.
    Clear at the nodes means finite obstacle and collision barriers; only a user potential
    needs J_h evaluated.
    """
    if _pairs_listed(prob):
        from .verify import clearance

        if not clearance(prob, path).feasible:
            return False
        if prob.potential is None:
            return True
        from . import neighbors as nbm

        return bool(_feasible_listed(prob, path, v_end, nbm.solver_lists(prob, path)))
    return bool(_feasible(prob, path, v_end))


_AMPLITUDES = (0.05, 0.1, 0.2, 0.35, 0.5, 0.75, 1.0, 1.4)


def _bump_scale(prob, it):
    M, N = prob.manifold, prob.steps
    dtype = it.path.dtype
    bump = jnp.sin(jnp.pi * jnp.arange(N + 1) / N).astype(dtype)
    if isinstance(M, (SE2, Euclidean)):
        scale = jnp.maximum(jnp.max(jax.vmap(M.dist)(prob.start, it.path[:, -1])), 1e-3)
    else:
        scale = jnp.ones((), dtype)
    return bump, scale


@program
def _agent_detours(prob, it):
    """Every agent's own best sideways detour: (n, N + 1, *ps).

    For each agent separately, the geodesic start and its sine-bump detours to both sides
    at every amplitude are scored by the agent's own terms of J_h (accelerations, velocity
    term, obstacles; +∞ where a segment crosses an obstacle) and the lowest is kept. Pairs
    are not looked at: the combination is checked as a whole afterwards. Linear in the
    number of agents, so it serves fleets where one side pattern for all cannot.
    """
    from .potentials import obstacles_value
    from .verify import SEGMENT_SAMPLES, _dense, _obstacle_clearance

    M = prob.manifold
    normals = _normals(prob, it.path)
    bump, scale = _bump_scale(prob, it)
    amps = jnp.asarray((0.0,) + _AMPLITUDES, it.path.dtype)
    w = jnp.concatenate([amps, -amps[1:]]) * scale  # (C,)

    def score(x0, v0, path, v_end):
        kin = agent_kinetic(prob, x0, v0, path, v_end)
        wk = trapezoid_weights(prob, path.dtype)
        pot = jnp.sum(wk * jax.vmap(lambda x: obstacles_value(M, prob.obstacles, x))(path)) if prob.obstacles else 0.0
        clear = jnp.all(_obstacle_clearance(prob, _dense(M, path[None], SEGMENT_SAMPLES)) > 0)
        return jnp.where(clear, kin + pot, jnp.inf)

    def agent(x0, v0, path, nrm, v_end):
        def cand(wc):
            tangent = nrm * (wc * bump).reshape((-1,) + (1,) * (nrm.ndim - 1))
            p = jax.vmap(M.exp)(path, tangent)
            p = p.at[0].set(path[0]).at[-1].set(path[-1])
            return p, score(x0, v0, p, v_end)

        ps, J = jax.vmap(cand)(w)
        return ps[jnp.argmin(jnp.where(jnp.isfinite(J), J, jnp.inf))]

    return jax.vmap(agent)(prob.start, prob.start_velocity, it.path, normals, it.v_end)


@program
def _detours(prob, it):
    """All sideways detours of the geodesic start, and their J_h: (C, n, N + 1, *ps), (C,)."""
    M, n = prob.manifold, prob.n_agents
    dtype = it.path.dtype
    normals = _normals(prob, it.path)
    bump, scale = _bump_scale(prob, it)
    alt = (-1.0) ** np.arange(n)
    patterns = jnp.asarray(np.stack([np.ones(n), -np.ones(n), alt, -alt]), dtype)  # (P, n)
    amps = jnp.asarray(_AMPLITUDES, dtype)
    w = (amps[:, None, None, None] * patterns[None, :, :, None]).reshape(-1, n, 1) * scale * bump  # (C, n, N + 1)

    def candidate(wc):
        tangent = normals * wc.reshape(wc.shape + (1,) * (normals.ndim - 2))
        path = jax.vmap(jax.vmap(M.exp))(it.path, tangent)
        path = path.at[:, 0].set(it.path[:, 0]).at[:, -1].set(it.path[:, -1])
        v_end = _end_velocity_guess(prob, path)
        J = jnp.where(segments_clear(prob, path), energy_of_path(prob, path, v_end), jnp.inf)
        return path, v_end, J

    return jax.vmap(candidate)(w)


_geodesic_start = program(geodesic_start)


def feasible_start(prob: Problem) -> tg.Iterate:
    """The geodesic start if feasible; otherwise the lowest-energy feasible sideways detour.

    Detours bend every agent's geodesic by a sine bump along a normal of the path, with
    several amplitudes and several side patterns (all left, all right, alternating); among
    the feasible ones the one with the lowest J_h is returned, which keeps the start away
    from the barriers (a start that only just clears them makes the first Newton steps tiny).
    All candidates are built and evaluated in one compiled, vmapped program.
    """
    it = _geodesic_start(prob)
    if _is_feasible(prob, it.path, it.v_end):
        return it
    tried = 0
    if not _pairs_listed(prob):
        paths, v_ends, energies = _detours(prob, it)
        energies = np.asarray(energies)
        ok = np.isfinite(energies)
        tried = len(energies)
        if ok.any():
            best = int(np.argmin(np.where(ok, energies, np.inf)))
            return tg.Iterate(jax.device_put(np.asarray(paths)[best]), jax.device_put(np.asarray(v_ends)[best]))
    # every agent its own best detour (the many-agent start, and a last resort for few)
    path = _agent_detours(prob, it)
    own = tg.Iterate(path, _end_velocity_guess(prob, path))
    if _is_feasible(prob, own.path, own.v_end):
        return own
    raise ValueError(
        "init: the geodesic start crosses an obstacle or a collision and none of the "
        f"{tried + 1} sideways detours is clear along its segments; pass a feasible init= path"
    )


# -- the compiled solver ------------------------------------------------------------------


def _program(method, max_iter, max_step, capacity=None):
    if method == "newton-cg":

        def run_cg(prob, it0, tol, delta0, iter0, history0):
            s = _newton_cg.newton_cg(prob, it0, tol, max_iter, max_step, capacity, delta0, iter0, history0)
            return s.it, s.energy, s.gnorm, s.iteration, s.status, s.history, s.delta, s.need, s.cg_total

        return run_cg

    def run(prob, it0, tol):
        if method == "newton":
            s = _newton.newton(prob, it0, tol, max_iter, max_step)
        else:
            s = _lbfgs.lbfgs(prob, it0, tol, max_iter)
        return s.it, s.energy, s.gnorm, s.iteration, s.status, s.history

    return run


def compiled(args, method, max_iter, max_step, batch_devices=None, capacity=None):
    """The compiled solver for these arguments' structure (built and timed once).

    ``args`` is ``(prob, it0, tol)``; with ``batch_devices`` set, prob and it0 carry a leading
    batch axis (sharded over that many devices) and the program is vmapped over it.
    """
    leaves, treedef = jax.tree.flatten(args)
    key = ("solver", treedef, tuple(_programs._leaf_key(a) for a in leaves), method, max_iter, max_step)
    key += (batch_devices, capacity)
    t0 = time.perf_counter()

    def build():
        program = _program(method, max_iter, max_step, capacity)
        if batch_devices is not None:
            program = jax.vmap(program, in_axes=(0, 0, None))
        return _programs.compile_lowered(jax.jit(program).lower(*args))

    exe, built = _programs.lookup(key, build)
    return exe, (time.perf_counter() - t0) if built else 0.0


METHODS = ("newton", "newton-banded", "newton-cg", "lbfgs")
#: ``method="newton"`` uses the banded Newton up to this many agents and Newton–CG above
CG_ABOVE_AGENTS = 16


def _check_solver_args(method, tol, max_iter):
    if method not in METHODS:
        raise ValueError(f"method: expected one of {', '.join(map(repr, METHODS))}, got {method!r}")
    if int(max_iter) != max_iter or max_iter < 1:
        raise ValueError(f"max_iter: must be a positive integer, got {max_iter!r}")
    if not float(tol) > 0:
        raise ValueError(f"tol: must be > 0, got {tol!r}")


def _outcome(prob, code, path, energy):
    """(converged, status) of a finished solve: a stopping code of success, finite values,
    and a path certified clear along its segments."""
    finite = bool(np.all(np.isfinite(np.asarray(path)))) and bool(np.isfinite(np.asarray(energy)))
    converged = (code in _CONVERGED_CODES) and finite
    if converged and not _certified(prob, path):
        return False, UNCERTIFIED
    return converged, STATUS[code]


def _default_max_step(prob):
    return None if isinstance(prob.manifold, (SE2, Euclidean)) else 0.5 * np.pi


@program
def _init_checked(prob, path):
    """A user's initial path in one program: whether it is finite, on M and starts at the
    start, and the path with its end node set (projected onto S when free) and its end
    velocities."""
    M = prob.manifold
    finite = jnp.all(jnp.isfinite(path))
    on = jnp.all(jax.vmap(jax.vmap(lambda x: M.belongs(x, atol=1e-6)))(path))
    start_gap = jnp.max(jax.vmap(M.dist)(path[:, 0], prob.start))
    if prob.case in (1, 2):
        path = path.at[:, -1].set(prob.end)
    else:
        path = path.at[:, -1].set(jax.vmap(lambda s, x: s.project(M, x, iterations=30))(prob.end_set, path[:, -1]))
    return finite, on, start_gap, path, _end_velocity_guess(prob, path)


def _initial_iterate(prob, init):
    if init is None:
        return feasible_start(prob)
    path = jnp.asarray(init, dtype=prob.start.dtype)
    expected = (prob.n_agents, prob.steps + 1, *prob.manifold.point_shape)
    if path.shape != expected:
        raise ValueError(f"init: expected shape {expected}, got {path.shape}")
    finite, on, start_gap, path, v_end = _init_checked(prob, path)
    if not bool(finite):
        raise ValueError("init: contains NaN or inf")
    if not bool(on):
        raise ValueError(f"init: some nodes are not points of {prob.manifold!r}")
    if float(start_gap) > 1e-8:
        raise ValueError("init: the first node of every agent must be its start")
    it = tg.Iterate(path, v_end)
    if not _is_feasible(prob, it.path, it.v_end):
        raise ValueError(
            "init: the path is infeasible (a node, or a segment between nodes, is inside an obstacle or in collision)"
        )
    return it


def solve(prob: Problem, init=None, method="newton", tol=1e-9, max_iter=200, max_step="auto") -> Solution:
    """Minimise J_h (DESIGN.md §2) for ``prob``.

    Args:
      prob: the ``Problem``.
      init: None (a feasible start is built), ``"multistart"`` (several feasible starts
        that pass obstacles and each other on different sides, solved in one batched program;
        the lowest-energy certified solution is returned, the others in ``sol.alternatives``)
        or a path shaped like ``sol.path``.
      method: ``"newton"`` (the banded Levenberg–Marquardt Newton up to
        ``CG_ABOVE_AGENTS`` agents, trust-region Newton–CG with neighbour lists above),
        ``"newton-banded"`` or ``"newton-cg"`` to choose, or ``"lbfgs"``.
      tol: stop when max_k ‖Riemannian gradient at node k‖ / h ≤ tol.
      max_iter: iteration limit.
      max_step: cap on the tangent step of one node ("auto": π/2 on curved spaces).

    Returns:
      A ``Solution``; ``converged`` is False whenever tol was not reached.

    Differentiable: under ``jax.grad``, ``jax.jvp``, ``jax.jit`` or ``jax.vmap`` (any traced
    array in ``prob``), the solve runs as one traced program and ``sol.path``,
    ``sol.end_velocity`` and ``sol.energy`` carry derivatives with respect to every array of
    the problem by the implicit function theorem at the solution (``rvplan.implicit``: one
    banded solve per tangent or cotangent, no unrolled iterations). ``converged`` is then a
    traced boolean and ``status`` reads "traced".
    """
    _check_solver_args(method, tol, max_iter)
    if isinstance(init, str):
        if init != "multistart":
            raise ValueError(f"init: expected None, 'multistart' or a path, got {init!r}")
        return _multistart(prob, _batch_method(method), tol, max_iter, max_step)
    if max_step == "auto":
        max_step = _default_max_step(prob)
    if not _is_concrete((prob, init)):  # under jit / grad / jvp / vmap: the differentiable solve
        from .implicit import solve_traced

        method = _batch_method(method, "a traced (differentiated) solve")
        return solve_traced(prob, init, method, tol, max_iter, max_step)
    method = _resolve_method(method, prob)
    it0 = _initial_iterate(prob, init)
    tol_arr = jnp.asarray(tol, dtype=prob.start.dtype)
    extra = {}
    if method == "newton-cg":
        out = _solve_cg(prob, it0, tol_arr, max_iter, max_step)
        it, J, gn, k, status, history, compile_time, solve_time, extra = out
    else:
        exe, compile_time = compiled((prob, it0, tol_arr), method, int(max_iter), max_step)
        t0 = time.perf_counter()
        it, J, gn, k, status, history = jax.block_until_ready(exe(prob, it0, tol_arr))
        solve_time = time.perf_counter() - t0
    converged, label = _outcome(prob, int(status), it.path, J)
    return Solution(
        path=it.path,
        times=prob.times,
        energy=J,
        converged=converged,
        iterations=int(k),
        grad_norm=float(gn),
        status=label,
        end_velocity=it.v_end,
        history=np.asarray(history)[: int(k) + 1],
        compile_time=compile_time,
        solve_time=solve_time,
        problem=prob,
        method=method,
        **extra,
    )


def _resolve_method(method, prob):
    """The solver ``method`` names for this problem ("newton": banded up to CG_ABOVE_AGENTS)."""
    if method == "newton-banded":
        return "newton"
    if method == "newton":
        return "newton-cg" if prob.n_agents > CG_ABOVE_AGENTS else "newton"
    return method


def _batch_method(method, what="solve_batch"):
    """Batched and traced solves run the banded Newton (or L-BFGS)."""
    if method == "newton-cg":
        raise ValueError(f"method: 'newton-cg' is not available in {what} yet; use 'newton' (banded) or 'lbfgs'")
    return "newton" if method == "newton-banded" else method


def _capacity_for(count: int) -> int:
    """Slots per agent for a largest partner count: a power of two with room to spare."""
    return int(max(8, 2 ** np.ceil(np.log2(max(1.0, 1.25 * count)))))


def _solve_cg(prob, it0, tol_arr, max_iter, max_step):
    """Newton–CG, resumed with a larger neighbour capacity whenever a list overflows."""
    from . import neighbors as nbm

    capacity = None
    if _newton_cg.uses_lists(prob):
        capacity = _capacity_for(int(np.max(np.asarray(nbm.solver_lists(prob, it0.path).count))))
    dtype = prob.start.dtype
    # host arrays put on the device (jnp constructors would each compile a small program)
    delta = jax.device_put(np.asarray(-1.0, dtype))
    k = jax.device_put(np.asarray(0, jax.dtypes.canonicalize_dtype(np.int64)))
    history = jax.device_put(np.full((int(max_iter) + 1, 4), np.nan, dtype))
    it = it0
    compile_time = solve_time = 0.0
    cg_total, grown = 0, []
    while True:
        args = (prob, it, tol_arr, delta, k, history)
        exe, ct = compiled(args, "newton-cg", int(max_iter), max_step, capacity=capacity)
        compile_time += ct
        t0 = time.perf_counter()
        it, J, gn, k, status, history, delta, need, cg = jax.block_until_ready(exe(*args))
        solve_time += time.perf_counter() - t0
        cg_total += int(cg)
        if int(status) != _newton_cg.OVERFLOW:
            break
        capacity = _capacity_for(int(need))  # a list overflowed: grow, resume from the last accepted iterate
        grown.append(capacity)
    extra = {"cg_iterations": cg_total, "capacity": capacity, "capacity_grown": tuple(grown)}
    return it, J, gn, k, status, np.asarray(history)[:, :3], compile_time, solve_time, extra


@dataclasses.dataclass
class BatchSolution:
    """Result of ``rv.solve_batch``: the fields of ``Solution`` with a leading batch axis.

    ``status`` is a list of strings and ``problems`` the list of problems; ``sols[i]`` is the
    ``Solution`` of problem i and ``len(sols)`` the batch size.
    """

    path: jax.Array
    times: jax.Array
    energy: jax.Array
    converged: np.ndarray
    iterations: np.ndarray
    grad_norm: np.ndarray
    status: list
    end_velocity: jax.Array
    history: np.ndarray
    compile_time: float
    solve_time: float
    problems: list
    method: str = "newton"
    devices: int = 1

    def __len__(self):
        return len(self.problems)

    def __getitem__(self, i) -> Solution:
        k = int(self.iterations[i])
        return Solution(
            path=self.path[i],
            times=self.times[i],
            energy=self.energy[i],
            converged=bool(self.converged[i]),
            iterations=k,
            grad_norm=float(self.grad_norm[i]),
            status=self.status[i],
            end_velocity=self.end_velocity[i],
            history=self.history[i][: k + 1],
            compile_time=self.compile_time,
            solve_time=self.solve_time,
            problem=self.problems[i],
            method=self.method,
        )

    def __repr__(self):
        ok = int(np.sum(self.converged))
        return f"BatchSolution({len(self)} problems, {ok} converged, devices={self.devices})"


def _batch_sharding(batch):
    """Shard the batch axis over all devices (NamedSharding on a 1-D mesh), or None."""
    devices = jax.devices()
    if len(devices) < 2:
        return None, 1
    mesh = jax.sharding.Mesh(np.array(devices), ("batch",))
    return jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("batch")), len(devices)


def solve_batch(probs, init=None, method="newton", tol=1e-9, max_iter=200, max_step="auto") -> BatchSolution:
    """Solve many problems of one structure in one compiled, vmapped program.

    Args:
      probs: a list of ``Problem`` that differ only in array values (same manifold, steps,
        case, obstacle kinds, potential function, shapes).
      init: None (a feasible start per problem) or stacked paths (batch, *sol.path.shape).
      method, tol, max_iter, max_step: as in ``rv.solve``.

    Every problem keeps its own convergence mask and status inside the while loop: a
    finished problem stops changing and a failing one does not affect the others. The batch
    axis is sharded over ``jax.devices()`` (padded to a multiple of the device count by
    repeating the last problem), so the same call uses every GPU of a machine. For several
    hosts, call ``jax.distributed.initialize()`` first on every host: ``jax.devices()`` then
    lists all of them and the same sharding spans the cluster.

    Returns:
      A ``BatchSolution``.
    """
    probs = list(probs)
    if not probs or not all(isinstance(p, Problem) for p in probs):
        raise ValueError("probs: expected a non-empty list of rv.Problem")
    _check_solver_args(method, tol, max_iter)
    method = _batch_method(method)
    first = jax.tree.structure(probs[0])

    def shapes(p):
        return [(jnp.shape(a), jnp.result_type(a)) for a in jax.tree.leaves(p)]

    shapes0 = shapes(probs[0])
    for i, p in enumerate(probs[1:], 1):
        if jax.tree.structure(p) != first or shapes(p) != shapes0:
            raise ValueError(
                f"probs[{i}]: differs from probs[0] in structure (manifold, steps, case, obstacles, "
                "potential or array shapes); solve_batch needs problems that differ only in values"
            )
    B = len(probs)
    if max_step == "auto":
        max_step = _default_max_step(probs[0])
    if not (_is_concrete(probs) and _is_concrete(init)):  # traced: the differentiable solve, vmapped
        from .implicit import solve_batch_traced

        return solve_batch_traced(probs, init, method, tol, max_iter, max_step)
    if init is not None:
        init = np.asarray(init)
        expected = (B, probs[0].n_agents, probs[0].steps + 1, *probs[0].manifold.point_shape)
        if init.shape != expected:
            raise ValueError(f"init: expected shape {expected}, got {init.shape}")
    its = []
    for i, p in enumerate(probs):
        try:
            its.append(_initial_iterate(p, None if init is None else init[i]))
        except ValueError as e:  # say which problem has no feasible start
            raise ValueError(f"probs[{i}]: {e}") from None
    sharding, ndev = _batch_sharding(B)
    pad = (-B) % ndev
    stack = lambda *xs: jnp.stack(xs)  # noqa: E731
    prob_b = jax.tree.map(stack, *(probs + [probs[-1]] * pad))
    it_b = jax.tree.map(stack, *(its + [its[-1]] * pad))
    tol_arr = jnp.asarray(tol, dtype=probs[0].start.dtype)
    if sharding is not None:
        prob_b, it_b = jax.device_put((prob_b, it_b), sharding)
    args = (prob_b, it_b, tol_arr)
    exe, compile_time = compiled(args, method, int(max_iter), max_step, batch_devices=ndev)
    t0 = time.perf_counter()
    it, J, gn, k, status, history = jax.block_until_ready(exe(*args))
    solve_time = time.perf_counter() - t0
    it, J, gn, k, status, history = jax.tree.map(lambda a: a[:B], (it, J, gn, k, status, history))
    codes = np.asarray(status)
    outcomes = [_outcome(p, int(codes[i]), it.path[i], J[i]) for i, p in enumerate(probs)]
    converged = np.array([c for c, _ in outcomes])
    labels = [lab for _, lab in outcomes]
    return BatchSolution(
        path=it.path,
        times=jnp.stack([p.times for p in probs]),
        energy=J,
        converged=converged,
        iterations=np.asarray(k),
        grad_norm=np.asarray(gn),
        status=labels,
        end_velocity=it.v_end,
        history=np.asarray(history),
        compile_time=compile_time,
        solve_time=solve_time,
        problems=probs,
        method=method,
        devices=ndev,
    )


# -- multistart ---------------------------------------------------------------------------

#: starts of a multistart solve: the geodesic one (where feasible) and the best detour of
#: each side pattern; a fixed count, so one compiled program serves every problem of a structure
MULTISTARTS = 5


def multistart_inits(prob: Problem) -> np.ndarray:
    """Feasible starts that pass obstacles and each other on different sides: (5, *sol.path.shape).

    The geodesic start where it is feasible, and for each side pattern of the detours (all
    agents left, all right, alternating, the opposite alternation) its lowest-energy
    feasible detour. Missing ones are filled with repeats (solved, then merged).
    """
    it = _geodesic_start(prob)
    paths, _, energies = _detours(prob, it)
    E = np.asarray(energies).reshape(len(_AMPLITUDES), -1)  # (amplitude, pattern)
    starts = []
    if bool(_feasible(prob, it.path, it.v_end)):
        starts.append(np.asarray(it.path))
    for p in range(E.shape[1]):
        col = np.where(np.isfinite(E[:, p]), E[:, p], np.inf)
        if np.isfinite(col).any():
            starts.append(np.asarray(paths[int(np.argmin(col)) * E.shape[1] + p]))
    if not starts:
        raise ValueError(
            "init: no feasible start for a multistart: the geodesic start and every sideways detour cross an "
            "obstacle or a collision; pass a feasible init= path"
        )
    starts = starts[:MULTISTARTS]
    starts += [starts[0]] * (MULTISTARTS - len(starts))
    return np.stack(starts)


def _multistart(prob, method, tol, max_iter, max_step):
    sols = solve_batch(
        [prob] * MULTISTARTS, init=multistart_inits(prob), method=method, tol=tol, max_iter=max_iter, max_step=max_step
    )
    # lowest energy first among the certified solutions, then the rest; merge duplicates
    order = sorted(range(len(sols)), key=lambda i: (not sols.converged[i], float(sols.energy[i])))
    distinct = []
    for i in order:
        path = np.asarray(sols.path[i])
        if any(np.max(np.abs(path - np.asarray(sols.path[j]))) < 1e-6 for j in distinct):
            continue
        distinct.append(i)
    best, *others = [sols[i] for i in distinct]
    return dataclasses.replace(best, alternatives=tuple(others))
