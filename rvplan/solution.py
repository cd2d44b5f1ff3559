"""What a solve returns: ``Solution``, ``BatchSolution``, and what "converged" means.

Both are frozen pytree dataclasses (``_pytree``): their arrays are leaves and their labels
and timings static, so a traced solve (under ``jit``, ``grad``, ``vmap``) returns a
``Solution`` of tracers that can leave a ``jax.jit``, and ``BatchSolution[i]`` is a tree map
over its batched fields.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from ._pytree import is_concrete, pytree_dataclass, static_field
from .clearance import certified_all
from .solvers.status import LABELS, UNCERTIFIED, success


def converged(code, energy, path, clear):
    """What "converged" means, the one definition used concretely and traced: the solver
    stopped with success (tol reached, or the rounding floor), J_h and the path are finite,
    and ``clear()`` holds, the path is clear along its segments (concretely the certificate
    ``rv.clearance``, called only when the rest holds; traced, the solvers' segment test)."""
    if is_concrete((code, energy, path)):
        finite = bool(np.isfinite(np.asarray(energy))) and bool(np.all(np.isfinite(np.asarray(path))))
        return bool(success(int(code))) and finite and bool(clear())
    return success(code) & jnp.isfinite(energy) & jnp.all(jnp.isfinite(path)) & clear()


def outcome(prob, code, path, energy) -> tuple[bool, str]:
    """(converged, status label) of a finished concrete solve: a solver that succeeded at a
    path the certificate rejects is not converged and says so (``UNCERTIFIED``)."""
    return outcomes([prob], [code], [path], [energy])[0]


def outcomes(probs, codes, paths, energies, prob_b=None) -> list[tuple[bool, str]]:
    """``outcome`` of each solve of a batch (problems of one structure; ``prob_b``: them
    stacked, or None): the paths of those that succeeded certified together
    (``clearance.certified_all``)."""
    solved = [converged(c, e, x, lambda: True) for c, e, x in zip(codes, energies, paths)]
    todo = [b for b, ok in enumerate(solved) if ok]
    every = len(todo) == len(probs)
    clear = {}
    if todo:
        chosen = paths if every else [paths[b] for b in todo]
        ok = certified_all([probs[b] for b in todo], chosen, prob_b if every else None)
        clear = dict(zip(todo, ok))
    out = []
    for b, (ok, code) in enumerate(zip(solved, codes)):
        out.append((False, UNCERTIFIED) if ok and not clear[b] else (ok, LABELS[int(code)]))
    return out


def result_fields(out, prob) -> dict:
    """The fields of a ``Solution`` that a solver's ``Result`` gives (on a product the path
    and end velocities as tuples of the factors', ``Problem.unpacked``)."""
    return {
        "path": prob.unpacked(out.it.path),
        "energy": out.energy,
        "iterations": out.iterations,
        "grad_norm": out.gnorm,
        "end_velocity": prob.unpacked(out.it.v_end),
        "history": out.history,
    }


@dataclasses.dataclass(frozen=True, eq=False)
class _PerProblem:
    """The fields a solve has per problem (``BatchSolution`` holds them with a batch axis)."""

    path: jax.Array
    times: jax.Array
    energy: jax.Array
    converged: bool
    iterations: int
    grad_norm: float
    status: str = static_field()
    end_velocity: jax.Array
    history: np.ndarray
    compile_time: float = static_field()
    solve_time: float = static_field()


@pytree_dataclass(eq=False)
class Solution(_PerProblem):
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
      status: why the solver stopped (``solvers.status.LABELS``; "traced" in a traced solve).
      end_velocity: (n_agents, *point_shape): v_N (free in cases 1 and 3).
      history: per-iteration (energy, grad_norm, step length) rows (NaN after the end);
        Newton–CG adds CG steps, the trust radius, the ratio ρ of actual to predicted decrease
        (−∞: an infeasible trial), 1 where CG stopped on the boundary, and why a trial was
        infeasible (1 at a node, 2 an obstacle between nodes, 3 a pair between nodes; 0 not).
      compile_time, solve_time: seconds: building the solver program (tracing and compiling it,
        or loading it from the disk cache; 0 once a process holds it; of a compile that ran
        while a user's start was checked, only the wait after the check) and running it.
      problem: the Problem solved.
      method: the solver that ran ("newton" banded, "newton-cg", "lbfgs").
      alternatives: with ``init="multistart"``, the other distinct local solutions found
        (``Solution`` objects, lowest energy first); empty otherwise.
      cg_iterations, capacity, capacity_grown: Newton–CG only: CG steps in all, neighbour
        slots per agent at the end, and the capacities it grew to on overflow.
    """

    problem: object
    method: str = static_field(default="newton")
    alternatives: tuple = ()
    cg_iterations: int = static_field(default=0)
    capacity: int | None = static_field(default=None)
    capacity_grown: tuple = static_field(default=())

    def __repr__(self):
        return (
            f"Solution(status={self.status!r}, energy={float(self.energy):.10g}, iterations={self.iterations}, "
            f"grad_norm={float(self.grad_norm):.3g}, path.shape={jax.tree.map(jnp.shape, self.path)})"
        )


#: the fields of ``Solution`` that ``BatchSolution`` carries with a leading batch axis
BATCHED = tuple(f.name for f in dataclasses.fields(_PerProblem) if not f.metadata.get("static", False))


@pytree_dataclass(eq=False)
class BatchSolution(_PerProblem):
    """Result of ``rv.solve_batch``: the fields of ``Solution`` with a leading batch axis
    (``BATCHED``; the timings are the batch's).

    ``status`` holds one label per problem and ``problems`` the problems; ``sols[i]`` is the
    ``Solution`` of problem i and ``len(sols)`` the batch size.
    """

    problems: tuple
    method: str = static_field(default="newton")
    devices: int = static_field(default=1)

    def __len__(self):
        return len(self.problems)

    def __getitem__(self, i) -> Solution:
        one = jax.tree.map(lambda a: a[i], {name: getattr(self, name) for name in BATCHED})
        if is_concrete(one):
            k = int(one["iterations"])
            one.update(
                converged=bool(one["converged"]), iterations=k, grad_norm=float(one["grad_norm"]),
                history=one["history"][: k + 1],
            )  # fmt: skip
        return Solution(
            **one,
            status=self.status[i],
            compile_time=self.compile_time,
            solve_time=self.solve_time,
            problem=self.problems[i],
            method=self.method,
        )

    def __repr__(self):
        ok = int(np.sum(np.asarray(self.converged)))
        return f"BatchSolution({len(self)} problems, {ok} converged, devices={self.devices})"


__all__ = ["BATCHED", "BatchSolution", "Solution", "converged", "outcome", "result_fields"]
