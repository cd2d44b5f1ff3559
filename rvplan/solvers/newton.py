"""Riemannian Newton with Levenberg–Marquardt damping on the banded Hessian.

Each iteration pulls J_h back to tangent coordinates at the current iterate, forms the
exact gradient and block-pentadiagonal Hessian (``tangent.gradient_and_hessian``) and
solves ``(H + λ s I) p = −g`` by banded Cholesky (s: the mean Hessian diagonal). A failed
factorisation (H not positive definite) or a trial point with any infinite potential,
non-finite energy or a segment that crosses an obstacle or another agent between nodes
(``tangent.trial_energy``) is rejected and λ raised; accepted iterates therefore stay
feasible along their segments, not only at their nodes.
λ starts at 0 and is updated from the ratio ρ of actual to predicted decrease (Nielsen's
rule). At every new iterate the pure Newton step is tried first (taken when ρ > 1/4) and only
then, in the next turn of the loop and only if λ > 0, the damped one; at the same iterate again
only damped steps (its Newton step would be the same). One trial per turn, and one linear
solve, two where H is not positive definite: the damped step is then solved in the same turn
(at λ = 0 the least of ``RUNGS`` values up to ``LAM_FLOOR`` that factorises), since the failed
Newton step has no trial to judge (the paper's example at N = 128: 16 turns for its 11
iterations before, 13 after; with the same at λ = 0, 11 for 9; the passing one 22 → 21); likewise
where the Newton step is ``LONG_NEWTON`` (30) times longer than the last accepted step: it is
not tried (the passing one at N = 128: 20 → 17 turns, the start's included; the same
iterates). Where the pure Newton step is rejected at λ = 0, λ restarts at the curvature along
it (``_restart``), not at a fixed 1e-4 (the passing one: 13 → 9 iterations, 17 → 12 turns),
and a failed damped factorisation raises λ by Nielsen's factor, not to that floor (``_damped``).
The tail
is quadratic however large λ grew far from the solution. When
the Newton step and its decrement are at the rounding level the iterate is the minimiser
to working precision and the loop stops (status AT_FLOOR). A trial is scored by J_h with its
windows written out (``tangent.window_values``), and where it is taken the turn linearises
there (frame, gradient, Hessian: the next turn's), reusing those windows' ratios (θ / sin θ
and its derivatives on the sphere), not at the start of the next turn from scratch; a
rejected trial costs its J_h only. The gradient and Hessian are formed at one place in the
program. (Forming them with every trial, J_h as their by-product, spent the passing
example's two rejected trials' Hessians: 2-4 % slower there at N = 128, 4-8 % faster on the
paper's.) The whole loop is one ``lax.while_loop``.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from . import driver
from . import tangent as tg
from .linalg import banded_solve
from .status import NON_FINITE, RUNNING

#: a pure Newton step (capped) more than this many times as long as the last accepted step is
#: not tried where λ > 0: the damped step is solved in its turn instead. A model checked at one
#: length is not trusted at thirty times it: from the passing example's latitude start every such
#: Newton step was rejected (ρ from −2.6 to −0.9, the damped steps after them ρ ≈ 1). Measured over
#: 18 problems (the paper's example and the passing one at N = 32 … 512, SE(2), the moving disk,
#: rings of 2, 4, 8, three barrier weights): the same iterations and J_h everywhere, the passing
#: example's turns at N = 128 20 -> 17 (N = 512 30 -> 22); at 10 the SE(2) example took 73
#: iterations instead of 69, at 4 83.
LONG_NEWTON = 30.0

#: the least λ after a rejected trial, and the top rung of the ladder below (in units of s)
LAM_FLOOR = 1e-4
#: where the Newton factorisation fails at λ = 0, the damped one is tried in its turn at λ =
#: LAM_FLOOR · 10^-(RUNGS-1) … LAM_FLOOR, ascending, and the first that factorises is the step's:
#: the least eigenvalue of H at the paper's example's detour start is −2.1e-6, −1.3e-7, −3.5e-7
#: of s at N = 128, 256, 512 (SE(2): −1.2e-4), where the floor alone overshot it 50–800 times
RUNGS = 4


class Damping(NamedTuple):
    """The Levenberg–Marquardt damping of (H + λ s I) p = −g."""

    lam: jax.Array  # λ
    nu: jax.Array  # its growth factor after a rejected step (Nielsen)


def _damped(d: Damping, rho, accept, decided, restart, factored) -> Damping:
    """Nielsen's update from the ratio ρ of actual to predicted decrease: down after an
    accepted step (to 0 once negligible), up after a rejected one (``decided``: the turn
    ended an iteration), unchanged otherwise; from λ = 0 up to ``restart`` (``_restart``).
    After a rejected trial λ is raised to ``LAM_FLOOR`` at least, after a failed damped
    factorisation (not ``factored``: H + λ s I not positive definite) by Nielsen's factor
    alone: near an indefinite H the floor threw λ s from just below the definiteness bound
    to 2·10⁴ times it (the paper's example with T = 2, N = 128: ten iterations of ×3 decrease
    back each time, 200 iterations without converging; now 78, converged)."""
    up = d.lam * d.nu
    lam_up = jnp.where(d.lam == 0, restart, jnp.where(factored, jnp.maximum(up, LAM_FLOOR), up))
    lam_down = d.lam * jnp.maximum(1.0 / 3.0, 1.0 - (2.0 * jnp.clip(rho, 0.0, 1.0) - 1.0) ** 3)
    lam = jnp.where(accept, jnp.where(lam_down < 1e-12, 0.0, lam_down), jnp.where(decided, lam_up, d.lam))
    return Damping(lam, jnp.where(accept, 2.0, jnp.where(decided, d.nu * 2.0, d.nu)))


def _restart(g, pp, ok, scale):
    """The λ after a rejected pure Newton step p (λ = 0; ``pp`` = ‖p‖², capped): the
    curvature along it, ‖g‖ / ‖p‖ (= ‖Hp‖ / ‖p‖ uncapped) in units of s, where that is below
    ``LAM_FLOOR`` (the floor where there is no step or no finite ratio): along an eigenvector of H
    the damped step is then half the rejected one. The floor alone, in units of the mean
    diagonal that the kinetic terms' 1/h³ dominate, was 80 times that on the passing example's
    latitude start (N = 128: λ s 1.2e3 against 15; the damped steps 0.0065 long against 0.17,
    the rejected one 1.3, accepted with ρ ≈ 1 while λ fell ×3 per iteration): 13 → 9
    iterations, at N = 1024 21 → 9."""
    curvature = jnp.sqrt(jnp.sum(g * g) / jnp.where(pp > 0, pp, 1.0)) / scale
    return jnp.where(ok & (pp > 0) & (curvature < LAM_FLOOR), curvature, LAM_FLOOR)


class State(NamedTuple):
    it: tg.Iterate
    energy: jax.Array
    grad: jax.Array
    hess: tuple
    gnorm: jax.Array
    damping: Damping
    iteration: jax.Array
    status: jax.Array
    history: jax.Array  # (max_iter + 1, 3): energy, gradient measure, step length
    frame: tg.Frame  # tangent bases at ``it`` (``grad``, ``hess``: J_h's there; zeros before the first turn)
    blocked: jax.Array  # the last trials were feasible at the nodes but crossed a barrier between them
    newton_next: jax.Array  # the next turn is at a new iterate: it tries the pure Newton step first
    between_newton: jax.Array  # the Newton trial at this iterate crossed a barrier between nodes
    first: jax.Array  # before the first turn (which evaluates the start: ``_step``)
    last_step: jax.Array  # the length of the last accepted step (inf before the first)


def _linearise(prob, it, scalars):
    """Frame, gradient, bands and gradient measure at ``it`` (``scalars``: the windows' from
    ``tangent.window_values`` there)."""
    fr = tg.frame(prob, it)
    g, H, _ = tg.gradient_and_hessian(prob, it, fr, scalars=scalars)
    return fr, g, H, tg.node_gradient_norm(prob, g)


def _init(prob, it0: tg.Iterate, max_iter: int, batched: bool) -> State:
    """The state before the first turn. J_h and the linearisation at the start are the first
    turn's to form, as its trial's (``_step``), so that the program holds one copy of them;
    where the program is ``batched`` (vmapped over problems) they are formed here: under vmap
    every cond computes both branches, and that first turn would cost a whole iteration (a
    batch of 64 passing problems: 3-5 % of its time)."""
    dtype = it0.path.dtype
    n, N, m = prob.n_agents, prob.steps, prob.manifold.dim
    K, b = N + 1, n * m
    history = jnp.full((max_iter + 1, 3), jnp.nan, dtype)
    if batched:
        J0, scalars = tg.window_values(prob, it0)
        fr, g, H, gn = _linearise(prob, it0, scalars)
        history = driver.record(history, 0, J0, gn)
    else:
        fr = jax.tree.map(lambda a: jnp.zeros(a.shape, a.dtype), jax.eval_shape(lambda it: tg.frame(prob, it), it0))
        J0, g, H = jnp.asarray(jnp.nan, dtype), jnp.zeros((K, b), dtype), (jnp.zeros((K, b, b), dtype),) * 3
        gn = jnp.asarray(jnp.inf, dtype)
    return State(
        it=it0,
        energy=J0,
        grad=g,
        hess=H,
        gnorm=gn,
        damping=Damping(jnp.zeros((), dtype), jnp.asarray(2.0, dtype)),
        iteration=jnp.asarray(0),
        status=jnp.where(jnp.isfinite(J0) if batched else True, RUNNING, NON_FINITE),
        history=history,
        frame=fr,
        blocked=jnp.asarray(False),
        newton_next=jnp.asarray(True),
        between_newton=jnp.asarray(False),
        first=jnp.asarray(not batched),
        last_step=jnp.asarray(jnp.inf, dtype),
    )


def _solved(prob, s: State, newton_try, lam, scale, max_step, skip, batched):
    """The step solving (H + λ s I) p = −g, capped (``skip``: no solve, a zero step: the first
    turn, whose trial is the iterate itself, and an iterate the gradient test already stops at;
    ``newton_try``: the pure Newton step, λ = 0, and where H is not positive definite, or the
    step is ``LONG_NEWTON`` times longer than the last accepted one and λ > 0, the damped one
    instead, in the same turn: ``fell``; at λ = 0 on the ladder of ``RUNGS``); with whether it
    factorised, the λ of the step solved, gᵀp, ‖p‖² and the model's decrease."""
    n, N, m = prob.n_agents, prob.steps, prob.manifold.dim
    diag, sub1, sub2 = s.hess
    eye = jnp.eye(diag.shape[-1], dtype=diag.dtype)
    lam0 = jnp.where(newton_try, 0.0, lam)  # the first attempt's λ (and the λ of a turn that solves nothing)

    def solve():
        # one copy of the code for every factorisation: the pure Newton step's (λ = 0), then,
        # where H is not positive definite, or the step is far longer than the last accepted
        # one and λ > 0, the damped step's (there is no Newton trial to judge, and the damped
        # step would be the next turn's anyway); at λ = 0 up the ladder until one factorises

        def again(carry):
            tries, _, ok, c, pp, _ = carry
            far = c * c * pp > (LONG_NEWTON * s.last_step) ** 2  # the capped step's length
            damped = (tries == 1) & (lam > 0) & (~ok | far)
            ladder = (tries >= 1) & (tries <= RUNGS) & (lam == 0) & ~ok
            return (tries == 0) | (newton_try & (damped | ladder))

        def attempt(carry):
            tries = carry[0]
            rung = LAM_FLOOR * 10.0 ** (tries - RUNGS).astype(s.grad.dtype)  # at λ = 0, attempt ≥ 1
            lam_t = jnp.where(tries == 0, lam0, jnp.where(lam > 0, lam, rung))
            # a failed factorisation stops where it fails (not vmapped: ``linalg.banded_solve``)
            p, ok = banded_solve(diag + (lam_t * scale) * eye, sub1, sub2, -s.grad, early=not batched)
            p = jnp.where(ok, p, 0.0)
            # the step's cap c ≤ 1 and ‖p‖², once per solve (the test above and the model below)
            c = one if max_step is None else driver.cap_step(p, max_step, (N + 1, n, m))
            return tries + 1, p, ok, c, jnp.sum(p * p), lam_t

        init = (jnp.asarray(0), jnp.zeros_like(s.grad), jnp.asarray(False), one, jnp.zeros_like(one), lam0)
        tries, p, ok, c, pp, lam_t = jax.lax.while_loop(again, attempt, init)
        return p, ok, tries, c, pp, lam_t  # lam_t: the λ of the step solved

    # the first turn and a converged iterate solve nothing (a branch; vmapped, a cond runs both
    # sides: see ``_init``)
    one = jnp.ones((), s.grad.dtype)
    nothing = (jnp.zeros_like(s.grad), jnp.asarray(True), jnp.asarray(1), one, jnp.zeros_like(one), lam0)
    p, ok, tries, c, pp, lam = jax.lax.cond(skip, lambda: nothing, solve)  # lam: the λ of the step solved
    gp = jnp.sum(s.grad * p)
    # p solves (H + λ s I) p = −g, so pᵀHp = −gᵀp − λ s ‖p‖²: the model's decrease at c p
    # (c ≤ 1 the cap) needs no product with H, and is a sum of two terms ≥ 0 (no cancellation)
    pred = c * (1.0 - 0.5 * c) * -gp + (0.5 * c * c * lam * scale) * pp
    p, gp, pp = c * p, c * gp, c * c * pp
    return p, gp, pp, ok, tries >= 2, lam, pred


