"""solve_batch throughput against batch size and CPU devices, against CasADi + IPOPT one by one.

Two families of N = 64 problems, each problem from its own start, handed to both solvers:

* ``--family passing`` (the default; issue 19's): copies of the passing example
  (``passing_example``: two agents beside a polar cap, κ = 0.1, σ = 0.5, τ = 1e-3) rotated
  about the cap's axis, each from its agents' latitude circles (``latitude_start``: the hard
  start, barriers felt from the first iteration). Every copy needs the same iterations: the
  case that flatters a batch, since a vmapped loop runs until its slowest member stops.
  IPOPT gets the barriers as one-sided constraints (as in ``vs_ipopt.py``), one solver
  built per problem (setup apart), re-solved warm.
* ``--family sphere``: the paper's S² example with the barrier weights (τ, σ) spread over a
  log grid (τ ∈ [0.3, 3], σ ∈ [0.1, 1]) from rvplan's feasible starts; the iterations
  differ between members (the batch waits for the slowest). IPOPT: one CasADi solver built
  once, (τ, σ) as NLP parameters.

rvplan solves B problems as one vmapped program sharded over ``jax.devices()``. On a CPU
JAX makes one device unless told otherwise, and one device runs a batch on one core;
``--cpu-devices 1 2`` runs the rvplan rows once per device count, each in a fresh process
that sets ``jax_num_cpu_devices`` before JAX starts (what a user sets, README
"Batches on a CPU"). Per row: the solver program's time (``solve_time``) and the whole
``rv.solve_batch`` call (checking the starts, the program, every path's certificate), as
medians over ``--repeats`` runs after a warm-up, the compile apart; IPOPT's is the warm
solve alone (its result is not certified).

    python benchmarks/batch_throughput.py [--family passing] [--batch 1 16 64 256] [--cpu-devices 1 2] [--out NAME]

Runs unchanged on a GPU machine (the IPOPT baseline is skipped where CasADi is missing).
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import platform
import subprocess
import sys
import time

import numpy as np

HERE = pathlib.Path(__file__).parent


def rotation_z(angle):
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def family(name, count, steps):
    """``count`` problems of one structure and their starts (stacked paths); for "sphere"
    also the (τ, σ) of each (the IPOPT parameters), else None."""
    from rvplan.examples import latitude_start, passing_example, sphere_example
    from rvplan.starts import feasible_start

    if name == "passing":
        base = passing_example(steps=steps)
        probs = []
        for angle in np.linspace(0.0, 2 * np.pi, count, endpoint=False):
            R = rotation_z(angle)  # about the cap's axis: the cap stays where it is
            probs.append(
                base.replace(
                    start=base.start @ R.T, start_velocity=base.start_velocity @ R.T,
                    end=base.end @ R.T, end_velocity=base.end_velocity @ R.T,
                )
            )  # fmt: skip
        return probs, np.stack([np.asarray(latitude_start(p)) for p in probs]), None
    rng = np.random.default_rng(0)
    taus = np.exp(rng.uniform(np.log(0.3), np.log(3.0), count))
    sigmas = np.exp(rng.uniform(np.log(0.1), np.log(1.0), count))
    probs = [sphere_example(steps=steps, tau=float(t), sigma=float(s)) for t, s in zip(taus, sigmas)]
    return probs, np.stack([np.asarray(feasible_start(p).path) for p in probs]), (taus, sigmas)


def _rvplan_rows(args):
    """The rvplan rows of one device count (run in a child process: the count is set before
    JAX starts)."""
    import jax

    jax.config.update("jax_num_cpu_devices", args.child)
    jax.config.update("jax_enable_x64", True)
    import rvplan as rv

    probs, init, _ = family(args.family, max(args.batch), args.steps)
    rows = []
    for B in args.batch:
        t0 = time.perf_counter()
        sols = rv.solve_batch(probs[:B], init=init[:B])  # warm-up, pays the compile
        first = time.perf_counter() - t0
        solve, whole = [], []
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            s = rv.solve_batch(probs[:B], init=init[:B])
            whole.append(time.perf_counter() - t0)
            solve.append(s.solve_time)
        t, w = float(np.median(solve)), float(np.median(whole))
        rows.append(
            dict(
                batch=B, devices=len(jax.devices()), compile_s=sols.compile_time, first_call_s=first,
                solve_s=t, call_s=w, throughput=B / t, call_throughput=B / w,
                converged=int(np.sum(sols.converged)), max_iterations=int(np.max(sols.iterations)),
                mean_iterations=float(np.mean(sols.iterations)), energies=[float(e) for e in sols.energy],
            )
        )  # fmt: skip
    return rows


def _ipopt(args, probs, init, params):
    """IPOPT one problem after another (warm): the baseline's dict, or None without CasADi."""
    try:
        import casadi as ca
        from vs_ipopt import casadi_problem, one_sided
    except ImportError as e:
        print(f"IPOPT baseline skipped ({e})")
        return None
    import rvplan as rv

    N = args.steps
    opts = {"ipopt.print_level": 0, "print_time": 0, "ipopt.tol": 1e-10, "ipopt.max_iter": 3000}
    setups, per, iters, energies = [], [], [], []
    solver = None
    for i in range(args.ipopt):
        t0 = time.perf_counter()
        if params is not None:  # one parametric solver for the whole family
            if solver is None:
                Z, J, g, P = casadi_problem(probs[0], parametric=True)
                solver = ca.nlpsol("ipopt", "ipopt", {"x": Z, "f": J, "g": g, "p": P}, opts)
            call = dict(p=[float(params[0][i]), float(params[1][i])], lbg=0, ubg=0)
        else:  # barriers one-sided, one solver per problem
            Z, J, g = casadi_problem(probs[i])
            g, lbg, ubg = one_sided(probs[i], Z, g)
            solver = ca.nlpsol("ipopt", "ipopt", {"x": Z, "f": J, "g": g}, opts)
            call = dict(lbg=lbg, ubg=ubg)
        setups.append(time.perf_counter() - t0)
        z0 = init[i][:, 1:-1].reshape(-1)
        ts = []
        for _ in range(args.repeats + 1):
            t0 = time.perf_counter()
            res = solver(x0=z0, **call)
            ts.append(time.perf_counter() - t0)
        per.append(float(np.median(ts[1:])))
        iters.append(int(solver.stats()["iter_count"]))
        zs = np.asarray(res["x"]).reshape(probs[i].n_agents, N - 1, 3)
        path = init[i].copy()
        path[:, 1:-1] = zs / np.linalg.norm(zs, axis=-1, keepdims=True)
        energies.append(float(rv.energy(probs[i], path)))
    return dict(
        problems=args.ipopt, setup_s=float(np.mean(setups)), per_problem_s=float(np.mean(per)),
        throughput=1.0 / float(np.mean(per)), mean_iterations=float(np.mean(iters)), energies=energies,
    )  # fmt: skip


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--family", choices=["passing", "sphere"], default="passing")
    parser.add_argument("--steps", type=int, default=64)
    parser.add_argument("--batch", type=int, nargs="+", default=[1, 16, 64, 256])
    parser.add_argument("--cpu-devices", type=int, nargs="+", default=[1, 2], help="a fresh process for each")
    parser.add_argument("--ipopt", type=int, default=8, help="problems IPOPT solves one by one")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--child", type=int, help=argparse.SUPPRESS)
    parser.add_argument("--replot", action="store_true", help="redraw the family's PNG from its JSON only")
    parser.add_argument("--out", help="results/<out>.json and .png (default batch_throughput_<family>_<backend>)")
    args = parser.parse_args()
    if args.replot:
        path = HERE / "results" / (args.out or f"batch_throughput_{args.family}_cpu")
        data = json.loads(path.with_suffix(".json").read_text())
        args.steps = data["meta"]["steps"]
        plot(data["rows"], data["ipopt"], args, path.with_suffix(".png"))
        return
    if args.child:
        print(json.dumps(_rvplan_rows(args)))
        return
    import jax

    jax.config.update("jax_enable_x64", True)
    rows = []
    for k in args.cpu_devices:
        cmd = [sys.executable, __file__, "--child", str(k), "--family", args.family, "--steps", str(args.steps)]
        cmd += ["--repeats", str(args.repeats), "--batch", *map(str, args.batch)]
        out = subprocess.run(cmd, capture_output=True, text=True, env=dict(os.environ))
        if out.returncode != 0:
            raise SystemExit(f"the rvplan child with {k} CPU devices failed:\n{out.stderr[-3000:]}")
        for r in json.loads(out.stdout.strip().splitlines()[-1]):
            rows.append(r)
            print(
                f"{r['devices']} device(s), batch {r['batch']:4d}: {r['converged']:4d}/{r['batch']} converged, "
                f"iterations mean {r['mean_iterations']:.1f} max {r['max_iterations']:3d}; program "
                f"{r['solve_s'] * 1e3:8.1f} ms ({r['throughput']:6.1f}/s), whole call {r['call_s'] * 1e3:8.1f} ms "
                f"({r['call_throughput']:6.1f}/s); compile {r['compile_s']:.1f} s",
                flush=True,
            )
    probs, init, params = family(args.family, max(max(args.batch), args.ipopt), args.steps)
    baseline = _ipopt(args, probs, init, params)
    if baseline is not None:
        print(
            f"IPOPT one by one ({args.ipopt} problems): {baseline['per_problem_s'] * 1e3:.1f} ms per problem, "
            f"{baseline['throughput']:.1f} problems/s, {baseline['mean_iterations']:.1f} iterations, "
            f"setup {baseline['setup_s']:.2f} s per solver"
        )
        for r in rows:
            k = min(args.ipopt, r["batch"])
            r["max_energy_difference"] = max(abs(a - b) for a, b in zip(r["energies"][:k], baseline["energies"][:k]))
            r["vs_ipopt"] = r["throughput"] / baseline["throughput"]
            r["call_vs_ipopt"] = r["call_throughput"] / baseline["throughput"]
            print(
                f"{r['devices']} device(s), batch {r['batch']:4d}: program {r['vs_ipopt']:5.1f}x, whole call "
                f"{r['call_vs_ipopt']:5.1f}x IPOPT one by one; max |dJ_h| {r['max_energy_difference']:.1e}"
            )
    meta = dict(
        machine=platform.processor() or platform.machine(), cpus=os.cpu_count(), jax=jax.__version__,
        backend=jax.default_backend(), family=args.family, steps=args.steps,
    )  # fmt: skip
    out = HERE / "results"
    out.mkdir(exist_ok=True)
    name = args.out or f"batch_throughput_{args.family}_{jax.default_backend()}"
    (out / f"{name}.json").write_text(json.dumps(dict(meta=meta, rows=rows, ipopt=baseline), indent=2))
    plot(rows, baseline, args, out / f"{name}.png")
    print(f"wrote {out / name}.json and .png")


