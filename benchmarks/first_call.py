"""Time to first solution: fresh processes, rvplan's disk cache cold and warm, against a fresh
CasADi + IPOPT process on the same problem.

Cases, each run in a new Python process (what a user meets in a new notebook kernel or script):

* ``passing``: two agents pass each other beside a polar cap on S² (``examples.passing_example``:
  κ = 0.1, σ = 0.5, τ = 1e-3, N = 128), from their latitude circles (``examples.latitude_start``),
  the same J_h and start for IPOPT (J_h transcribed in CasADi, ‖x‖² = 1 constraints, exact
  Hessian, tol 1e-10);
* ``flights128``: 128 regional flights (``examples.flights_example``, N = 64, Newton–CG);
* ``demo``: ``rvplan demo`` (the paper's sphere example, N = 64, figures written).

"cold" is an empty cache directory, "warm" the same directory again. Per rvplan run: the wall
time of the process, and inside it: import (jax + rvplan), problem (construction and
validation), the solver's program (``sol.compile_time``: trace + lower + compile, or load),
its run (``sol.solve_time``), the rest of ``rv.solve`` (start, init check, certificate), and
every program built (compiled or loaded, seconds). Medians over ``--repeats`` processes.

    python benchmarks/first_call.py [--repeats 3] [--cases passing flights128 demo]   # needs [bench]
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import platform
import subprocess
import sys
import tempfile
import time

HERE = pathlib.Path(__file__).resolve().parent

CHILD_RVPLAN = r"""
import json, sys, time
t0 = time.perf_counter()
import jax
jax.config.update("jax_enable_x64", True)
import rvplan as rv
from rvplan import _diskcache, _programs, examples
t_import = time.perf_counter() - t0
case = sys.argv[1]
t0 = time.perf_counter()
if case == "passing":
    prob = examples.passing_example(steps=128)
    init = examples.latitude_start(prob)
else:
    prob = examples.flights_example(128, steps=64)
    init = None
t_problem = time.perf_counter() - t0
t0 = time.perf_counter()
sol = rv.solve(prob, init=init)
t_solve = time.perf_counter() - t0
print(json.dumps(dict(
    import_s=t_import, problem_s=t_problem, solve_total_s=t_solve, program_s=sol.compile_time,
    run_s=sol.solve_time, rest_s=t_solve - sol.compile_time - sol.solve_time, status=sol.status,
    converged=bool(sol.converged), iterations=sol.iterations, energy=float(sol.energy), cache=_diskcache.stats(),
    programs=[{k: (round(v, 4) if isinstance(v, float) else v) for k, v in e.items()} for e in _programs.build_log()],
)))
"""

CHILD_IPOPT = r"""
import json, sys, time
t0 = time.perf_counter()
import casadi as ca
import numpy as np
t_import = time.perf_counter() - t0
sys.path.insert(0, sys.argv[1])
import jax
jax.config.update("jax_enable_x64", True)
from rvplan import examples
from vs_ipopt import casadi_sphere_problem, one_sided
prob = examples.passing_example(steps=128)
init = examples.latitude_start(prob)
t0 = time.perf_counter()
Z, J, g = casadi_sphere_problem(prob)
g, lbg, ubg = one_sided(prob, Z, g)
solver = ca.nlpsol("ipopt", "ipopt", {"x": Z, "f": J, "g": g},
                   {"ipopt.print_level": 0, "print_time": 0, "ipopt.tol": 1e-10, "ipopt.max_iter": 3000})
t_build = time.perf_counter() - t0
t0 = time.perf_counter()
res = solver(x0=init[:, 1:-1].reshape(-1), lbg=lbg, ubg=ubg)
t_solve = time.perf_counter() - t0
stats = solver.stats()
gaps = np.asarray(res["g"]).ravel()[2 * 127:]
print(json.dumps(dict(import_s=t_import, build_s=t_build, solve_s=t_solve, status=stats["return_status"],
                      iterations=int(stats["iter_count"]), energy=float(res["f"]), min_gap=float(gaps.min()))))
"""


def _run(cmd, env):
    t0 = time.perf_counter()
    out = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=1800)
    wall = time.perf_counter() - t0
    if out.returncode != 0:
        raise RuntimeError(f"{cmd[:3]} failed:\n{out.stderr[-3000:]}")
    return wall, out


def rvplan_run(case, cache):
    env = dict(os.environ, RVPLAN_CACHE_DIR=str(cache), RVPLAN_PROGRAM_LOG="0")
    if case == "demo":
        out_dir = tempfile.mkdtemp(prefix="rvplan-demo-")
        env["RVPLAN_PROGRAM_LOG"] = "1"
        wall, out = _run([sys.executable, "-m", "rvplan.cli", "demo", "--out", out_dir], env)
        programs = [line for line in out.stderr.splitlines() if line.startswith("rvplan program")]
        return dict(wall_s=wall, programs=programs, output=out.stdout.splitlines()[-14:])
    wall, out = _run([sys.executable, "-c", CHILD_RVPLAN, case], env)
    return dict(wall_s=wall, **json.loads(out.stdout.strip().splitlines()[-1]))


def ipopt_run():
    wall, out = _run([sys.executable, "-c", CHILD_IPOPT, str(HERE)], dict(os.environ))
    return dict(wall_s=wall, **json.loads(out.stdout.strip().splitlines()[-1]))


def _median(rows, key):
    values = sorted(r[key] for r in rows if key in r)
    return values[len(values) // 2] if values else None


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--cases", nargs="+", default=["passing", "flights128", "demo"])
    args = parser.parse_args()
    results = {}
    for case in args.cases:
        cold, warm = [], []
        for _ in range(args.repeats):
            cache = pathlib.Path(tempfile.mkdtemp(prefix="rvplan-cache-"))
            cold.append(rvplan_run(case, cache))
            warm.append(rvplan_run(case, cache))
        results[case] = dict(cold=cold, warm=warm)
        line = f"{case:>10}: cold {_median(cold, 'wall_s'):6.2f} s, warm {_median(warm, 'wall_s'):6.2f} s"
        if case != "demo":
            for name, runs in (("cold", cold), ("warm", warm)):
                parts = ", ".join(f"{k[:-2]} {_median(runs, k):.2f}" for k in
                                  ("import_s", "problem_s", "program_s", "run_s", "rest_s"))  # fmt: skip
                line += f"\n{'':>12}{name}: {parts} s"
        print(line, flush=True)
        if case == "passing":
            ipopt = [ipopt_run() for _ in range(args.repeats)]
            results["ipopt_passing"] = ipopt
            print(
                f"{'IPOPT':>10}: fresh process {_median(ipopt, 'wall_s'):6.2f} s "
                f"(import {_median(ipopt, 'import_s'):.2f}, "
                f"build {_median(ipopt, 'build_s'):.2f}, solve {_median(ipopt, 'solve_s'):.2f} s, "
                f"{ipopt[0]['iterations']} it, {ipopt[0]['status']}, J {ipopt[0]['energy']:.10f}; "
                f"rvplan J {warm[0]['energy']:.10f}, {warm[0]['iterations']} it, {warm[0]['status']})",
                flush=True,
            )
    import jax

    meta = dict(machine=platform.processor() or platform.machine(), cpus=os.cpu_count(), jax=jax.__version__,
                python=platform.python_version(), repeats=args.repeats)  # fmt: skip
    out = HERE / "results"
    out.mkdir(exist_ok=True)
    (out / "first_call.json").write_text(json.dumps(dict(meta=meta, results=results), indent=1))
    print(f"wrote {out / 'first_call.json'}")


if __name__ == "__main__":
    main()
