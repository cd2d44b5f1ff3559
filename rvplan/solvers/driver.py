"""The iteration driver every solver runs on: one loop, one set of stopping and acceptance rules.

A solver is a state (a NamedTuple with at least ``it``, ``energy``, ``gnorm``, ``iteration``,
``status`` and ``history``) and a ``step`` that maps a state to the next; ``run`` iterates
the step in one ``lax.while_loop`` while the status is RUNNING (the way optimistix keeps one
loop and small solver steps). The rules the two Newton methods share are written here once:

* ``stopping``: tol reached, the rounding floor (a step and its decrement at the rounding
  level), the iteration limit;
* ``model_ratio``: the ratio ρ of actual to predicted decrease, and when a decrease is
  negligible (at the rounding floor ρ is noise: J_h is known to ~1e-13 relative only);
* ``next_status``: the status after a step, from the stop tests, the solver's own failure
  test and whether its trials were blocked between nodes;
* ``record`` / ``advance``: the history rows and the iteration counter.

Each solver returns a ``Result``, what its compiled program hands back to ``rv.solve``.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .status import AT_FLOOR, BLOCKED, CONVERGED, MAX_ITER, NON_FINITE, OVERFLOW, RUNNING, STEP_FAILED


class Result(NamedTuple):
    """What a solver's program returns."""

    it: object  # tangent.Iterate: the final path and end velocities
    energy: jax.Array  # J_h at ``it``
    gnorm: jax.Array  # max_k ‖grad at node k‖ / h at ``it``
    iterations: jax.Array
    status: jax.Array  # a code of ``status``
    history: jax.Array  # (max_iter + 1, columns): energy, gradient measure, step length, ...
    stats: dict  # solver-specific counters (Newton–CG: "delta", "need", "cg_steps")


def run(step, state):
    """Iterate ``state = step(state)`` while its status is RUNNING (one ``lax.while_loop``).

    A solve that ends with a non-finite energy or gradient measure ends NON_FINITE (an
    OVERFLOW stop is left as it is: the driver resumes it with more capacity).
    """
    state = jax.lax.while_loop(lambda s: s.status == RUNNING, step, state)
    bad = (state.status != OVERFLOW) & ~(jnp.isfinite(state.energy) & jnp.isfinite(state.gnorm))
    return state._replace(status=jnp.where(bad, NON_FINITE, state.status))


def result(state, **stats) -> Result:
    """The ``Result`` of a final state."""
    return Result(state.it, state.energy, state.gnorm, state.iteration, state.status, state.history, stats)


#: at the rounding floor a Newton step no longer contracts: the step from rounding noise is
#: at least this fraction of the last accepted one (``at_rounding_floor``)
STALL = 0.25


def at_rounding_floor(p, decrement, path, energy, length=None, last_length=None):
    """A step p whose ``decrement`` ⟨p, g⟩ is at the rounding level of J_h and whose size is at
    the rounding level of the path: the iterate is the minimiser to working precision (the
    gradient's rounding floor, ~ eps / h⁴ in the stopping measure, may lie above a small tol
    for large N).

    The size of the Newton step that rounding noise makes grows with N (its noise is amplified
    by H⁻¹, whose conditioning grows like N⁴): at the sphere example's floor max |p| was
    2.7e-14, 4.1e-13, 7.1e-13, 2.1e-12 at N = 256, 1,024, 2,048, 4,096, against the fixed test
    1e3 eps (1 + max |x|) = 4.4e-13, so from N ≈ 2,048 that test held only by chance (N = 4,096:
    200 iterations at max_iter, 137 with LAPACK's factors, where the minimiser was reached in 18). With ``length``
    (‖p‖) and ``last_length`` (the last accepted step's) a step also counts as rounding where
    both are below √eps (1 + max |x|) and it has stopped contracting: ‖p‖ ≥ ``STALL`` × the
    last accepted step's (in Newton's quadratic phase each step is far below the last one's:
    0.09 → 1.2e-4 → 3.5e-8 there, then 6.1e-11, 6.2e-11, 9.1e-11, … from noise)."""
    eps = jnp.finfo(path.dtype).eps
    size = jnp.maximum(jnp.abs(energy), 1.0)
    path_scale = 1.0 + jnp.max(jnp.abs(path))
    small = jnp.max(jnp.abs(p)) <= 1e3 * eps * path_scale
    if length is not None:
        tiny = jnp.sqrt(eps) * path_scale
        small = small | ((length <= tiny) & (last_length <= tiny) & (length >= STALL * last_length))
    return small & (jnp.abs(decrement) <= 1e3 * eps * size)


