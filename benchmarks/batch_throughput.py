"""solve_batch throughput against batch size, and against CasADi + IPOPT one problem at a time.

The family: the paper's S² example (2 agents, polar cap, collision, case 2) at N = 64 with
the barrier weights (τ, σ) spread over a log grid (τ ∈ [0.3, 3], σ ∈ [0.1, 1]); every
problem starts from its own feasible start (rvplan's detour), handed to both solvers. rvplan
solves B problems as one vmapped program sharded over ``jax.devices()`` (one CPU device here;
every GPU of a machine where there are GPUs); IPOPT solves them one after another with one
CasADi solver built once, (τ, σ) as NLP parameters. Times are medians over ``--repeats``
runs after a warm-up; rvplan's compile time (one per batch size) is reported apart, as is
CasADi's setup.

    python benchmarks/batch_throughput.py [--steps 64] [--batch 1 4 16 64 256] [--ipopt 16]

Runs unchanged on a GPU machine (the IPOPT baseline is skipped where CasADi is missing).
"""

from __future__ import annotations

import argparse
import json
import pathlib
import platform
import time

import jax

jax.config.update("jax_enable_x64", True)
import numpy as np  # noqa: E402

import rvplan as rv  # noqa: E402
from rvplan.examples import sphere_example  # noqa: E402
from rvplan.starts import feasible_start  # noqa: E402


def family(count, steps):
    """``count`` problems of one structure: (τ, σ) on a log grid (deterministic order)."""
    rng = np.random.default_rng(0)
    taus = np.exp(rng.uniform(np.log(0.3), np.log(3.0), count))
    sigmas = np.exp(rng.uniform(np.log(0.1), np.log(1.0), count))
    probs = [sphere_example(steps=steps, tau=float(t), sigma=float(s)) for t, s in zip(taus, sigmas)]
    return probs, taus, sigmas


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--steps", type=int, default=64)
    parser.add_argument("--batch", type=int, nargs="+", default=[1, 4, 16, 64, 256])
    parser.add_argument("--ipopt", type=int, default=16, help="problems IPOPT solves one by one")
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    N, Bmax = args.steps, max(args.batch)
    probs, taus, sigmas = family(max(Bmax, args.ipopt), N)
    t0 = time.perf_counter()
    starts = [feasible_start(p) for p in probs]
    start_time = (time.perf_counter() - t0) / len(probs)
    init = np.stack([np.asarray(s.path) for s in starts])
    meta = dict(
        machine=platform.processor() or platform.machine(),
        cpus=__import__("os").cpu_count(),
        jax=jax.__version__,
        backend=jax.default_backend(),
        devices=[str(d) for d in jax.devices()],
        steps=N,
        feasible_start_s_per_problem=start_time,
    )
    rows = []
    for B in args.batch:
        sols = rv.solve_batch(probs[:B], init=init[:B])  # warm-up, pays the compile
        times = [rv.solve_batch(probs[:B], init=init[:B]).solve_time for _ in range(args.repeats)]
        t = float(np.median(times))
        rows.append(
            dict(
                batch=B,
                compile_s=sols.compile_time,
                solve_s=t,
                per_problem_s=t / B,
                throughput=B / t,
                converged=int(np.sum(sols.converged)),
                max_iterations=int(np.max(sols.iterations)),
                mean_iterations=float(np.mean(sols.iterations)),
                energies=[float(e) for e in sols.energy],
            )
        )
        r = rows[-1]
        print(
            f"batch {B:4d}: {r['converged']:4d}/{B} converged, iterations mean {r['mean_iterations']:.1f} "
            f"max {r['max_iterations']:3d}, solve {t * 1e3:8.1f} ms (median), {r['throughput']:8.1f} problems/s, "
            f"compile {r['compile_s']:.1f} s"
        )
    baseline = None
    try:
        import casadi as ca
        from vs_ipopt import casadi_problem
    except ImportError as e:
        print(f"IPOPT baseline skipped ({e})")
    else:
        t0 = time.perf_counter()
        Z, J, g, P = casadi_problem(probs[0], parametric=True)
        opts = {"ipopt.print_level": 0, "print_time": 0, "ipopt.tol": 1e-10, "ipopt.max_iter": 3000}
        solver = ca.nlpsol("ipopt", "ipopt", {"x": Z, "f": J, "g": g, "p": P}, opts)
        setup = time.perf_counter() - t0
        per, iters, energies = [], [], []
        for i in range(args.ipopt):
            z0 = init[i][:, 1:-1].reshape(-1)
            p = [float(taus[i]), float(sigmas[i])]
            ts = []
            for _ in range(args.repeats + 1):
                t0 = time.perf_counter()
                res = solver(x0=z0, p=p, lbg=0, ubg=0)
                ts.append(time.perf_counter() - t0)
            per.append(float(np.median(ts[1:])))
            iters.append(int(solver.stats()["iter_count"]))
            zs = np.asarray(res["x"]).reshape(probs[i].n_agents, N - 1, 3)
            path = init[i].copy()
            path[:, 1:-1] = zs / np.linalg.norm(zs, axis=-1, keepdims=True)
            energies.append(float(rv.energy(probs[i], path)))
        baseline = dict(
            problems=args.ipopt,
            setup_s=setup,
            per_problem_s=float(np.mean(per)),
            throughput=1.0 / float(np.mean(per)),
            mean_iterations=float(np.mean(iters)),
            energies=energies,
        )
        print(
            f"IPOPT one by one ({args.ipopt} problems): {baseline['per_problem_s'] * 1e3:.1f} ms per problem, "
            f"{baseline['throughput']:.1f} problems/s, {baseline['mean_iterations']:.1f} iterations, "
            f"setup {setup:.2f} s"
        )
        k = min(args.ipopt, Bmax)
        big = next(r for r in rows if r["batch"] == Bmax)
        dJ = max(abs(a - b) for a, b in zip(big["energies"][:k], energies[:k]))
        print(f"max |J_h(rvplan) - J_h(IPOPT)| over the first {k} problems: {dJ:.2e}")
        for r in rows:
            r["vs_ipopt"] = r["throughput"] / baseline["throughput"]
            print(f"batch {r['batch']:4d}: throughput {r['vs_ipopt']:.1f}x IPOPT one by one")
        baseline["max_energy_difference"] = dJ
    out = pathlib.Path(__file__).parent / "results"
    out.mkdir(exist_ok=True)
    name = f"batch_throughput_{jax.default_backend()}"
    (out / f"{name}.json").write_text(json.dumps(dict(meta=meta, rows=rows, ipopt=baseline), indent=2))
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5.5, 4), constrained_layout=True)
    Bs = [r["batch"] for r in rows]
    ax.loglog(Bs, [r["throughput"] for r in rows], "o-", label=f"rvplan solve_batch ({jax.default_backend()})")
    if baseline is not None:
        ax.axhline(baseline["throughput"], color="C1", ls="--", label="CasADi + IPOPT, one by one")
    ax.set_xlabel("batch size")
    ax.set_ylabel("problems solved per second")
    ax.set_title(f"S² example, N = {N}, (τ, σ) varied")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend()
    fig.savefig(out / f"{name}.png", dpi=110)
    print(f"wrote {out / name}.json and .png")


if __name__ == "__main__":
    main()
