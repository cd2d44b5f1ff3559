"""rvplan: variational multi-agent trajectory planning on Riemannian manifolds.

Architecture: each module imports only modules above it in this picture (a test, reading
the package with ``ast``, keeps it so), and each line of code has one room:

    manifolds/            exp, log, metric, curvature of one point (base.py: the protocol)
       │
    sets  potentials  neighbors     end sets; obstacle and collision barriers; neighbour lists
       │
    problem  →  energy  ·  clearance      validated data; J_h (the only place it is written);
       │                                  the one segment-clearance test
    solvers/  ·  verify                   status, driver (the one loop), tangent coordinates,
       │                                  banded algebra, newton, newton_cg, lbfgs; the EL and
       │                                  natural boundary residuals
    starts  ·  solution                   initial paths; Solution, BatchSolution, "converged"
       │
    implicit                              derivatives of a solve (implicit function theorem)
       │
    solve                                 rv.solve, rv.solve_batch: method, programs, outcome
       │
    study  →  plot  →  cli                convergence studies; figures; the command line

A solve flows down the picture and back up once: ``rv.solve`` takes a ``Problem``, builds
its first iterate (``starts``), runs a solver program (``solvers``: J_h from ``energy``, trial
steps accepted by ``clearance``), and returns a ``Solution`` whose ``converged`` the
certificate (``clearance.clearance``) confirms; ``rv.residual`` (``verify``) checks it
against the continuous equations. ``_programs`` (the compiled-program cache) and
``_pytree`` (pytree dataclasses) serve every layer.
"""

from importlib import metadata as _metadata

from ._programs import set_max_programs as set_max_programs
from ._programs import use_small_loops as use_small_loops
from .clearance import Clearance as Clearance
from .clearance import clearance as clearance
from .energy import energy as energy
from .manifolds import SE2 as SE2
from .manifolds import SE3 as SE3
from .manifolds import SO3 as SO3
from .manifolds import Euclidean as Euclidean
from .manifolds import Hyperbolic as Hyperbolic
from .manifolds import Manifold as Manifold
from .manifolds import Product as Product
from .manifolds import Sphere as Sphere
from .plot import animate as animate
from .plot import plot as plot
from .potentials import Ball as Ball
from .potentials import Cap as Cap
from .potentials import Collision as Collision
from .potentials import Cone as Cone
from .potentials import Disk as Disk
from .potentials import Obstacle as Obstacle
from .problem import Agent as Agent
from .problem import Problem as Problem
from .sets import Circle as Circle
from .sets import Latitude as Latitude
from .sets import LevelSet as LevelSet
from .sets import Point as Point
from .solution import BatchSolution as BatchSolution
from .solution import Solution as Solution
from .solve import solve as solve
from .solve import solve_batch as solve_batch
from .study import ConvergenceStudy as ConvergenceStudy
from .study import convergence_study as convergence_study
from .verify import Report as Report
from .verify import residual as residual

try:
    __version__ = _metadata.version("rvplan")
except _metadata.PackageNotFoundError:  # run from a source tree that was never installed
    __version__ = "0+unknown"
