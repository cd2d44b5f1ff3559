"""Cost of an implicit gradient against the solve it differentiates.

On the paper's S² example, for each N: the median time of the traced solve alone (``jax.jit`` of
the loss), of its value and gradient with respect to (τ, σ, T) (``jax.jit(jax.value_and_grad)``),
and of one forward-mode JVP; the gradient's extra cost is reported in Newton iterations of the
same solve (time per iteration = solve time / iterations). Compile times apart.

    python benchmarks/implicit_cost.py [--steps 32 128 512] [--repeats 7]
"""

from __future__ import annotations

import argparse
import json
import pathlib
import platform
import time

import jax

jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import rvplan as rv  # noqa: E402
from rvplan.examples import sphere_example  # noqa: E402


def timed(f, *args, repeats):
    t0 = time.perf_counter()
    jax.block_until_ready(f(*args))
    first = time.perf_counter() - t0
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(f(*args))
        ts.append(time.perf_counter() - t0)
    return float(np.median(ts)), first


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--steps", type=int, nargs="+", default=[32, 128, 512])
    parser.add_argument("--repeats", type=int, default=7)
    args = parser.parse_args()
    rows = []
    for N in args.steps:
        W = jnp.asarray(np.random.default_rng(0).normal(size=(2, N + 1, 3)))

        def loss(theta, N=N, W=W):
            sol = rv.solve(sphere_example(steps=N, tau=theta[0], sigma=theta[1], horizon=theta[2]))
            return jnp.sum(W * sol.path) + sol.energy

        theta = jnp.array([1.0, 0.5, 4.0])
        value, value_first = timed(jax.jit(loss), theta, repeats=args.repeats)
        vg, vg_first = timed(jax.jit(jax.value_and_grad(loss)), theta, repeats=args.repeats)
        jv, jv_first = timed(
            jax.jit(lambda t, u: jax.jvp(loss, (t,), (u,))), theta, jnp.array([1.0, 0.0, 0.0]), repeats=args.repeats
        )
        iters = rv.solve(sphere_example(steps=N)).iterations
        per_it = value / iters
        rows.append(
            dict(
                steps=N,
                iterations=iters,
                solve_s=value,
                value_and_grad_s=vg,
                jvp_s=jv,
                gradient_extra_s=vg - value,
                gradient_extra_iterations=(vg - value) / per_it,
                jvp_extra_iterations=(jv - value) / per_it,
                compile_s=dict(solve=value_first, value_and_grad=vg_first, jvp=jv_first),
            )
        )
        r = rows[-1]
        print(
            f"N={N:4d}: solve {value * 1e3:7.1f} ms ({iters} iterations) | value+grad {vg * 1e3:7.1f} ms | "
            f"JVP {jv * 1e3:7.1f} ms | gradient costs {r['gradient_extra_iterations']:.1f} iterations, "
            f"JVP {r['jvp_extra_iterations']:.1f} | compile (s) {value_first:.0f} / {vg_first:.0f} / {jv_first:.0f}"
        )
    out = pathlib.Path(__file__).parent / "results"
    out.mkdir(exist_ok=True)
    meta = dict(machine=platform.processor() or platform.machine(), jax=jax.__version__, backend=jax.default_backend())
    (out / "implicit_cost.json").write_text(json.dumps(dict(meta=meta, rows=rows), indent=2))
    print(f"wrote {out / 'implicit_cost.json'}")


if __name__ == "__main__":
    main()
