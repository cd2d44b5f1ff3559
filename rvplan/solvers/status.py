"""Why a solver stopped: the status codes of every solver and their labels, in one place.

A solver's state carries one of these integer codes (a traced array inside the compiled
loop); ``rv.solve`` turns it into the label of ``sol.status``.
"""

from __future__ import annotations

RUNNING = 0
CONVERGED = 1  # the gradient measure reached tol
MAX_ITER = 2
STEP_FAILED = 3
NON_FINITE = 4
#: the gradient's rounding floor (~ eps / h⁴ in the stopping measure) lies above tol and the
#: Newton step and its decrement are at the rounding level: the minimiser to working precision
AT_FLOOR = 5
#: every step the solver tried would carry a segment through an obstacle or another agent
#: between nodes (feasible at the nodes only): the grid is too coarse for the barriers
BLOCKED = 6
#: Newton–CG: a neighbour list overflowed its capacity; the driver grows it and resumes
OVERFLOW = 7

LABELS = {
    RUNNING: "running",
    CONVERGED: "converged",
    AT_FLOOR: "converged: rounding floor",
    MAX_ITER: "max_iter",
    STEP_FAILED: "step failed",
    NON_FINITE: "non-finite",
    BLOCKED: "blocked between nodes (refine steps)",
    OVERFLOW: "neighbour list overflow",
}

#: the label of a solve whose solver succeeded at a path the certificate rejects (a
#: stationary path whose segments, not nodes, cross an obstacle or each other)
UNCERTIFIED = "infeasible between nodes"

#: the label of a traced (differentiated, jitted or vmapped) solve, whose status is an array
TRACED = "traced"


def success(code):
    """Whether a status code (int or array) is a success: CONVERGED or AT_FLOOR."""
    return (code == CONVERGED) | (code == AT_FLOOR)


__all__ = [
    "AT_FLOOR",
    "BLOCKED",
    "CONVERGED",
    "LABELS",
    "MAX_ITER",
    "NON_FINITE",
    "OVERFLOW",
    "RUNNING",
    "STEP_FAILED",
    "TRACED",
    "UNCERTIFIED",
    "success",
]
