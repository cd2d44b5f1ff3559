"""Convergence studies: one continuous problem solved at several N, and how its numbers converge.

A client of ``rv.solve`` and ``rv.residual``: for N₁ < N₂ < … (each dividing the next) it
reports J_h, the EL and natural boundary residuals, and the change of the path and of J_h
to the next finer N, with the orders fitted on log–log axes (``rv.plot(study)`` draws them).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from ._programs import program
from .problem import check_path
from .solve import solve
from .verify import residual


@dataclasses.dataclass
class ConvergenceStudy:
    """Solutions of one problem at several N and how their numbers converge.

    Attributes:
      steps: the N's, increasing.
      rows: one dict per N: "steps", "h", "energy", "status", "iterations", "grad_norm",
        "el_max", every key of ``Report.boundary``, and "path_change" / "energy_change"
        (max node distance / |ΔJ_h| to the next finer N at the common times; None on the
        last row).
      orders: fitted slope of log(quantity) against log(h) for "el_max", "path_change",
        "energy_change" and each boundary residual (None where a quantity is at rounding
        level or not positive).
      solutions, reports: the ``Solution`` and ``Report`` of every N.
    """

    steps: list
    rows: list
    orders: dict
    solutions: list
    reports: list

    def table(self) -> str:
        """The rows and the fitted orders as fixed-width text."""
        keys = ["steps", "energy", "iterations", "grad_norm", "el_max", "path_change", "energy_change"]
        keys += [k for k in self.rows[0] if k not in keys + ["h", "status"]]
        width = {k: max(len(k), 12) for k in keys}
        lines = ["  ".join(k.rjust(width[k]) for k in keys)]
        for r in self.rows:
            cells = []
            for k in keys:
                v = r.get(k)
                if v is None:
                    s = "—"
                elif k in ("steps", "iterations"):
                    s = str(v)
                elif k == "energy":
                    s = f"{v:.10g}"
                else:
                    s = f"{v:.3e}"
                cells.append(s.rjust(width[k]))
            lines.append("  ".join(cells))
        order_cells = []
        for k in keys:
            o = self.orders.get(k)
            order_cells.append(("order" if k == "steps" else ("—" if o is None else f"{o:.2f}")).rjust(width[k]))
        lines.append("  ".join(order_cells))
        return "\n".join(lines)

    def __str__(self):
        return self.table()


def _fit(h, values, floor=1e-13):
    v = np.asarray([np.nan if x is None else x for x in values], dtype=float)
    ok = np.isfinite(v) & (v > floor)
    if ok.sum() < 2:
        return None
    return float(np.polyfit(np.log(np.asarray(h)[ok]), np.log(v[ok]), 1)[0])


def refined(prob, path, factor: int):
    """A path (n, N + 1, *ps) (or a product's tuple) with every geodesic segment cut into
    ``factor`` equal pieces: (n, factor·N + 1, *ps), packed. Its nodes lie on the segments
    of ``path``, so it is clear wherever ``path`` is proven clear."""
    return _refined(prob, check_path(prob, path), factor)


@program(static_argnames=("factor",), once=True)
def _refined(prob, path, factor):
    """``refined`` of a checked path, as one program (op by op its vmapped exp and log were
    dispatched, and the first time compiled, an operation at a time)."""
    M = prob.manifold
    s = jnp.arange(factor, dtype=path.dtype) / factor
    along = jax.vmap(jax.vmap(lambda x, y: jax.vmap(lambda t: M.exp(x, t * M.log(x, y)))(s)))
    pieces = along(path[:, :-1], path[:, 1:])  # (n, N, factor, *ps)
    fine = pieces.reshape((path.shape[0], -1) + path.shape[2:])
    return jnp.concatenate([fine, path[:, -1:]], axis=1)


def convergence_study(make_problem, steps, follow=False, **solve_kwargs) -> ConvergenceStudy:
    """Solve ``make_problem(N)`` for every N in ``steps`` and measure the convergence.

    Args:
      make_problem: N ↦ ``Problem`` with ``steps=N`` (same continuous problem for all N).
      steps: increasing N's, each dividing the next (so that paths compare at common nodes).
      follow: start each finer N from the coarser solution ``refined`` (instead of the
        feasible start), so that every N converges to the same local minimum where the
        problem has several (barriers around which agents can pass on either side).
      **solve_kwargs: passed to ``rv.solve`` (default ``tol=1e-11``).

    Returns:
      A ``ConvergenceStudy``; ``print(study)`` shows the table, ``rv.plot(study)`` the figure.
    """
    steps = [int(N) for N in steps]
    if len(steps) < 2:
        raise ValueError(f"steps: need at least two values of N, got {steps}")
    for a, b in zip(steps, steps[1:]):
        if not (b > a and b % a == 0):
            raise ValueError(f"steps: each N must divide the next and be smaller, got {steps}")
    solve_kwargs.setdefault("tol", 1e-11)
    solutions, reports = [], []
    for N in steps:
        prob = make_problem(N)
        if prob.steps != N:
            raise ValueError(f"make_problem: make_problem({N}) returned a problem with steps={prob.steps}")
        if follow and solutions and solutions[-1].converged:
            previous = solutions[-1]
            init = refined(previous.problem, previous.path, N // previous.problem.steps)
            sol = solve(prob, init=init, **solve_kwargs)
        else:
            sol = solve(prob, **solve_kwargs)
        solutions.append(sol)
        reports.append(residual(sol))
    rows = []
    for i, (N, sol, rep) in enumerate(zip(steps, solutions, reports)):
        row = {
            "steps": N,
            "h": float(sol.problem.h),
            "energy": float(sol.energy),
            "status": sol.status,
            "iterations": sol.iterations,
            "grad_norm": sol.grad_norm,
            "el_max": rep.el_max,
            **rep.boundary,
            "path_change": None,
            "energy_change": None,
        }
        if i + 1 < len(steps):
            finer = solutions[i + 1]
            M = sol.problem.manifold
            r = steps[i + 1] // N
            fine = check_path(finer.problem, finer.path)
            d = jax.vmap(jax.vmap(M.dist))(check_path(sol.problem, sol.path), fine[:, ::r])
            row["path_change"] = float(jnp.max(d))
            row["energy_change"] = abs(float(finer.energy) - float(sol.energy))
        rows.append(row)
    h = [r["h"] for r in rows]
    quantities = ["el_max", "path_change", "energy_change", *reports[0].boundary]
    orders = {k: _fit(h, [r.get(k) for r in rows]) for k in quantities}
    return ConvergenceStudy(steps, rows, orders, solutions, reports)


__all__ = ["ConvergenceStudy", "convergence_study"]