def plot(rows, baseline, args, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4.2), constrained_layout=True)
    for i, k in enumerate(sorted({r["devices"] for r in rows})):
        mine = [r for r in rows if r["devices"] == k]
        Bs = [r["batch"] for r in mine]
        ax.loglog(Bs, [r["throughput"] for r in mine], "o-", color=f"C{i}", label=f"rvplan program, {k} CPU device(s)")
        ax.loglog(Bs, [r["call_throughput"] for r in mine], "s:", color=f"C{i}", label=f"whole call, {k} CPU device(s)")
    if baseline is not None:
        ax.axhline(baseline["throughput"], color="k", ls="--", label="CasADi + IPOPT, one by one (warm)")
        ax.axhline(20 * baseline["throughput"], color="0.5", ls=":", label="20× IPOPT (issue 19's target)")
    ax.set_xlabel("batch size")
    from _plotting import label_ticks  # noqa: PLC0415  (benchmarks/, beside this script)

    label_ticks(ax, sorted({r["batch"] for r in rows}))
    ax.set_ylabel("problems solved per second")
    title = "passing a cap, rotated copies, latitude start" if args.family == "passing" else "S² example, (τ, σ) varied"
    ax.set_title(f"{title}, N = {args.steps}", fontsize=10)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    fig.savefig(path, dpi=110)


if __name__ == "__main__":
    main()
