"""``rv.solve`` and ``rv.solve_batch``: the method, the compiled solver programs, the outcome.

A concrete solve builds its first iterate (``starts.initial``), runs the solver's program
(compiled once per problem structure, kept in the bounded cache of ``_programs``) and turns
the solver's ``Result`` into a ``Solution`` whose ``converged`` the certificate confirms
(``solution.outcome``). A traced solve (a problem under ``jit``, ``grad``, ``vmap``) is
``implicit.solve_traced``: the same solver in the enclosing program, differentiated by the
implicit function theorem.
"""

from __future__ import annotations

import dataclasses
import time

import jax
import jax.numpy as jnp
import numpy as np

from . import _programs
from . import neighbors as nbm
from ._pytree import is_concrete, stack
from .clearance import prefetch
from .implicit import solve_batch_traced, solve_traced
from .manifolds import SE2, Euclidean
from .problem import Problem, batch_times, check_path
from .solution import BatchSolution, Solution, outcome, outcomes, result_fields
from .solvers import minimise, newton_cg
from .solvers.linalg import solve_written_out
from .solvers.status import OVERFLOW
from .starts import MULTISTARTS, check_segments, deferred_check, initial, initials, multistart_inits

METHODS = ("newton", "newton-banded", "newton-cg", "lbfgs")
#: ``method="newton"`` uses the banded Newton up to this many agents and Newton–CG above
CG_ABOVE_AGENTS = 16


def _check_options(method, tol, max_iter):
    if method not in METHODS:
        raise ValueError(f"method: expected one of {', '.join(map(repr, METHODS))}, got {method!r}")
    if int(max_iter) != max_iter or max_iter < 1:
        raise ValueError(f"max_iter: must be a positive integer, got {max_iter!r}")
    if not float(tol) > 0:
        raise ValueError(f"tol: must be > 0, got {tol!r}")


def resolve_method(method: str, prob: Problem, where: str | None = None) -> str:
    """The solver ("newton", "newton-cg" or "lbfgs") that ``method`` names for ``prob``.

    ``"newton"`` is the banded Newton up to ``CG_ABOVE_AGENTS`` agents and Newton–CG above;
    ``"newton-banded"`` forces the banded one. Batched and traced solves (``where`` names
    which) run the banded Newton or L-BFGS.
    """
    if where is not None:
        if method == "newton-cg":
            raise ValueError(f"method: 'newton-cg' is not available in {where} yet; use 'newton' (banded) or 'lbfgs'")
        return "newton" if method == "newton-banded" else method
    if method == "newton-banded":
        return "newton"
    if method == "newton":
        return "newton-cg" if prob.n_agents > CG_ABOVE_AGENTS else "newton"
    return method


def _max_step(prob, max_step):
    """The cap on a node's tangent step: "auto" is π/2 on curved spaces, none on flat ones."""
    if max_step != "auto":
        return max_step
    return None if isinstance(prob.manifold, (SE2, Euclidean)) else 0.5 * np.pi


def _loop_passes(solver, prob) -> bool:
    """Whether a solver's program keeps XLA's optional loop passes (``_programs.LOOP_PASSES``):
    not Newton–CG's (nested loops; 128 dense rings' compile 6.2 -> 4.9 s, the solve
    unchanged), nor the banded Newton's whose blocks are factorised by written-out
    arithmetic (``linalg.solve_written_out``; the sphere example at
    N = 128: compile 10.0 -> 6.8 s, the warm solve 7.6 vs 7.5 ms); the banded Newton with
    LAPACK's factors keeps them (the sphere demo's warm solve was 6.6 -> 7.6 ms without them)."""
    if solver == "newton-cg":
        return False
    return not (solver == "newton" and solve_written_out(prob.n_agents * prob.manifold.dim))


def _tree_reductions(solver, batched: bool) -> bool:
    """Whether a solver's program keeps XLA's tree reductions (``_programs.TREE_REDUCTION_PASS``):
    not the unbatched banded Newton's (at N = 128 with the small loops the paper's example's
    warm solves 6-18 % faster, the passing one's 1-9 %, the same iterations); the rest keep them (batches and
    Newton–CG measured no gain; L-BFGS not measured)."""
    return not (solver == "newton" and not batched)


