"""Many agents (issues 8, 20): rvplan Newton–CG, n = 8 … 1024, vs IPOPT, in two scenarios.

* ``--scenario flights`` (sparse, flatters rvplan): random regional flights over the globe
  drawn conflict-free (``flights_example``), from rvplan's feasible start;
* ``--scenario rings`` (dense, does not): two counter-rotating rings around a polar cap
  whose agents pass agents of the other ring (``dense_rings_example``: up to 128 agents 1.5
  spacings of travel and the collision cut off at 0.3, above that 0.15 rad of travel and a
  cut-off of 0.15, as issue 20 sets them), from the agents' latitude circles
  (``latitude_start``);
* ``--scenario scaled-rings`` (dense at a fixed density): the 128-agent rings scaled to n
  agents, every length of the pattern (ring gap, cut-off, start's bend) with the ring spacing
  s = 4π/n, σ with s⁴ and τ with s², so that the partners per agent and the pair and cap terms
  relative to the kinetic ones stay those of 128 agents (locally each n is the same problem,
  n/128 times around the ring), from ``alternating_start`` (the latitude circles' symmetric
  saddle makes iteration counts a matter of rounding): the CG steps per Newton iteration
  against n at fixed density.

Every n runs in its own process (peak memory is that process's max RSS): a fresh first
call (start, compile, solve, certificate: what a user waits for), then the solve again
(compiled). CasADi + IPOPT (exact Hessian, MUMPS) solves the same J_h (the same C² cut-off
potentials, every pair written out) from the same start for the n given by ``--ipopt``.
In the rings scenarios it gets the cap as one-sided constraints (θ − r ≥ 0 at every free node,
and d² − (2d)² ≥ 0 for every pair where the collision has a radius d > 0; vs_ipopt.py's
``one_sided``): the paper's τ/(θ − r)² is finite inside a cap, and without them IPOPT ends there
(8 rings: 'Solve_Succeeded' at a path whose J_h is +∞; with them it reaches rvplan's J_h). The
flights' IPOPT, whose minimum is J_h's without them, runs unconstrained (the pair constraints
there doubled its set-up time: 8 flights 14 → 28 s). ``--ipopt-barriers one-sided | none``
overrides the scenario's choice.
Writes results/<out>.json and .png and prints a table with the CG steps per Newton
iteration and the mean listed partners per agent (the density).

    python benchmarks/many_agents.py                 # flights, n = 8 … 1024, IPOPT for 8 and 16
    python benchmarks/many_agents.py --scenario rings --agents 8 32 128 1024 --ipopt 8 --out many_agents_rings
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).parent


def _problem(scenario, n, steps, seed):
    """The scenario's problem and start (None: rvplan's feasible start)."""
    from rvplan.examples import alternating_start, dense_rings_example, flights_example, latitude_start

    if scenario == "flights":
        return flights_example(n_agents=n, steps=steps, seed=seed), None
    if scenario == "scaled-rings":
        f = 128 / n  # the ring spacing over 128 agents'
        prob = dense_rings_example(
            n, steps=steps, travel=1.5, cutoff=0.3 * f, gap=0.05 * f, sigma=0.05 * f**4, tau=1e-3 * f**2
        )
        return prob, alternating_start(prob, amplitude=0.03 * f)
    if n <= 128:  # 1.5 spacings, the collision cut off at 0.3 (issue 20's 8 … 128 agents)
        prob = dense_rings_example(n, steps=steps, travel=1.5, cutoff=0.3)
    else:  # the same 0.15 rad as 128 agents travel, cut off at 0.15 (issue 20's 1,024)
        prob = dense_rings_example(n, steps=steps, travel=0.15 / (4 * np.pi / n), cutoff=0.15)
    return prob, latitude_start(prob)


def _rvplan(scenario, n, steps, seed):
    import jax

    jax.config.update("jax_enable_x64", True)
    import rvplan as rv
    from rvplan import neighbors as nbm

    t0 = time.perf_counter()
    prob, init = _problem(scenario, n, steps, seed)
    built = time.perf_counter() - t0
    t0 = time.perf_counter()
    sol = rv.solve(prob, init=init)
    rep_c = rv.clearance(prob, sol.path)
    first = time.perf_counter() - t0
    again = rv.solve(prob, init=init)
    partners = float(2 * np.mean(np.asarray(nbm.solver_lists(prob, sol.path).count)))
    return dict(
        agents=n,
        partners=partners,
        method=sol.method,
        status=sol.status,
        converged=bool(sol.converged),
        certified=bool(rep_c.feasible),
        pair_gap=rep_c.pair_gap,
        obstacle_clearance=rep_c.obstacle,
        iterations=sol.iterations,
        cg_iterations=sol.cg_iterations,
        capacity=sol.capacity,
        energy=float(sol.energy),
        build_s=built,
        first_call_s=first,
        compile_s=sol.compile_time,
        solve_s=again.solve_time,
        peak_rss_mb=resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
    )


def _ipopt(scenario, n, steps, seed, barriers):
    import casadi as ca
    import jax

    jax.config.update("jax_enable_x64", True)
    import rvplan as rv
    from rvplan.starts import feasible_start

    sys.path.insert(0, str(HERE))
    from vs_ipopt import _dist, casadi_transcription, one_sided

    prob, init = _problem(scenario, n, steps, seed)
    init = np.asarray(feasible_start(prob).path) if init is None else np.asarray(init)
    t0 = time.perf_counter()
    N = prob.steps

    def cut(f, f1, f2, s, s0):  # the C² cut-off of rvplan.potentials.c2_cutoff, written out
        return ca.if_else(s < s0, f(s) - f(s0) - f1(s0) * (s - s0) - 0.5 * f2(s0) * (s - s0) ** 2, 0)

    col = prob.collision
    sig, r2, s0 = float(col.sigma), (2 * float(col.radius)) ** 2, float(col.cutoff) ** 2 - (2 * float(col.radius)) ** 2

    def potential(nodes, k):
        V = 0
        for ob in prob.obstacles:
            tau, r, c = float(ob.tau), float(ob.radius), ca.DM(np.asarray(ob.center))
            for i in range(n):
                gap = _dist(c, nodes[i][k]) - r
                if ob.cutoff is None:  # the paper's τ/(θ − r)² (the rings' cap)
                    V += tau / gap**2
                else:
                    rho = float(ob.cutoff)
                    V += cut(lambda s: tau / s**2, lambda s: -2 * tau / s**3, lambda s: 6 * tau / s**4, gap, rho)
        for i in range(n):
            for j in range(i + 1, n):
                s = _dist(nodes[i][k], nodes[j][k]) ** 2 - r2
                V += cut(lambda q: sig / q, lambda q: -sig / q**2, lambda q: 2 * sig / q**3, s, s0)
        return V

    Z, J, g = casadi_transcription(prob, potential)
    lbg = ubg = 0
    if barriers == "one-sided":  # vacuous pair constraints (d² ≥ 0 where d = 0) left out
        g, lbg, ubg = one_sided(prob, Z, g, pairs=float(col.radius) > 0)
    opts = {"ipopt.print_level": 0, "print_time": 0, "ipopt.tol": 1e-10, "ipopt.max_iter": 3000}
    solver = ca.nlpsol("ipopt", "ipopt", {"x": Z, "f": J, "g": g}, opts)
    setup = time.perf_counter() - t0
    t0 = time.perf_counter()
    res = solver(x0=init[:, 1:-1].reshape(-1), lbg=lbg, ubg=ubg)
    solve = time.perf_counter() - t0
    zs = np.asarray(res["x"]).reshape(n, N - 1, 3)
    path = init.copy()
    path[:, 1:-1] = zs / np.linalg.norm(zs, axis=-1, keepdims=True)
    return dict(
        agents=n,
        barriers=barriers,
        status=solver.stats()["return_status"],
        iterations=int(solver.stats()["iter_count"]),
        energy=float(rv.energy(prob, path)),
        setup_s=setup,
        solve_s=solve,
        first_call_s=setup + solve,
        peak_rss_mb=resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
    )


def _child(scenario, kind, n, steps, seed, barriers):
    out = subprocess.run(
        [sys.executable, __file__, "--child", kind, str(n), "--steps", str(steps), "--seed", str(seed)]
        + ["--scenario", scenario, "--ipopt-barriers", barriers],
        capture_output=True,
        text=True,
        env=dict(os.environ),
    )
    if out.returncode != 0:
        return dict(agents=n, error=out.stderr[-2000:])
    return json.loads(out.stdout.strip().splitlines()[-1])


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--agents", type=int, nargs="+", default=[8, 16, 32, 64, 128, 256, 512, 1024])
    parser.add_argument("--ipopt", type=int, nargs="*", default=[8, 16])
    parser.add_argument("--steps", type=int, default=64)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--scenario", choices=["flights", "rings", "scaled-rings"], default="flights")
    parser.add_argument(
        "--ipopt-barriers", choices=["one-sided", "none"], default=None,
        help="IPOPT's caps (and pairs with a radius) as one-sided constraints or not; default: one-sided for the "
        "rings (without, IPOPT ends inside the cap), none for the flights",
    )  # fmt: skip
    parser.add_argument("--child", nargs=2)
    parser.add_argument("--out", default="many_agents", help="results/<out>.json and .png")
    parser.add_argument("--replot", action="store_true", help="redraw the PNG from the JSON only")
    args = parser.parse_args()
    if args.ipopt_barriers is None:
        args.ipopt_barriers = "none" if args.scenario == "flights" else "one-sided"
    if args.replot:
        meta = json.loads((HERE / "results" / f"{args.out}.json").read_text())
        plot(meta["rows"], meta["steps"], HERE / "results" / f"{args.out}.png", meta.get("scenario", "flights"))
        return
    if args.child:
        kind, n = args.child[0], int(args.child[1])
        if kind == "rvplan":
            row = _rvplan(args.scenario, n, args.steps, args.seed)
        else:
            row = _ipopt(args.scenario, n, args.steps, args.seed, args.ipopt_barriers)
        print(json.dumps(row))
        return
    rows = []
    for n in args.agents:
        row = {"agents": n, "rvplan": _child(args.scenario, "rvplan", n, args.steps, args.seed, args.ipopt_barriers)}
        if n in args.ipopt:
            row["ipopt"] = _child(args.scenario, "ipopt", n, args.steps, args.seed, args.ipopt_barriers)
        rows.append(row)
        print(json.dumps(row), flush=True)
    import jax

    meta = dict(
        scenario=args.scenario, steps=args.steps, seed=args.seed, backend=jax.default_backend(), cpus=os.cpu_count(),
        rows=rows,
    )  # fmt: skip
    out = HERE / "results" / f"{args.out}.json"
    out.write_text(json.dumps(meta, indent=1))
    print(
        f"\n{'n':>5} {'partners':>8} {'method':>10} {'it':>4} {'cg':>5} {'cg/it':>5} {'first s':>8} {'compile s':>9} "
        f"{'solve s':>8} {'RSS MB':>7}  {'IPOPT it':>8} {'IPOPT s':>8}  J (rvplan / IPOPT)"
    )
    for r in rows:
        a, b = r["rvplan"], r.get("ipopt", {})
        if "error" in a:
            print(f"{r['agents']:>5} failed: {a['error'][-200:]}")
            continue
        ip = f"{b.get('iterations', ''):>8} {b.get('first_call_s', float('nan')):>8.2f}" if b else " " * 17
        je = f"{a['energy']:.8g}" + (f" / {b['energy']:.8g}" if b and "energy" in b else "")
        per = a["cg_iterations"] / max(a["iterations"], 1)
        print(
            f"{r['agents']:>5} {a.get('partners', float('nan')):>8.1f} {a['method']:>10} {a['iterations']:>4} "
            f"{a['cg_iterations']:>5} {per:>5.1f} {a['first_call_s']:>8.2f} {a['compile_s']:>9.2f} "
            f"{a['solve_s']:>8.2f} {a['peak_rss_mb']:>7.0f}  {ip}  {je}  {a['status']}"
        )
    plot(rows, args.steps, HERE / "results" / f"{args.out}.png", args.scenario)


def plot(rows, steps, path, scenario="flights"):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ok = [r for r in rows if "error" not in r["rvplan"]]
    ns = [r["agents"] for r in ok]
    fig, ax = plt.subplots(1, 3, figsize=(15, 4))
    ax[0].loglog(ns, [r["rvplan"]["first_call_s"] for r in ok], "o-", label="rvplan first call (compile incl.)")
    ax[0].loglog(ns, [r["rvplan"]["solve_s"] for r in ok], "s-", label="rvplan solve (compiled)")
    ip = [r for r in ok if "ipopt" in r and "first_call_s" in r["ipopt"]]
    if ip:
        ax[0].loglog(
            [r["agents"] for r in ip],
            [r["ipopt"]["first_call_s"] for r in ip],
            "^-",
            label="CasADi+IPOPT (setup + solve)",
        )
    ax[0].set_xlabel("agents n")
    ax[0].set_ylabel("seconds")
    ax[0].legend()
    title = {"flights": "flights (sparse)", "rings": "dense rings", "scaled-rings": "dense rings, fixed density"}
    ax[0].set_title(f"{title[scenario]} on S², N = {steps}")
    # linear axes: linear growth in n reads as a straight line
    ax[1].plot(ns, [r["rvplan"]["peak_rss_mb"] for r in ok], "o-", label="rvplan peak RSS (MB)")
    ax[1].set_xlabel("agents n")
    ax[1].set_ylabel("MB")
    ax[1].set_ylim(0, None)
    ax[1].grid(True, alpha=0.3)
    ax[1].legend()
    ax[1].set_title("memory (linear axes)")
    cg = [r for r in ok if r["rvplan"]["method"] == "newton-cg"]
    per = [r["rvplan"]["cg_iterations"] / max(r["rvplan"]["iterations"], 1) for r in cg]
    ax[2].semilogx([r["agents"] for r in cg], per, "o-", label="CG steps per Newton iteration")
    ax[2].semilogx([r["agents"] for r in cg], [r["rvplan"]["partners"] for r in cg], "s--", label="partners per agent")
    ax[2].minorticks_off()
    ax[2].set_xticks([r["agents"] for r in cg], [str(r["agents"]) for r in cg])
    ax[2].set_xlabel("agents n")
    ax[2].set_ylim(0, None)
    ax[2].grid(True, alpha=0.3)
    ax[2].legend()
    ax[2].set_title("Newton–CG: CG steps and density")
    fig.tight_layout()
    fig.savefig(path, dpi=110)


if __name__ == "__main__":
    main()
