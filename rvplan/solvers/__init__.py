"""Solvers of the discrete problem, all on one driver (``driver.run``) and one set of
status codes (``status``):

* ``newton``: banded Riemannian Newton with Levenberg–Marquardt damping (few agents);
* ``newton_cg``: trust-region Newton–CG with neighbour lists (many agents);
* ``lbfgs``: Riemannian L-BFGS (the first-order baseline).

``tangent`` holds the tangent coordinates they share, ``linalg`` the banded linear algebra.
"""

from __future__ import annotations

from . import lbfgs, newton, newton_cg
from .driver import Result

_SOLVERS = {"newton": newton.newton, "newton-cg": newton_cg.newton_cg, "lbfgs": lbfgs.lbfgs}


def minimise(solver: str, prob, it0, tol, max_iter: int, max_step, **options) -> Result:
    """Run ``solver`` ("newton", "newton-cg" or "lbfgs") from the feasible iterate ``it0``;
    ``options`` are the solver's own (Newton–CG: ``capacity``, ``resume``)."""
    return _SOLVERS[solver](prob, it0, tol, max_iter, max_step, **options)


__all__ = ["Result", "minimise"]