def compiled(args, solver, max_iter, max_step, batch_devices=None, capacity=None, background=False):
    """The compiled program of ``solver`` for these arguments' structure (built and timed
    once): ``args`` is ``(prob, it0, tol)``, plus a ``newton_cg.Resume`` for Newton–CG;
    with ``batch_devices`` set, prob and it0 carry a leading batch axis (sharded over that
    many devices) and the program is vmapped over it; ``background``: compiled by
    a ``_programs`` worker thread (the program may be a ``Pending`` one, the seconds those of
    its trace and lowering). Returns (program, build seconds)."""
    leaves, treedef = jax.tree.flatten(args)
    parts = (solver, max_iter, max_step, batch_devices, capacity)
    small = _programs.small_loop_bytes()  # (the factorisation's kind, ``linalg.solve_written_out``)
    key = ("solver", treedef, tuple(_programs.leaf_key(a) for a in leaves), small, *parts)
    t0 = time.perf_counter()

    def build():
        def run(prob, it0, tol, *resume):
            options = {"capacity": capacity, "resume": resume[0]} if solver == "newton-cg" else {}
            if solver == "newton":
                options["batched"] = batch_devices is not None
            return minimise(solver, prob, it0, tol, max_iter, max_step, **options)

        if batch_devices is not None:
            run = jax.vmap(run, in_axes=(0, 0, None))
        loops = _loop_passes(solver, args[0])
        reductions = _tree_reductions(solver, batch_devices is not None)
        name = f"rvplan.solvers.{solver}"
        return _programs.build(
            run, args, name=name, parts=parts, loops=loops, reductions=reductions, background=background
        )

    exe, built = _programs.lookup(key, build)
    return exe, (time.perf_counter() - t0) if built else 0.0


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
    _check_options(method, tol, max_iter)
    if isinstance(init, str):
        if init != "multistart":
            raise ValueError(f"init: expected None, 'multistart' or a path, got {init!r}")
        return _multistart(prob, method, tol, max_iter, max_step)
    max_step = _max_step(prob, max_step)
    if not is_concrete((prob, init)):  # under jit / grad / jvp / vmap: the differentiable solve
        solver = resolve_method(method, prob, "a traced (differentiated) solve")
        return solve_traced(prob, init, solver, tol, max_iter, max_step)
    solver = resolve_method(method, prob)
    # many agents from a user's path: its check along the segments (the certificate) waits
    # until the solver is traced, and runs while the solver compiles (``_solve_cg``)
    deferred = solver == "newton-cg" and deferred_check(prob, init)
    it0 = initial(prob, init, segments=not deferred)
    tol_arr = jax.device_put(np.asarray(tol, dtype=prob.start.dtype))  # no eager op
    if solver == "newton-cg":
        out, compile_time, solve_time, extra = _solve_cg(prob, it0, tol_arr, max_iter, max_step, deferred)
    else:
        exe, compile_time = compiled((prob, it0, tol_arr), solver, int(max_iter), max_step)
        t0 = time.perf_counter()
        out = jax.block_until_ready(exe(prob, it0, tol_arr))
        solve_time, extra = time.perf_counter() - t0, {}
    converged, label = outcome(prob, out.status, out.it.path, out.energy)
    k = int(out.iterations)
    fields = result_fields(out, prob) | {
        "iterations": k,
        "grad_norm": float(out.gnorm),
        # Newton–CG keeps its trust-region columns (newton_cg.HISTORY_COLUMNS)
        "history": np.asarray(out.history)[: k + 1, : (None if solver == "newton-cg" else 3)],
    }
    return Solution(
        **fields, times=prob.times, converged=converged, status=label, compile_time=compile_time,
        solve_time=solve_time, problem=prob, method=solver, **extra,
    )  # fmt: skip


def _capacity_for(count: int) -> int:
    """Slots per agent for a largest partner count: a quarter more, rounded up to a multiple
    of 4 (a power of two wasted up to 2.5×: 64 slots for 26 partners; multiples of 8 gave 40
    for 26 and 16 for 8, against 36 and 12: the 128 dense rings' warm solve 0.40-0.45 ->
    0.37-0.42 s with the same iterates. The pair work is proportional to the slots, and a solve
    whose lists outgrow them resumes with more)."""
    return int(max(4, 4 * np.ceil(1.25 * count / 4)))