class Stop(NamedTuple):
    """The stop tests of one iteration (mutually exclusive; ``go``: none holds)."""

    done: jax.Array  # the gradient measure reached tol
    floor: jax.Array  # the rounding floor (``at_rounding_floor``)
    limit: jax.Array  # the iteration limit
    go: jax.Array

    @property
    def any(self):
        return self.done | self.floor | self.limit


def converged(gnorm, tol):
    """The gradient test, ``stopping``'s first: it stops the loop whatever the step."""
    return gnorm <= tol


def stopping(gnorm, tol, floor, iteration, max_iter) -> Stop:
    """The stop tests, checked after the linearisation at the iterate (so that the final
    gradient is always the one at the returned iterate)."""
    done = converged(gnorm, tol)
    floor = ~done & floor
    limit = ~done & ~floor & (iteration >= max_iter)
    return Stop(done, floor, limit, ~done & ~floor & ~limit)


def model_ratio(energy, trial_energy, predicted):
    """(ρ, negligible): actual over predicted decrease, and whether the step is one the model
    calls negligible and J_h does not rise beyond its rounding noise (acceptable at the
    rounding floor, where ρ is noise)."""
    eps = jnp.finfo(energy.dtype).eps
    size = jnp.maximum(jnp.abs(energy), 1.0)
    actual = energy - trial_energy
    rho = actual / jnp.where(predicted > 0, predicted, 1.0)
    negligible = (predicted <= 100.0 * eps * size) & (actual >= -1e4 * eps * size)
    return rho, negligible


def next_status(stop: Stop, gnorm, failing, blocked, overflow=False):
    """The status after an iteration: CONVERGED, AT_FLOOR, MAX_ITER or RUNNING by the stop
    tests; NON_FINITE for a non-finite gradient measure; OVERFLOW where a list overflowed;
    STEP_FAILED where a running solve is ``failing``; BLOCKED for a failure or the limit
    reached while the trials were ``blocked`` between nodes (the reason it stalled)."""
    status = jnp.where(stop.done, CONVERGED, jnp.where(stop.floor, AT_FLOOR, jnp.where(stop.limit, MAX_ITER, RUNNING)))
    status = jnp.where(~jnp.isfinite(gnorm), NON_FINITE, status)
    if overflow is not False:
        status = jnp.where(stop.go & overflow, OVERFLOW, status)
    status = jnp.where((status == RUNNING) & failing, STEP_FAILED, status)
    return jnp.where(((status == STEP_FAILED) | (status == MAX_ITER)) & blocked, BLOCKED, status)


def write(history, k, values, columns=None, where=True):
    """``history`` with row ``k`` set to ``values`` (in ``columns``, a static tuple; None: the
    whole row) where ``where``: one select over the history against an index mask, not an
    ``.at[k].set`` (a scatter at a traced row, which XLA:CPU's legacy emitters make a while
    loop of its own)."""
    at = (jnp.arange(history.shape[0])[:, None] == k) & where
    if columns is not None:
        at = at & np.isin(np.arange(history.shape[1]), columns)[None, :]
        given = dict(zip(columns, values))
        values = jnp.stack([jnp.asarray(given.get(c, 0.0), history.dtype) for c in range(history.shape[1])])
    return jnp.where(at, values, history)


def record(history, iteration, energy, gnorm):
    """History row ``iteration`` gets the energy and the gradient measure at the iterate."""
    return write(history, iteration, (energy, gnorm), columns=(0, 1))


def advance(iteration, history, hold, row):
    """The next iteration's counter and history: unchanged where ``hold`` (a stop, or a turn
    that did not end an iteration), else counted and its ``row`` written."""
    k = jnp.where(hold, iteration, iteration + 1)
    return k, write(history, k, row, where=~hold)


def select(pred, new, old):
    """``new`` where ``pred`` else ``old``, leaf by leaf."""
    return jax.tree.map(lambda a, b: jnp.where(pred, a, b), new, old)


def cap_step(p, max_step, node_shape):
    """The factor (≤ 1) that caps the tangent step of every node at ``max_step`` (None: 1)."""
    if max_step is None:
        return jnp.ones((), p.dtype)
    node = jnp.max(jnp.linalg.norm(p.reshape(node_shape), axis=-1))
    return jnp.minimum(1.0, max_step / jnp.maximum(node, 1e-300))
