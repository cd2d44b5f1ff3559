"""rvplan against CasADi + IPOPT and scipy L-BFGS on the same J_h from the same start.

Two problems on S², at several N (``--problems``):

* ``sphere``: the paper's example (2 agents, polar cap τ/(θ − π/4)², collision ½/d², κ = 0,
  case 2) from rvplan's feasible start (the lowest-energy sideways detour of the geodesics):
  the case that flatters rvplan;
* ``passing``: two agents passing each other beside a polar cap (``passing_example``: κ = 0.1,
  σ = 0.5, τ = 1e-3) from their latitude circles (``latitude_start``), where the barriers act
  from the first iteration on: the hard start (issue 19's second problem). IPOPT gets the
  barriers one-sided (``one_sided``: nodes outside the cap, agents apart), since the paper's
  τ/(θ − r)² is finite inside a cap and IPOPT otherwise ends there.

Solvers, each minimising the same discrete energy J_h (DESIGN.md §2) from the same start:

* rvplan: banded Riemannian Newton (``rv.solve(prob, init=start)``);
* CasADi + IPOPT: J_h transcribed by hand in CasADi's symbolic language, nodes in ℝ³ with the
  equality constraints ‖x‖² = 1, exact Hessian of the Lagrangian (sparse, MUMPS), tol 1e-10 —
  what a user would write instead of rvplan; built once, re-solved warm;
* CasADi + FATROP: the same J_h staged (``fatrop_solver``: s_k = (x_k, x_{k+1}), u_k = x_{k+2},
  the shift as dynamics, norms and barriers as path constraints), structure detection, exact
  Hessian, tol 1e-10 (absolute: FATROP does not scale the objective); built once, re-solved warm;
* scipy L-BFGS-B (``sphere`` only): J_h and its gradient from rvplan's jitted energy, nodes
  parametrised as y/‖y‖ (the first-order baseline).

Times are medians over ``--repeats`` warm runs after a first one (compile/setup time reported
apart), the solvers' runs interleaved round by round (rvplan, IPOPT, FATROP, again): each median
samples the same minutes of the host, whose speed moves in stretches of seconds (a solver's 31
repeats run back to back fell in one stretch or the other: the medians of two runs minutes apart
moved by up to 1.6×). rvplan's speed-up is its call in the round's order (after FATROP's, as
IPOPT's and FATROP's come after other solvers' work); beside it, in the same rounds, rvplan called
again at once ("again": the warm call right after itself) and from its own solution after IPOPT's
call (no iteration: the per-call cost, ``fixed_s``), whose difference from the solve divided by the
iterations is ``marginal_ms_per_iteration``, the cost of a Newton iteration without the call's own.
A call after other work pays for refilling the caches: +0.4-0.65 ms after a sweep of >= 16 MiB
(L3) or a sleep of >= 1 ms, at N = 32 as at N = 512 and from the solution too, of which
+0.15-0.25 ms for a trivial jitted program of the same inputs and outputs (issue 19's stop 49).
Final J_h of every solver is evaluated by ``rv.energy`` on its path (IPOPT's nodes
projected onto the sphere), and the table prints each baseline's |ΔJ|/J against rvplan's and
rvplan's speed-up against the faster of IPOPT and FATROP. Writes benchmarks/results/vs_ipopt.json
and .png and prints a table.

    python benchmarks/vs_ipopt.py [--steps 32 64 128 256] [--problems sphere passing] [--repeats 3]
    RVPLAN_SMALL_LOOPS=whole python benchmarks/vs_ipopt.py --steps 64 128 --out vs_ipopt_whole

(``RVPLAN_SMALL_LOOPS=whole``: the solver's whole iteration loop as one kernel, ``rvplan._programs``;
the setting is recorded in the JSON's meta.)

``--one-core``: the process (every solver in it, and XLA's thread pool, sized when JAX starts)
on one core of those it may use, set before JAX starts. On this project's 2-core machine the
same warm rvplan program ran in one of two modes, 2.4-2.6 or 3.5-3.9 ms for the passing example
at N = 128, switching within a process (after IPOPT's or FATROP's runs, too): the scheduler's
placement of its threads on the two cores, not the program; on one core 2.35-2.42 ms throughout.
IPOPT (MUMPS) and FATROP run on one thread either way.

(needs the [bench] extra)
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import platform
import sys
import time

if "--one-core" in sys.argv:  # before JAX starts (its CPU thread pool is sized then)
    os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})

from rvplan._programs import WHOLE_LOOP_BYTES, request_small_loops, small_loop_bytes

request_small_loops()  # XLA:CPU's small loops as kernels (rvplan._programs; RVPLAN_SMALL_LOOPS=0: not)
import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)
import casadi as ca  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import scipy.optimize  # noqa: E402

import rvplan as rv  # noqa: E402
from rvplan.examples import latitude_start, passing_example, sphere_example  # noqa: E402
from rvplan.starts import feasible_start  # noqa: E402


def _log(x, y):
    """Sphere log in CasADi (the same formula as rvplan's away from x = y)."""
    d = y - x
    w = d - ca.dot(x, d) * x
    s = ca.sqrt(ca.dot(w, w) + 1e-30)
    return ca.atan2(s, ca.dot(x, y)) / s * w


def _dist(x, y):
    w = (y - x) - ca.dot(x, y - x) * x
    return ca.atan2(ca.sqrt(ca.dot(w, w) + 1e-30), ca.dot(x, y))


def energy_of_nodes(prob, node, potential):
    """J_h on S² of CasADi nodes: ``node(i, k, j)`` is agent i's node k (fixed ends included) as
    stage j's variables hold it (stage j: the terms of window j + 1, the κ term of segment j and
    the potential at node j; a transcription in free nodes ignores j). The kinetic part (start,
    interior and end acceleration terms, and the κ term) is written out here, ``potential(nodes,
    k)`` gives the potential at node k (``nodes[i][k]``), weighted by the trapezoidal rule."""
    n, N, h = prob.n_agents, prob.steps, float(prob.h)
    v0, vN = np.asarray(prob.start_velocity), np.asarray(prob.end_velocity)
    kappa = float(prob.kappa)
    J = 0
    for i in range(n):
        a0 = 2 * (_log(node(i, 0, 0), node(i, 1, 0)) - h * ca.DM(v0[i])) / h**2
        aN = 2 * (_log(node(i, N, N - 1), node(i, N - 1, N - 1)) + h * ca.DM(vN[i])) / h**2
        J += 0.5 * h * 0.5 * (ca.dot(a0, a0) + ca.dot(aN, aN))
        for k in range(1, N):
            x = node(i, k, k - 1)
            a = (_log(x, node(i, k + 1, k - 1)) + _log(x, node(i, k - 1, k - 1))) / h**2
            J += h * 0.5 * ca.dot(a, a)
        if kappa:
            J += kappa / (2 * h) * sum(_dist(node(i, k, k), node(i, k + 1, k)) ** 2 for k in range(N))
    for k in range(N + 1):
        j = min(k, N - 1)
        J += (0.5 * h if k in (0, N) else h) * potential([{k: node(i, k, j)} for i in range(n)], k)
    return J


def casadi_transcription(prob, potential):
    """J_h on S² as a CasADi NLP in the free interior nodes (ℝ³ each): (Z, J, g).

    ``potential`` as ``energy_of_nodes``'; ``g`` holds the unit-norm constraints of the free nodes.
    """
    n, N = prob.n_agents, prob.steps
    x0, xN = np.asarray(prob.start), np.asarray(prob.end)
    Z = ca.SX.sym("z", 3 * n * (N - 1))
    nodes = []
    for i in range(n):
        free = [Z[3 * (i * (N - 1) + k) : 3 * (i * (N - 1) + k) + 3] for k in range(N - 1)]
        nodes.append([ca.DM(x0[i]), *free, ca.DM(xN[i])])
    J = energy_of_nodes(prob, lambda i, k, j: nodes[i][k], potential)
    g = ca.vertcat(*[ca.dot(nodes[i][k], nodes[i][k]) - 1 for i in range(n) for k in range(1, N)])
    return Z, J, g


def sphere_potential(prob, taus=None, sigma=None):
    """``potential(nodes, k)`` of a sphere problem (caps τ/(θ − r)², collision σ/(d² − 4d²)^p;
    no cut-offs) for ``energy_of_nodes``; ``taus``, ``sigma``: symbolic weights instead of the
    problem's."""
    n = prob.n_agents
    caps = [(np.asarray(c.center), float(c.radius), float(c.tau)) for c in prob.obstacles]
    col = prob.collision
    if taus is None:
        taus, sigma = [t for _, _, t in caps], None if col is None else float(col.sigma)

    def potential(nodes, k):
        V = 0
        for i in range(n):
            for (c, r, _), tau in zip(caps, taus):
                V += tau / (_dist(ca.DM(c), nodes[i][k]) - r) ** 2
        if col is not None:
            d4, p = (2 * float(col.radius)) ** 2, float(col.power)
            for i in range(n):
                for j in range(i + 1, n):
                    V += sigma / (_dist(nodes[i][k], nodes[j][k]) ** 2 - d4) ** p
        return V

    return potential


def casadi_sphere_problem(prob, parametric=False):
    """J_h of a sphere problem (``sphere_potential``'s barriers, κ) as a CasADi NLP in the free
    interior nodes (ℝ³ each).

    With ``parametric`` the weights (τ of the first cap, σ) are NLP parameters (returned
    last): one solver then serves every problem of the family, as a user solving many of them
    would build it.
    """
    if parametric:
        P = ca.SX.sym("p", 2)
        taus = [P[0]] + [float(c.tau) for c in prob.obstacles[1:]]
        Z, J, g = casadi_transcription(prob, sphere_potential(prob, taus, P[1]))
        return Z, J, g, P
    return casadi_transcription(prob, sphere_potential(prob))


#: the name the other benchmarks import
casadi_problem = casadi_sphere_problem


def barrier_gaps(prob, xs, pairs=True):
    """The one-sided barrier constraints (each ≥ 0) of one node k of every agent (``xs[i]``):
    outside every cap (θ − r) and every pair apart (d² − (2d)²; ``pairs=False`` leaves them
    out, e.g. where d = 0 makes them vacuous)."""
    n = prob.n_agents
    gaps = [_dist(ca.DM(np.asarray(c.center)), xs[i]) - float(c.radius) for c in prob.obstacles for i in range(n)]
    if prob.collision is not None and pairs:
        d4 = (2 * float(prob.collision.radius)) ** 2
        gaps += [_dist(xs[i], xs[j]) ** 2 - d4 for i in range(n) for j in range(i + 1, n)]
    return gaps


def one_sided(prob, Z, g, pairs=True):
    """The NLP's constraints with the barriers made one-sided, as rvplan's are: every free node
    outside every cap (θ − r ≥ 0) and every pair apart (d² − (2d)² ≥ 0) besides ‖x‖² = 1.
    The paper's τ/(θ − r)² is finite inside a cap, and an optimiser left alone jumps in (found:
    IPOPT's 'Solve_Succeeded' on the passing example had nodes inside the cap); at an
    interior minimiser these constraints are inactive, so the minimiser is J_h's. ``pairs``:
    as in ``barrier_gaps``. Returns (g, lbg, ubg)."""
    n, N = prob.n_agents, prob.steps
    nodes = [[Z[3 * (i * (N - 1) + k) : 3 * (i * (N - 1) + k) + 3] for k in range(N - 1)] for i in range(n)]
    gaps = [gap for k in range(N - 1) for gap in barrier_gaps(prob, [nodes[i][k] for i in range(n)], pairs)]
    lbg = np.concatenate([np.zeros(g.shape[0]), np.zeros(len(gaps))])
    ubg = np.concatenate([np.zeros(g.shape[0]), np.full(len(gaps), np.inf)])
    return ca.vertcat(g, *gaps), lbg, ubg


def fatrop_solver(prob, constrained):
    """The same J_h for FATROP (KU Leuven's structure-exploiting interior point, in the casadi
    wheel), staged as issue 19 describes: state s_k = (x_k, x_{k+1}) and control u_k = x_{k+2},
    the shift s_{k+1} = (x_{k+1}, u_k) as each stage's first constraint, ‖x_{k+1}‖² = 1 (and
    with ``constrained`` the one-sided barriers) as stage k's path constraints, x_0 fixed in
    stage 0 and x_N = u_{N-2} fixed without its redundant norm constraint. Returns a CasADi
    function from the free nodes' initial guess (n, N − 1, 3, flattened per stage) to the
    stages' states, and a function that reads the path out of them."""
    n, N = prob.n_agents, prob.steps
    nb = 3 * n
    x0, xN = np.asarray(prob.start), np.asarray(prob.end)
    opti = ca.Opti()
    S, U = [], []
    for k in range(N):  # declaration order = stage order: s_0, u_0, s_1, u_1, ..., s_{N-1}
        S.append(opti.variable(2 * nb))
        if k < N - 1:
            U.append(opti.variable(nb))

    def node(i, k, j):
        if k == j:
            return S[j][3 * i : 3 * i + 3]
        if k == j + 1:
            return S[j][nb + 3 * i : nb + 3 * i + 3]
        return U[j][3 * i : 3 * i + 3]  # k = j + 2

    for k in range(N - 1):
        opti.subject_to(S[k + 1] == ca.vertcat(S[k][nb:], U[k]))
        if k == 0:
            opti.subject_to(S[0][:nb] == ca.DM(x0.reshape(-1)))
        xs = [node(i, k + 1, k) for i in range(n)]
        for x in xs:
            opti.subject_to(ca.dot(x, x) == 1)
        if constrained:
            for gap in barrier_gaps(prob, xs):
                if not (gap >= 0).is_constant():  # d² ≥ 0 for point agents: CasADi folds it to true
                    opti.subject_to(gap >= 0)
        if k == N - 2:
            opti.subject_to(U[k] == ca.DM(xN.reshape(-1)))
    opti.minimize(energy_of_nodes(prob, node, sphere_potential(prob)))
    opts = {"structure_detection": "auto", "expand": True, "print_time": False, "fatrop.print_level": 0,
            "fatrop.tol": 1e-10, "fatrop.max_iter": 3000}  # fmt: skip
    opti.solver("fatrop", opts)
    variables = [*S, *U]
    solve = opti.to_function("fatrop_solve", variables, [*S])

    def guesses(path):
        nodes = np.moveaxis(np.asarray(path), 1, 0).reshape(N + 1, nb)  # time-major
        states = [np.concatenate([nodes[k], nodes[k + 1]]) for k in range(N)]
        return [*states, *[nodes[k + 2] for k in range(N - 1)]]

    def path_of(states):
        nodes = [np.asarray(st).ravel()[:nb] for st in states] + [np.asarray(states[-1]).ravel()[nb:]]
        return np.moveaxis(np.stack(nodes).reshape(N + 1, n, 3), 0, 1)

    return solve, guesses, path_of


def _interleaved(solvers, repeats):
    """Every solver's call once (a warm-up), then ``repeats`` rounds of one timed call of each
    in turn. ``solvers``: name -> (call, seconds(result, wall time)). Returns name -> (its last
    result, the median of its timed calls)."""
    last = {name: call() for name, (call, _) in solvers.items()}
    times = {name: [] for name in solvers}
    for _ in range(repeats):
        for name, (call, seconds) in solvers.items():
            t0 = time.perf_counter()
            last[name] = call()
            times[name].append(seconds(last[name], time.perf_counter() - t0))
    return {name: (last[name], float(np.median(times[name]))) for name in solvers}


def _wall(result, wall):
    return wall


def _ipopt(prob, init, constrained):
    """CasADi + IPOPT on the problem's J_h from ``init``, built once: (a warm solve, the row's
    dict from its result and time). ``constrained``: the barriers one-sided (``one_sided``),
    for a hard start beside a barrier whose inside IPOPT would otherwise enter."""
    N = prob.steps
    t0 = time.perf_counter()
    Z, J, g = casadi_problem(prob)
    lbg, ubg = 0, 0
    if constrained:
        g, lbg, ubg = one_sided(prob, Z, g)
    opts = {"ipopt.print_level": 0, "print_time": 0, "ipopt.tol": 1e-10, "ipopt.max_iter": 3000}
    solver = ca.nlpsol("ipopt", "ipopt", {"x": Z, "f": J, "g": g}, opts)
    setup = time.perf_counter() - t0
    z0 = init[:, 1:-1].reshape(-1)

    def row(res, solve_s):
        stats = solver.stats()  # the last solve's
        zs = np.asarray(res["x"]).reshape(prob.n_agents, N - 1, 3)
        zs = zs / np.linalg.norm(zs, axis=-1, keepdims=True)
        path = init.copy()
        path[:, 1:-1] = zs
        return dict(
            status=stats["return_status"],
            iterations=int(stats["iter_count"]),
            energy=float(rv.energy(prob, path)),
            setup_s=setup,
            solve_s=solve_s,
        )

    return (lambda: solver(x0=z0, lbg=lbg, ubg=ubg)), row


def _fatrop(prob, init, constrained):
    """FATROP on the problem's J_h from ``init`` (``fatrop_solver``), built once: (a warm solve,
    the row's dict from its result and time)."""
    t0 = time.perf_counter()
    solve, guesses, path_of = fatrop_solver(prob, constrained)
    setup = time.perf_counter() - t0
    g = guesses(init)

    def row(out, solve_s):
        stats = solve.stats()  # the last solve's
        path = path_of(out)
        path = path / np.linalg.norm(path, axis=-1, keepdims=True)
        return dict(
            status=f"{stats.get('unified_return_status')} (return_status {stats.get('return_status')})",
            iterations=int(stats.get("iter_count", -1)),
            energy=float(rv.energy(prob, path)),
            setup_s=setup,
            solve_s=solve_s,
        )

    return (lambda: solve(*g)), row


def _lbfgs(prob, init, max_iter):
    """scipy L-BFGS-B on y ↦ J_h(y / ‖y‖) from ``init``: the row's dict."""
    N = prob.steps
    shape = (prob.n_agents, N - 1, 3)
    full = jnp.asarray(init)
    z0 = init[:, 1:-1].reshape(-1)

    def J_of_y(y):
        p = full.at[:, 1:-1].set(y / jnp.linalg.norm(y, axis=-1, keepdims=True))
        return rv.energy(prob, p)

    value_and_grad = jax.jit(jax.value_and_grad(J_of_y))

    def fun(yflat):
        v, gr = value_and_grad(jnp.asarray(yflat).reshape(shape))
        return float(v), np.asarray(gr).ravel()

    fun(z0)  # compile
    t0 = time.perf_counter()
    options = dict(maxiter=max_iter, maxfun=4 * max_iter, gtol=1e-9, ftol=1e-15)
    lb = scipy.optimize.minimize(fun, z0, jac=True, method="L-BFGS-B", options=options)
    return dict(status=str(lb.message), iterations=int(lb.nit), energy=float(lb.fun), solve_s=time.perf_counter() - t0)


#: the problems: (example, its start, IPOPT with one-sided barriers, L-BFGS run); see the docstring
PROBLEMS = {
    "sphere": (sphere_example, lambda prob: np.asarray(feasible_start(prob).path), False, True),
    "passing": (passing_example, lambda prob: np.asarray(latitude_start(prob)), True, False),
}


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--steps", type=int, nargs="+", default=[32, 64, 128, 256, 512])
    parser.add_argument("--problems", nargs="+", choices=list(PROBLEMS), default=list(PROBLEMS))
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--lbfgs-max-iter", type=int, default=20000)
    parser.add_argument("--replot", action="store_true", help="redraw the PNG from the JSON only")
    parser.add_argument("--out", default="vs_ipopt", help="results/<out>.json and .png")
    parser.add_argument("--one-core", action="store_true", help="run every solver on one core (set at start)")
    args = parser.parse_args()
    out = pathlib.Path(__file__).parent / "results"
    if args.replot:
        saved = json.loads((out / f"{args.out}.json").read_text())
        plot(saved["rows"], out, args.out, saved["meta"].get("small_loop_bytes", 0), saved["meta"].get("cores_used"))
        return
    rows = []
    for name in args.problems:
        example, start_of, constrained, with_lbfgs = PROBLEMS[name]
        for N in args.steps:
            prob = example(steps=N)
            init = start_of(prob)
            row = dict(problem=name, steps=N, start_energy=float(rv.energy(prob, init)))
            first = rv.solve(prob, init=init)  # compiles (or loads) the solver's program
            ipopt, ipopt_row = _ipopt(prob, init, constrained)
            fatrop, fatrop_row = _fatrop(prob, init, constrained)
            solved = first.path  # the start of rvplan's per-call cost (no iteration: FIXED_COST)
            seconds = lambda sol, wall: sol.solve_time  # noqa: E731
            runs = _interleaved(
                {
                    "rvplan": (lambda: rv.solve(prob, init=init), seconds),
                    "rvplan again": (lambda: rv.solve(prob, init=init), seconds),
                    "ipopt": (ipopt, _wall),
                    "rvplan from its solution": (lambda: rv.solve(prob, init=solved), seconds),
                    "fatrop": (fatrop, _wall),
                },
                args.repeats,
            )
            sol, solve_s = runs["rvplan"]
            k = max(sol.iterations, 1)
            fixed, fixed_s = runs["rvplan from its solution"]
            row["rvplan"] = dict(
                status=sol.status,
                iterations=sol.iterations,
                energy=float(sol.energy),
                compile_s=first.compile_time,
                solve_s=solve_s,
                ms_per_iteration=1e3 * solve_s / k,
                again_s=runs["rvplan again"][1],
                again_ms_per_iteration=1e3 * runs["rvplan again"][1] / k,
                fixed_s=fixed_s,
                fixed_iterations=fixed.iterations,
                marginal_ms_per_iteration=1e3 * (solve_s - fixed_s) / k,
            )
            row["ipopt"] = ipopt_row(*runs["ipopt"])
            row["fatrop"] = fatrop_row(*runs["fatrop"])
            if with_lbfgs:
                row["lbfgs"] = _lbfgs(prob, init, args.lbfgs_max_iter)
            rows.append(row)
            rp, ip, fa = row["rvplan"], row["ipopt"], row["fatrop"]

            def rel(r):
                return abs(r["energy"] - rp["energy"]) / abs(rp["energy"])

            line = (
                f"{name:8s} N={N:4d} | rvplan {rp['iterations']:3d} it {rp['solve_s'] * 1e3:8.2f} ms "
                f"({rp['ms_per_iteration']:.3f} ms/it; again {rp['again_ms_per_iteration']:.3f}; per call "
                f"{rp['fixed_s'] * 1e3:.2f} ms + {rp['marginal_ms_per_iteration']:.3f} ms/it) "
                f"J={rp['energy']:.10f} (compile {rp['compile_s']:.1f} s) | "
                f"IPOPT {ip['iterations']:4d} it {ip['solve_s'] * 1e3:8.1f} ms (|dJ|/J {rel(ip):.0e}, "
                f"{ip['status']}) | "
                f"FATROP {fa['iterations']:4d} it {fa['solve_s'] * 1e3:8.1f} ms (|dJ|/J {rel(fa):.0e}, {fa['status']})"
            )
            if with_lbfgs:
                lbr = row["lbfgs"]
                line += f" | L-BFGS {lbr['iterations']:6d} it {lbr['solve_s']:7.2f} s J={lbr['energy']:.10f}"
            best = min(ip["solve_s"], fa["solve_s"])
            print(line + f" | speed-up vs the faster {best / rp['solve_s']:.1f}x", flush=True)
    out.mkdir(exist_ok=True)
    meta = dict(
        machine=platform.processor() or platform.machine(),
        cpus=os.cpu_count(),
        cores_used=len(os.sched_getaffinity(0)),
        jax=jax.__version__,
        casadi=ca.__version__,
        backend=jax.default_backend(),
        small_loop_bytes=small_loop_bytes(),
    )
    (out / f"{args.out}.json").write_text(json.dumps(dict(meta=meta, rows=rows), indent=2))
    plot(rows, out, args.out, small_loop_bytes(), meta["cores_used"])


def plot(rows, out, stem="vs_ipopt", loop_bytes=0, cores=None):
    import matplotlib
    from _plotting import label_ticks

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    problems = list(dict.fromkeys(r.get("problem", "sphere") for r in rows))
    titles = {
        "sphere": "paper's S² example, rvplan's feasible start",
        "passing": "passing a cap, latitude start (hard)",
    }
    fig, axes = plt.subplots(1, len(problems), figsize=(5.5 * len(problems), 4), constrained_layout=True, squeeze=False)
    series = (
        ("rvplan", "rvplan (banded Newton)", "o"),
        ("ipopt", "CasADi + IPOPT", "s"),
        ("fatrop", "CasADi + FATROP", "D"),
        ("lbfgs", "scipy L-BFGS-B", "^"),
    )
    for ax, name in zip(axes[0], problems):
        sub = [r for r in rows if r.get("problem", "sphere") == name]
        Ns = [r["steps"] for r in sub]
        for key, label, m in series:
            if all(key in r for r in sub):
                ax.loglog(Ns, [r[key]["solve_s"] for r in sub], marker=m, label=label)
        J = {r["steps"]: r["rvplan"]["energy"] for r in sub}
        other = [(r["steps"], r[key]["solve_s"]) for r in sub for key in ("ipopt", "fatrop")
                 if key in r and abs(r[key]["energy"] - J[r["steps"]]) > 1e-6 * abs(J[r["steps"]])]  # fmt: skip
        if other:  # not the same minimiser: not a like-for-like time
            ax.loglog(*zip(*other), "o", ms=14, mfc="none", mec="red", label="at another minimum (J_h differs)")
        ax.set_xlabel("N")
        ax.set_ylabel("warm solve time (s, median)")
        ax.set_title(titles.get(name, name), fontsize=10)
        ax.grid(True, which="both", alpha=0.3)
        ax.legend()
        label_ticks(ax, Ns)
    whole = "\nrvplan: a whole solve as one kernel (RVPLAN_SMALL_LOOPS=whole)" if loop_bytes >= WHOLE_LOOP_BYTES else ""
    one = ", every solver on one core" if cores == 1 else ""
    fig.suptitle("Same J_h, same start, each solver built once" + one + whole)  # (two lines: the long one was cut)
    fig.savefig(out / f"{stem}.png", dpi=110)
    print(f"wrote {out / stem}.json and {stem}.png")


if __name__ == "__main__":
    main()
