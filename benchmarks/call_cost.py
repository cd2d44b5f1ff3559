"""What a warm solve's call costs above its arithmetic (issue 19): the solver's compiled program
(what ``rv.solve`` times as ``solve_time``) called back to back, after work that evicts the
caches, and after a sleep, beside the same solve run inside one kernel, the call from its own
solution (no iteration: the per-call cost) and a trivial program with the same inputs and
outputs (the runtime's share).

Conditions, interleaved round by round so that each median samples the same minutes:

* ``in kernel``: ``IN_KERNEL_SOLVES`` solves in one ``lax.while_loop`` (``newton_profile``'s
  harness): the arithmetic, no call;
* ``hot``: the call right after the same call;
* ``after S MiB``: right after writing a buffer of S MiB (1: beyond the core's L2; 16 and 64:
  beyond the L3 of this project's 2-core AMD EPYC);
* ``after a sleep``: right after ``time.sleep`` of 1 or 10 ms (the core idles, others run);
* ``from its solution``: the same program from the converged path (0 iterations: one
  linearisation, the stop test and the call), hot and after 64 MiB;
* ``trivial``: a jitted program of the same input and output structure that only fills its
  outputs, hot and after 64 MiB.

Per problem the JSON holds the medians (ms) and the per-call / per-iteration split
``(solve − from its solution) / iterations``. Problems: the paper's S² example from rvplan's
feasible start and the passing one from the latitude circles (``vs_ipopt.py``'s), N = 128
unless ``--steps``. Writes benchmarks/results/<out>.json and .png.

    RVPLAN_SMALL_LOOPS=whole python benchmarks/call_cost.py [--steps 128] [--rounds 30] [--one-core]
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import platform
import sys
import time

if "--one-core" in sys.argv:  # before JAX starts its thread pool (``vs_ipopt.py``'s reason)
    os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})

from rvplan._programs import request_small_loops  # noqa: E402

request_small_loops()  # before JAX starts its backend (``newton_profile``'s too)
import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from newton_profile import IN_KERNEL_SOLVES, _in_kernel_ms  # noqa: E402

import rvplan as rv  # noqa: E402
from rvplan._programs import WHOLE_LOOP_BYTES, small_loop_bytes  # noqa: E402
from rvplan.examples import latitude_start, passing_example, sphere_example  # noqa: E402
from rvplan.solvers import minimise  # noqa: E402
from rvplan.starts import feasible_start, initial  # noqa: E402

solve_module = sys.modules["rvplan.solve"]
HERE = pathlib.Path(__file__).resolve().parent

PROBLEMS = {
    "sphere": (sphere_example, lambda p: feasible_start(p).path),
    "passing": (passing_example, latitude_start),
}
SWEEPS_MIB = (1, 16, 64)
SLEEPS_MS = (1, 10)


def _timed(f):
    t0 = time.perf_counter()
    jax.block_until_ready(f())
    return time.perf_counter() - t0


def measure(name, steps, rounds):
    example, start_of = PROBLEMS[name]
    prob = example(steps=steps)
    init = start_of(prob)
    sol = rv.solve(prob, init=init)
    tol = jax.device_put(np.asarray(1e-9, prob.start.dtype))
    max_step = solve_module._max_step(prob, "auto")
    it0, it_sol = initial(prob, init), initial(prob, sol.path)
    exe, _ = solve_module.compiled((prob, it0, tol), "newton", 200, max_step)
    out = exe(prob, it0, tol)
    fixed_iterations = int(exe(prob, it_sol, tol).iterations)
    fill = jax.jit(lambda p, i, t: jax.tree.map(lambda o: jnp.zeros(o.shape, o.dtype) + t.astype(o.dtype), out))
    trivial = fill.trace(prob, it0, tol).lower().compile()
    buffers = {s: np.ones(s * 2**20 // 8) for s in SWEEPS_MIB}

    def evict(s):
        buffers[s] += 0.0

    solve = lambda: exe(prob, it0, tol)  # noqa: E731
    from_solution = lambda: exe(prob, it_sol, tol)  # noqa: E731
    fill_outputs = lambda: trivial(prob, it0, tol)  # noqa: E731
    conditions = {"hot": (solve, lambda: jax.block_until_ready(solve()))}
    conditions |= {f"after {s} MiB": (solve, lambda s=s: evict(s)) for s in SWEEPS_MIB}
    conditions |= {f"after a {t} ms sleep": (solve, lambda t=t: time.sleep(t / 1e3)) for t in SLEEPS_MS}
    conditions |= {
        "from its solution, hot": (from_solution, lambda: jax.block_until_ready(from_solution())),
        "from its solution, after 64 MiB": (from_solution, lambda: evict(64)),
        "trivial, hot": (fill_outputs, lambda: jax.block_until_ready(fill_outputs())),
        "trivial, after 64 MiB": (fill_outputs, lambda: evict(64)),
    }
    for call, _ in conditions.values():  # warm-up
        jax.block_until_ready(call())
    times = {c: [] for c in conditions}
    for _ in range(rounds):
        for c, (call, before) in conditions.items():
            before()
            times[c].append(_timed(call))
    ms = {c: 1e3 * float(np.median(v)) for c, v in times.items()}
    run = lambda p, i: minimise("newton", p, i, jnp.asarray(1e-9, i.path.dtype), 200, max_step).energy  # noqa: E731
    loops, reductions = solve_module._loop_passes("newton", prob), solve_module._tree_reductions("newton", False)
    for c, it in (("in kernel", it0), ("from its solution, in kernel", it_sol)):
        ms[c] = _in_kernel_ms(run, (prob, it), IN_KERNEL_SOLVES, 5 * rounds, loops, reductions)
    k = max(sol.iterations, 1)
    row = dict(
        problem=name,
        steps=steps,
        iterations=sol.iterations,
        fixed_iterations=fixed_iterations,
        status=sol.status,
        ms=ms,
        per_iteration_ms={
            c: (ms[c] - ms[f]) / k
            for c, f in (
                ("in kernel", "from its solution, in kernel"),
                ("hot", "from its solution, hot"),
                ("after 64 MiB", "from its solution, after 64 MiB"),
            )
        },
    )
    print(f"\n{name}, N = {steps}: {sol.status}, {sol.iterations} iterations (from its solution {fixed_iterations})")
    for c in ("in kernel", *conditions):
        per = f"  {ms[c] / k:.3f} ms/it" if call_is_solve(c) else ""
        print(f"  {c:<36} {ms[c]:8.3f} ms{per}")
    for c, v in row["per_iteration_ms"].items():
        print(f"  per iteration beyond the call ({c}): {v:.3f} ms")
    return row


def call_is_solve(c):
    return not c.startswith(("from", "trivial"))


def plot(rows, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(rows), figsize=(6.5 * len(rows), 5.0), constrained_layout=True, squeeze=False)
    for ax, row in zip(axes[0], rows):
        ms = row["ms"]
        labels = [c for c in ms if call_is_solve(c)]
        ax.barh(range(len(labels)), [ms[c] for c in labels], color="tab:blue", label="the solve")
        fixed = ["from its solution, in kernel", "from its solution, hot", "from its solution, after 64 MiB"]
        where = [labels.index(c) for c in ("in kernel", "hot", "after 64 MiB")]
        ax.barh(where, [ms[c] for c in fixed], color="tab:orange", label="from its solution (0 iterations)")
        ax.barh([labels.index("hot"), labels.index("after 64 MiB")], [ms["trivial, hot"], ms["trivial, after 64 MiB"]],
                color="tab:gray", height=0.35, label="a trivial program, same inputs and outputs")  # fmt: skip
        ax.set_yticks(range(len(labels)), labels)
        ax.invert_yaxis()
        ax.set_xlabel("ms (median)")
        ax.set_title(f"{row['problem']}, N = {row['steps']}: {row['iterations']} iterations", fontsize=10)
        ax.grid(True, axis="x", alpha=0.3)
    handles, labels = axes[0][0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="outside lower center", ncols=3, fontsize=9)
    fig.suptitle("A warm solve's call: the arithmetic (in kernel) and what the call adds")
    fig.savefig(path, dpi=110)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--steps", type=int, nargs="+", default=[128])
    ap.add_argument("--problems", nargs="+", choices=list(PROBLEMS), default=list(PROBLEMS))
    ap.add_argument("--rounds", type=int, default=30)
    ap.add_argument("--one-core", action="store_true", help="pin the process to one core (set at start)")
    ap.add_argument("--out", default="call_cost")
    ap.add_argument("--replot", action="store_true", help="redraw the PNG from the JSON only")
    args = ap.parse_args()
    out = HERE / "results"
    if args.replot:
        plot(json.loads((out / f"{args.out}.json").read_text())["rows"], out / f"{args.out}.png")
        return
    rows = [measure(name, N, args.rounds) for name in args.problems for N in args.steps]
    meta = dict(
        machine=platform.processor() or platform.machine(),
        cpus=os.cpu_count(),
        cores_used=len(os.sched_getaffinity(0)),
        jax=jax.__version__,
        whole_loops=small_loop_bytes() >= WHOLE_LOOP_BYTES,
        rounds=args.rounds,
    )
    out.mkdir(exist_ok=True)
    (out / f"{args.out}.json").write_text(json.dumps(dict(meta=meta, rows=rows), indent=2))
    plot(rows, out / f"{args.out}.png")
    print(f"wrote {out / args.out}.json and .png")


if __name__ == "__main__":
    main()
