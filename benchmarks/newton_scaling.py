"""Newton on the paper's S² two-agent example: iterations, compile and solve time against N.

Prints a table and writes benchmarks/results/newton_scaling.json. Solve times are medians over
repeats after a warm-up run (the warm-up also pays the compile, reported apart).

    python benchmarks/newton_scaling.py [--steps 32 128 512] [--repeats 5]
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


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--steps", type=int, nargs="+", default=[32, 128, 512])
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    rows = []
    for N in args.steps:
        prob = sphere_example(steps=N)
        t0 = time.perf_counter()
        first = rv.solve(prob)
        first_call = time.perf_counter() - t0
        times = []
        for _ in range(args.repeats):
            sol = rv.solve(prob)
            times.append(sol.solve_time)
        rows.append(
            dict(
                steps=N,
                status=sol.status,
                iterations=sol.iterations,
                energy=float(sol.energy),
                grad_norm=sol.grad_norm,
                compile_s=first.compile_time,
                first_call_s=first_call,
                solve_median_s=float(np.median(times)),
                solve_min_s=float(np.min(times)),
            )
        )
        r = rows[-1]
        print(
            f"N={N:5d}  {r['status']:26s} iters={r['iterations']:3d}  J={r['energy']:.10f}  "
            f"compile={r['compile_s']:.2f}s  solve(median)={r['solve_median_s'] * 1e3:.1f}ms"
        )
    out = pathlib.Path(__file__).parent / "results" / "newton_scaling.json"
    out.parent.mkdir(exist_ok=True)
    meta = dict(machine=platform.processor() or platform.machine(), jax=jax.__version__, backend=jax.default_backend())
    out.write_text(json.dumps(dict(meta=meta, rows=rows), indent=2))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