def _accepts(newton_try, lam, rho, usable, negligible):
    """Whether a trial is taken (in a turn that tries one): the pure Newton step where it is
    good (ρ > 1/4), the damped one (or the Newton step at λ = 0) where ρ > 1e-4; either where
    the step is negligible."""
    take_n = newton_try & usable & ((rho > 0.25) | negligible)
    take_d = (~newton_try | (lam == 0)) & usable & ((rho > 1e-4) | negligible)
    return take_n | take_d


def _tried(prob, s: State, p, ok, pred, start, newton_try, lam, batched):
    """The trial at the capped step p (at the first turn the iterate itself) scored: J_h at its
    nodes (``tangent.window_values``), its segment test, ρ, whether it is usable and negligible,
    whether it was feasible at the nodes but crossed a barrier between them, and, where it is
    taken (``_accepts``), its linearisation (frame, gradient, Hessian, gradient measure: the
    next turn's), formed from the windows' scalars of its J_h. ``batched``: the linearisation
    whether taken or not, and whether it is (the caller selects it once: under vmap a cond
    runs both branches and selects, and the Hessian selected twice a turn made a batch of 64
    passing problems 5-10 % slower)."""
    n, N, m = prob.n_agents, prob.steps, prob.manifold.dim
    trial = driver.select(start, s.it, tg.retract(prob, s.it, s.frame, p.reshape(N + 1, n, m)))
    J_nodes, scalars = tg.window_values(prob, trial)
    # The segment test only for a trial that could be taken: one whose node energy fails the
    # weakest acceptance test (ρ > 1e-4, or a negligible step) is rejected whatever its
    # segments, and a failed factorisation has no trial (the verdicts are the same; what a
    # stall is blamed on, ``blocked``, then concerns only trials that would have been taken).
    rho_nodes, negligible_nodes = driver.model_ratio(s.energy, J_nodes, pred)
    takeable = ~start & ok & jnp.isfinite(J_nodes) & ((rho_nodes > 1e-4) | negligible_nodes)
    yes = jnp.asarray(True)
    # (the windows' θ / sin θ for the segments' logs: vmapped, the test's cond would run both ways)
    ratios_from = None if batched else scalars
    clear = jax.lax.cond(takeable, lambda: tg.clear_where_feasible(prob, trial.path, J_nodes, ratios_from), lambda: yes)
    J_t = jnp.where(clear, J_nodes, jnp.inf)
    between = ok & jnp.isfinite(J_nodes) & ~clear
    rho, negligible = driver.model_ratio(s.energy, J_t, pred)
    usable = ok & jnp.isfinite(J_t)
    taken = start | _accepts(newton_try, lam, rho, usable, negligible)
    if batched:
        lin = _linearise(prob, trial, scalars)
    else:
        lin = jax.lax.cond(taken, lambda: _linearise(prob, trial, scalars), lambda: _kept(s))
    return trial, lin, taken, J_t, rho, usable, negligible, between


