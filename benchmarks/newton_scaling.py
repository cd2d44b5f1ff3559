"""Newton's iterations, compile and solve time against N and against the number of agents.

* N: the paper's S² two-agent example (``sphere_example``), N = 32 … 4096;
* agents: counter-rotating rings around a polar cap (``ring_example``), n = 2 … 16 at N = 64
  (the Hessian's blocks are 2n × 2n, so a dense block costs O(n³) per node).

Prints two tables and writes benchmarks/results/newton_scaling.json and .png. Solve times are
medians over repeats after a warm-up run (the warm-up also pays the compile, reported apart).

    python benchmarks/newton_scaling.py [--steps 32 64 ... 4096] [--agents 2 4 8 16] [--repeats 5] [--out NAME]

XLA:CPU's small loops as the command line asks for them (``RVPLAN_SMALL_LOOPS``, ``rvplan._programs``;
the setting is recorded in the JSON's meta).
"""

from __future__ import annotations

import argparse
import json
import pathlib
import platform
import time

from rvplan._programs import request_small_loops, small_loop_bytes

request_small_loops()  # XLA:CPU's small loops as kernels (rvplan._programs; RVPLAN_SMALL_LOOPS=0: not)
import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)
import numpy as np  # noqa: E402

import rvplan as rv  # noqa: E402
from rvplan.examples import ring_example, sphere_example  # noqa: E402


def measure(prob, repeats):
    t0 = time.perf_counter()
    first = rv.solve(prob)
    first_call = time.perf_counter() - t0
    sols = [rv.solve(prob) for _ in range(repeats)]
    t = float(np.median([s.solve_time for s in sols]))
    sol = sols[-1]
    return dict(
        status=sol.status,
        converged=sol.converged,
        iterations=sol.iterations,
        energy=float(sol.energy),
        grad_norm=sol.grad_norm,
        compile_s=first.compile_time,
        first_call_s=first_call,
        solve_median_s=t,
        per_iteration_s=t / max(sol.iterations, 1),
    )


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--steps", type=int, nargs="+", default=[32, 64, 128, 256, 512, 1024, 2048, 4096])
    parser.add_argument("--agents", type=int, nargs="+", default=[2, 4, 8, 16])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--replot", action="store_true", help="redraw the PNG from the JSON only")
    parser.add_argument("--out", default="newton_scaling", help="results/<out>.json and .png")
    args = parser.parse_args()
    out = pathlib.Path(__file__).parent / "results"
    if args.replot:
        data = json.loads((out / f"{args.out}.json").read_text())
        plot(data["steps"], data["agents"], out, args.out)
        return
    by_n, by_agents = [], []
    for N in args.steps:
        r = dict(steps=N, agents=2, **measure(sphere_example(steps=N), args.repeats))
        by_n.append(r)
        print(
            f"N={N:5d} n=2   {r['status']:26s} iters={r['iterations']:3d}  J={r['energy']:.10f}  "
            f"compile={r['compile_s']:.1f}s  solve={r['solve_median_s'] * 1e3:8.1f}ms  "
            f"per iteration={r['per_iteration_s'] * 1e3:.2f}ms"
        )
    for n in args.agents:
        r = dict(steps=64, agents=n, **measure(ring_example(n, steps=64), args.repeats))
        by_agents.append(r)
        print(
            f"N=   64 n={n:<3d} {r['status']:26s} iters={r['iterations']:3d}  J={r['energy']:.10f}  "
            f"compile={r['compile_s']:.1f}s  solve={r['solve_median_s'] * 1e3:8.1f}ms  "
            f"per iteration={r['per_iteration_s'] * 1e3:.2f}ms"
        )
    out.mkdir(exist_ok=True)
    meta = dict(
        machine=platform.processor() or platform.machine(),
        cpus=__import__("os").cpu_count(),
        jax=jax.__version__,
        backend=jax.default_backend(),
        small_loop_bytes=small_loop_bytes(),
    )
    (out / f"{args.out}.json").write_text(json.dumps(dict(meta=meta, steps=by_n, agents=by_agents), indent=2))
    plot(by_n, by_agents, out, args.out)


def plot(by_n, by_agents, out, stem="newton_scaling"):
    import matplotlib
    from _plotting import label_ticks

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(13, 3.8), constrained_layout=True)
    Ns = np.array([r["steps"] for r in by_n])
    t = np.array([r["solve_median_s"] for r in by_n])
    axes[0].loglog(Ns, t, "o-", label="solve (median)")
    axes[0].loglog(Ns, t[0] * Ns / Ns[0], "k:", label="∝ N")
    axes[0].set_xlabel("N")
    axes[0].set_ylabel("seconds")
    axes[0].set_title("S² example: time vs N")
    axes[1].semilogx(Ns, [r["iterations"] for r in by_n], "o-")
    axes[1].set_ylim(0, None)
    axes[1].set_xlabel("N")
    axes[1].set_ylabel("Newton iterations")
    axes[1].set_title("iterations vs N")
    ns = np.array([r["agents"] for r in by_agents])
    axes[2].loglog(ns, [r["per_iteration_s"] * 1e3 for r in by_agents], "o-", label="per iteration")
    axes[2].loglog(ns, [r["solve_median_s"] * 1e3 for r in by_agents], "s-", label="solve")
    axes[2].set_xlabel("agents n (N = 64)")
    axes[2].set_ylabel("milliseconds")
    axes[2].set_title("rings around a cap: time vs agents")
    for ax in axes:
        ax.grid(True, which="both", alpha=0.3)
    label_ticks(axes[0], Ns)
    label_ticks(axes[1], Ns)
    label_ticks(axes[2], ns)
    axes[0].legend()
    axes[2].legend()
    fig.savefig(out / f"{stem}.png", dpi=110)
    print(f"wrote {out / stem}.json and .png")


if __name__ == "__main__":
    main()
