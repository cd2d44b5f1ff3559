"""Where a Newton iteration's time goes (issue 19): each part of the iteration compiled alone
and timed at a converged solution, beside the whole iteration.

Parts, as the Newton program runs them once per iteration (``rvplan/solvers/newton.py``):
frame (tangent bases), gradient and banded Hessian (the windows, node potentials, a_0 and the
end window, ``tangent.gradient_and_hessian``, given the scalars of the trial's J_h: ``tangent.Scalars``),
banded Cholesky factorisation and solve, retraction of the step, J_h at the trial's nodes with
the windows' scalars (``tangent.window_values``), the segment test of the trial
(``clearance.segments_clear``). Each is its own jitted program here, so the sum of the parts
carries one dispatch per part that the fused iteration does not; "iteration" is the solver's own
``solve_time / iterations`` (median over repeats, after a warm-up). Per part: median time, the
StableHLO ops of its lowered program and its XLA:CPU kernels (fusions and library calls).

"in kernel": the same part run ``IN_KERNEL`` times inside one ``lax.while_loop`` (one kernel with
the whole setting, ``RVPLAN_SMALL_LOOPS=whole``), every floating input shifted by a zero the loop
carries so that nothing is hoisted out of it: its cost inside a fused iteration, without the
dispatch of a separate program; and the whole Newton solve likewise (its iterations from the
start, ``IN_KERNEL_SOLVES`` solves in one kernel), per iteration. Times the parts' counts in a
solve (the paper's example at N = 128: 10 Hessians, 13 factorisations, 10 trials for 9
iterations; 14 and 11 before issue 19's stop 44, whose stopping turn solves and tries nothing) and
they account for the whole. (Since stop 45 a trial's J_h is ``window_values``, whose ratios the
Hessian of a taken trial reuses: J_h by ``log`` and the Hessian's own ratios are no longer run;
since stop 47 its nodes' clearances and pair distances too, ``energy.node_gaps``.)

Problems (N = 128 unless ``--steps``): the paper's S² example (``sphere_example``) and two agents
passing beside a polar cap (``passing_example``: κ = 0.1, σ = 0.5, τ = 1e-3), the issue's two.

    python benchmarks/newton_profile.py [--steps 128] [--repeats 50]
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import platform
import sys
import time

from rvplan._programs import request_small_loops

request_small_loops()  # XLA:CPU's small loops as kernels (rvplan._programs; RVPLAN_SMALL_LOOPS=0: not)
import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import rvplan as rv  # noqa: E402
from rvplan._programs import compile_lowered, sizes  # noqa: E402
from rvplan.clearance import segments_clear  # noqa: E402
from rvplan.examples import latitude_start, passing_example, sphere_example  # noqa: E402
from rvplan.solvers import minimise  # noqa: E402
from rvplan.solvers import tangent as tg  # noqa: E402
from rvplan.solvers.linalg import banded_solve  # noqa: E402
from rvplan.starts import initial  # noqa: E402

solve_module = sys.modules["rvplan.solve"]  # the module (``rv.solve`` is the function)

HERE = pathlib.Path(__file__).resolve().parent


def _compiled(f, *args):
    """f compiled as rvplan compiles its programs, with its StableHLO ops and XLA:CPU kernels."""
    lowered = jax.jit(f).trace(*args).lower()
    compiled = compile_lowered(lowered)
    size = sizes(lowered, compiled)
    return compiled, size["stablehlo_ops"], size["kernels"]


def _median_ms(f, args, repeats):
    jax.block_until_ready(f(*args))
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(f(*args))
        times.append(time.perf_counter() - t0)
    return 1e3 * float(np.median(times))


#: repetitions of a part inside one kernel ("in kernel"), and of the whole solve
IN_KERNEL = 300
IN_KERNEL_SOLVES = 20


def _shifted(tree, eps):
    return jax.tree.map(lambda a: a + eps.astype(a.dtype) if jnp.issubdtype(a.dtype, jnp.floating) else a, tree)


def _in_kernel_ms(f, args, count, repeats, loops=True, reductions=True):
    """f(*args) run ``count`` times in one while loop: median ms per run (``f``'s floating
    inputs shifted by a carried zero, its outputs summed into the carry, so that none is dead;
    ``loops``, ``reductions``: XLA's optional loop passes and tree reductions, as
    ``compile_lowered``'s)."""

    def body(c):
        i, eps, acc = c
        out = f(*_shifted(args, eps))
        total = sum(jnp.sum(o.astype(eps.dtype)) for o in jax.tree.leaves(out))  # a verdict too
        return i + 1, 0.0 * total * eps, acc + total

    def run(eps):
        return jax.lax.while_loop(lambda c: c[0] < count, body, (0, eps, jnp.zeros_like(eps)))[2]

    zero = jnp.zeros((), jnp.float64)
    exe = compile_lowered(jax.jit(run).trace(zero).lower(), loops=loops, reductions=reductions)
    return _median_ms(exe, (zero,), max(5, repeats // 5)) / count


def profile(name, prob, init, repeats):
    sol = rv.solve(prob, init=init)
    sols = [rv.solve(prob, init=init) for _ in range(5)]
    per_iteration = 1e3 * float(np.median([s.solve_time for s in sols])) / max(sol.iterations, 1)
    it = tg.Iterate(sol.path, sol.end_velocity if sol.end_velocity is not None else jnp.zeros_like(sol.path[:, -1]))
    fr = tg.frame(prob, it)
    _, H, _ = tg.gradient_and_hessian(prob, it, fr)
    g = tg.gradient(prob, it, fr)
    scalars = tg.window_values(prob, it)[1]
    n, N, m = prob.n_agents, prob.steps, prob.manifold.dim
    Z = 1e-3 * jnp.ones((N + 1, n, m), sol.path.dtype)
    trial = tg.retract(prob, it, fr, Z)
    parts = {
        "frame": (lambda p, i: tg.frame(p, i), (prob, it)),
        "gradient + Hessian": (lambda p, i, f, s: tg.gradient_and_hessian(p, i, f, scalars=s), (prob, it, fr, scalars)),
        "factorise + solve": (lambda h, r: banded_solve(*h, r, early=True), (H, g)),
        "retract": (lambda p, i, f, z: tg.retract(p, i, f, z), (prob, it, fr, Z)),
        "J_h at the trial's nodes": (lambda p, i: tg.window_values(p, i), (prob, trial)),
        "segment test": (lambda p, x: segments_clear(p, x), (prob, trial.path)),
    }
    rows = {}
    for part, (f, args) in parts.items():
        exe, ops, kernels = _compiled(f, *args)
        in_kernel = _in_kernel_ms(f, args, IN_KERNEL, repeats)
        rows[part] = dict(ms=_median_ms(exe, args, repeats), in_kernel_ms=in_kernel, stablehlo_ops=ops, kernels=kernels)
    it0 = initial(prob, init)
    max_step = solve_module._max_step(prob, "auto")
    solve = lambda p, i: minimise("newton", p, i, jnp.asarray(1e-9, i.path.dtype), 200, max_step).energy  # noqa: E731
    loops = solve_module._loop_passes("newton", prob)  # as rv.solve compiles the solver
    reductions = solve_module._tree_reductions("newton", batched=False)
    solve_in_kernel = _in_kernel_ms(solve, (prob, it0), IN_KERNEL_SOLVES, repeats, loops, reductions)
    total = sum(r["ms"] for r in rows.values())
    print(f"\n{name}: {sol.status}, {sol.iterations} iterations, {per_iteration:.3f} ms per iteration (the solver's)")
    per_it = solve_in_kernel / max(sol.iterations, 1)
    print(f"  the whole solve in one kernel: {solve_in_kernel:.3f} ms, {per_it:.3f} ms per iteration")
    print(f"  {'part':<26} {'ms':>8} {'share':>7} {'in kernel':>10} {'ops':>7} {'kernels':>8}")
    for part, r in rows.items():
        ms, ik = r["ms"], r["in_kernel_ms"]
        print(f"  {part:<26} {ms:8.3f} {ms / total:7.0%} {ik:10.4f} {r['stablehlo_ops']:7d} {r['kernels']:8d}")
    print(f"  {'sum of the parts':<26} {total:8.3f} {'':>7} {sum(r['in_kernel_ms'] for r in rows.values()):10.4f}")
    return dict(
        iterations=sol.iterations,
        status=sol.status,
        ms_per_iteration=per_iteration,
        solve_in_kernel_ms=solve_in_kernel,
        parts=rows,
    )


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--steps", type=int, default=128)
    ap.add_argument("--repeats", type=int, default=50)
    args = ap.parse_args()
    sphere = sphere_example(steps=args.steps)
    passing = passing_example(steps=args.steps)
    out = dict(
        meta=dict(
            machine=platform.machine(),
            jax=jax.__version__,
            steps=args.steps,
            repeats=args.repeats,
            small_loops=os.environ.get("RVPLAN_SMALL_LOOPS", "1"),
        ),
        sphere_example=profile("sphere example (feasible detour start)", sphere, None, args.repeats),
        passing_example=profile("passing a cap (latitude start)", passing, latitude_start(passing), args.repeats),
    )
    path = HERE / "results" / "newton_profile.json"
    path.write_text(json.dumps(out, indent=1))
    print(f"\nwrote {path}")


if __name__ == "__main__":
    main()