def _kept(s: State):
    """The linearisation at the iterate (``_linearise``'s outputs)."""
    return s.frame, s.grad, s.hess, s.gnorm


def _step(prob, tol, max_iter: int, max_step, batched: bool, s: State) -> State:
    """One turn of the loop: one linear solve and one trial. The first turn linearises at the
    start and takes the start itself as its trial (no linear solve, no segment test: the start
    is checked): J_h there (NON_FINITE where it is not finite); it is no iteration. The last
    turn, which stops the loop, tries no step: where the gradient test stops it, it solves
    nothing either (the solve serves the rounding-floor test, which the gradient test
    overrides); the paper's example at N = 128 saved one factorisation and one trial per solve."""
    start = s.first
    diag = s.hess[0]  # the mean |H_ii|, without ``jnp.diagonal``'s gather
    scale = jnp.sum(jnp.abs(diag * jnp.eye(diag.shape[-1], dtype=diag.dtype))) / (diag.shape[0] * diag.shape[-1])
    # One trial per turn. At a new iterate the pure Newton step (λ = 0), taken whenever it
    # is good (ρ > 1/4), which makes convergence quadratic however large λ became; when it
    # is not and λ > 0, the damped step at the same iterate in the next turn (same
    # iteration), or in this turn where H is not positive definite (``fell``). At λ = 0 the
    # two coincide and the Newton step is judged as the damped. At an iterate whose Newton
    # step was already judged, only damped steps (the Newton step would be the same again).
    lam = s.damping.lam
    done = driver.converged(s.gnorm, tol)  # the loop stops whatever the step
    p, gp, pp, ok, fell, lam_solved, pred = _solved(prob, s, s.newton_next, lam, scale, max_step, start | done, batched)
    # a Newton factorisation that failed at λ = 0 was followed in its turn by the damped one on
    # the first rung of the ladder that factorised: the damping as if that λ had been set by a
    # rejected turn before (ν doubled)
    before = driver.select(fell & (lam == 0), Damping(lam_solved, 2.0 * s.damping.nu), s.damping)
    newton_try = s.newton_next & ~fell  # this turn's trial is the pure Newton step
    # A pure Newton step at the rounding level (or one that stopped contracting at it) with a
    # rounding-level decrement: the minimiser to working precision.
    at_floor = driver.at_rounding_floor(p, gp, s.it.path, s.energy, jnp.sqrt(pp), s.last_step)
    floor = ~start & newton_try & ok & at_floor
    stop = driver.stopping(s.gnorm, tol, floor, s.iteration, max_iter)
    # the trial only where it could be taken (or the start's linearisation): a stopping turn's
    # is unused, and a failed factorisation has none (its verdicts: the skipped ones)
    tries = start | (stop.go & ok)
    if batched:  # both sides would run: the verdicts masked, the linearisation selected once
        trial, lin, taken, J_t, rho, usable, negl, between = _tried(prob, s, p, ok, pred, start, newton_try, lam, True)
        usable, between = usable & tries, between & tries
        lin = driver.select(taken & tries, lin, _kept(s))
    else:
        no = jnp.asarray(False)
        skipped = (s.it, _kept(s), no, s.energy, jnp.zeros_like(s.energy), no, no, no)
        trial, lin, _, J_t, rho, usable, negl, between = jax.lax.cond(
            tries, lambda: _tried(prob, s, p, ok, pred, start, newton_try, lam, False), lambda: skipped
        )
    accept = ~start & stop.go & _accepts(newton_try, lam, rho, usable, negl)
    fall_through = ~start & stop.go & ~accept & newton_try & (lam > 0)  # the damped step next turn
    decided = ~start & stop.go & ~fall_through
    damping = _damped(before, rho, accept, decided, _restart(s.grad, pp, ok, scale), ok)
    J = jnp.where(accept | start, J_t, s.energy)
    fr, g, H, gnorm = lin  # the trial's where it is taken (or the start's), else the iterate's
    # Either trial of this iteration was feasible at the nodes but crossed a barrier between
    # them: when the solve then stalls (λ runs away, or max_iter), that is the reason.
    between_iter = between | (~newton_try & s.between_newton)
    blocked = jnp.where(decided, between_iter, s.blocked)
    status = driver.next_status(stop, gnorm, damping.lam > 1e12, blocked)  # the gradient measure at the next iterate
    step_len = jnp.where(accept, jnp.sqrt(pp), 0.0)
    status = jnp.where(start & ~jnp.isfinite(J_t), NON_FINITE, status)
    hold = start | stop.any | fall_through
    k, history = driver.advance(s.iteration, s.history, hold, jnp.stack([J, gnorm, step_len]))
    history = driver.write(history, s.iteration, (J, gnorm), columns=(0, 1), where=start)  # the start's row
    return s._replace(
        it=driver.select(accept, trial, s.it),
        energy=J,
        frame=fr,
        grad=g,
        hess=H,
        gnorm=gnorm,
        damping=damping,
        iteration=k,
        status=status,
        history=history,
        blocked=blocked,
        newton_next=accept | start,
        # the Newton trial's at this iterate (a failed factorisation has none)
        between_newton=~accept & jnp.where(s.newton_next, newton_try & between, s.between_newton),
        first=jnp.asarray(False),
        last_step=jnp.where(accept, step_len, s.last_step),
    )


def newton(
    prob, it0: tg.Iterate, tol, max_iter: int, max_step=None, linearisation=False, batched=False
) -> driver.Result:
    """Run damped Newton from a feasible iterate.

    Every exit happens right after a linearisation at the final iterate (or after rejected
    steps, which leave it unchanged): the result's gradient measure belongs to its iterate.
    With ``linearisation`` the result's stats hold that linearisation's "frame" and banded
    "hess" (``tangent.gradient_and_hessian``'s) for the implicit derivatives to reuse.
    ``batched``: the program is vmapped over problems (``_init``).
    """
    state = driver.run(lambda s: _step(prob, tol, max_iter, max_step, batched, s), _init(prob, it0, max_iter, batched))
    return driver.result(state, **({"frame": state.frame, "hess": state.hess} if linearisation else {}))