def _solve_cg(prob, it0, tol_arr, max_iter, max_step, check=False):
    """Newton–CG, resumed with a larger neighbour capacity whenever a list overflows.

    ``check``: the start's segments are still to be checked (``starts.check_segments``, the
    certificate): the solver is traced and compiled in the background first, and the
    certificate's programs traced while it compiles and compiled beside it (``_programs``:
    why), then the start is checked while the solver still compiles."""
    capacity = None
    if newton_cg.uses_lists(prob):
        capacity = _capacity_for(nbm.solver_count(prob, it0.path))
    dtype = prob.start.dtype
    # host arrays put on the device (jnp constructors would each compile a small program)
    resume = newton_cg.Resume(
        delta=jax.device_put(np.asarray(-1.0, dtype)),
        iteration=jax.device_put(np.asarray(0, jax.dtypes.canonicalize_dtype(np.int64))),
        history=jax.device_put(np.full((int(max_iter) + 1, newton_cg.HISTORY_COLUMNS), np.nan, dtype)),
    )
    it = it0
    compile_time = solve_time = 0.0
    cg_total, grown = 0, []
    while True:
        args = (prob, it, tol_arr, resume)
        exe, ct = compiled(args, "newton-cg", int(max_iter), max_step, capacity=capacity, background=check)
        compile_time += ct
        if check:  # while the solver compiles
            prefetch(prob, it0.path)
            check_segments(prob, it0)
            check = False
        t0 = time.perf_counter()
        exe = _programs.wait(exe)
        compile_time += time.perf_counter() - t0  # (what of the compile the check did not hide)
        t0 = time.perf_counter()
        out = jax.block_until_ready(exe(*args))
        solve_time += time.perf_counter() - t0
        cg_total += int(out.stats["cg_steps"])
        if int(out.status) != OVERFLOW:
            break
        # a list overflowed: grow, resume from the last accepted iterate with the same radius
        capacity = _capacity_for(int(out.stats["need"]))
        grown.append(capacity)
        it, resume = out.it, newton_cg.Resume(out.stats["delta"], out.iterations, out.history)
    extra = {"cg_iterations": cg_total, "capacity": capacity, "capacity_grown": tuple(grown)}
    return out, compile_time, solve_time, extra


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
    repeating the last problem), so the same call uses every GPU of a machine. On a CPU, JAX
    makes one device (one core) unless ``jax.config.update("jax_num_cpu_devices", k)`` runs
    before JAX starts (README, "Batches on a CPU"). For several hosts, call
    ``jax.distributed.initialize()`` first on every host: ``jax.devices()`` then lists all of
    them and the same sharding spans the cluster. The starts are checked and the solutions
    certified batch-wise (``starts.initials``, ``clearance.clearances``).

    Returns:
      A ``BatchSolution``.
    """
    probs = list(probs)
    if not probs or not all(isinstance(p, Problem) for p in probs):
        raise ValueError("probs: expected a non-empty list of rv.Problem")
    _check_options(method, tol, max_iter)
    solver = resolve_method(method, probs[0], "solve_batch")
    first = jax.tree.structure(probs[0])

    def shapes(p):  # attributes, not jnp calls: 64 problems' checks were ~10 ms
        return [(np.shape(a), a.dtype if hasattr(a, "dtype") else np.result_type(a)) for a in jax.tree.leaves(p)]

    shapes0 = shapes(probs[0])
    for i, p in enumerate(probs[1:], 1):
        if jax.tree.structure(p) != first or shapes(p) != shapes0:
            raise ValueError(
                f"probs[{i}]: differs from probs[0] in structure (manifold, steps, case, obstacles, "
                "potential or array shapes); solve_batch needs problems that differ only in values"
            )
    B = len(probs)
    max_step = _max_step(probs[0], max_step)
    if not (is_concrete(probs) and is_concrete(init)):  # traced: the differentiable solve, vmapped
        return solve_batch_traced(probs, init, solver, tol, max_iter, max_step)
    if init is not None:
        init = np.asarray(check_path(probs[0], init, "init", batch=(B,)))
    prob_s = stack(probs)  # stacked once: the starts' check, the solver and the certificates
    it_b = initials(probs, init, prob_s)
    sharding, ndev = _batch_sharding(B)
    pad = (-B) % ndev
    prob_b = prob_s
    if pad:  # repeats of the last problem (only with several devices: sharded below)
        prob_b, it_b = jax.tree.map(
            lambda a: np.concatenate([a, np.repeat(np.asarray(a)[-1:], pad, 0)]), (prob_s, it_b)
        )
    tol_arr = jnp.asarray(tol, dtype=probs[0].start.dtype)
    if sharding is not None:
        prob_b, it_b = jax.device_put((prob_b, it_b), sharding)
    args = (prob_b, it_b, tol_arr)
    exe, compile_time = compiled(args, solver, int(max_iter), max_step, batch_devices=ndev)
    t0 = time.perf_counter()
    out = jax.block_until_ready(exe(*args))
    solve_time = time.perf_counter() - t0
    out = jax.tree.map(lambda a: a[:B], out)
    codes = np.asarray(out.status)
    results = outcomes(probs, codes, np.asarray(out.it.path), np.asarray(out.energy), prob_s)
    fields = result_fields(out, probs[0]) | {
        "iterations": np.asarray(out.iterations),
        "grad_norm": np.asarray(out.gnorm),
        "history": np.asarray(out.history),
    }
    return BatchSolution(
        **fields, times=batch_times(probs), converged=np.array([c for c, _ in results]),
        status=tuple(label for _, label in results), compile_time=compile_time, solve_time=solve_time,
        problems=tuple(probs), method=solver, devices=ndev,
    )  # fmt: skip


def _multistart(prob, method, tol, max_iter, max_step):
    sols = solve_batch(
        [prob] * MULTISTARTS, init=multistart_inits(prob), method=method, tol=tol, max_iter=max_iter, max_step=max_step
    )
    # lowest energy first among the certified solutions, then the rest; merge duplicates
    order = sorted(range(len(sols)), key=lambda i: (not sols.converged[i], float(sols.energy[i])))
    distinct = []
    for i in order:
        flat = lambda j: np.asarray(check_path(prob, sols[j].path))  # noqa: E731 (packed on a product)
        path = flat(i)
        if any(np.max(np.abs(path - flat(j))) < 1e-6 for j in distinct):
            continue
        distinct.append(i)
    best, *others = [sols[i] for i in distinct]
    return dataclasses.replace(best, alternatives=tuple(others))


__all__ = ["CG_ABOVE_AGENTS", "METHODS", "compiled", "resolve_method", "solve", "solve_batch"]
