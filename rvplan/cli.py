"""The ``rvplan`` command line: ``rvplan demo [sphere] [--steps N] [--verbose]``."""

from __future__ import annotations

import argparse
import sys


def _demo(args) -> int:
    import jax

    jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp
    import numpy as np

    import rvplan as rv
    from rvplan.examples import sphere_example

    print(f"rvplan {rv.__version__} (jax {jax.__version__}, {jax.default_backend()})")
    prob = sphere_example(steps=args.steps)
    print(
        f"paper's S² example: 2 agents, N = {prob.steps}, T = {float(prob.horizon)}, "
        "polar cap of radius π/4, collision ½/d², κ = 0"
    )
    sol = rv.solve(prob)
    if args.verbose:
        print(f"{'iter':>4} {'energy':>16} {'grad/h':>10} {'step':>10}")
        for k, (J, g, s) in enumerate(sol.history):
            print(f"{k:4d} {J:16.10f} {g:10.3e} {s:10.3e}")
    M = prob.manifold
    cap = prob.obstacles[0]
    clearance = float(jnp.min(jax.vmap(jax.vmap(lambda x: cap.clearance(M, x)))(sol.path)))
    pair = float(jnp.min(jax.vmap(M.dist)(sol.path[0], sol.path[1])))
    rows = [
        ("status", sol.status),
        ("energy J_h", f"{float(sol.energy):.10f}"),
        ("iterations", str(sol.iterations)),
        ("grad norm / h", f"{sol.grad_norm:.3e}"),
        ("compile time", f"{sol.compile_time:.2f} s"),
        ("solve time", f"{sol.solve_time * 1e3:.1f} ms"),
        ("min cap clearance (nodes)", f"{clearance:.4f} rad"),
        ("min agent distance (nodes)", f"{pair:.4f} rad"),
    ]
    width = max(len(k) for k, _ in rows)
    for k, v in rows:
        print(f"  {k:<{width}}  {v}")
    return 0 if sol.converged and np.isfinite(float(sol.energy)) else 1


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="rvplan", description="Variational multi-agent planning on manifolds")
    sub = parser.add_subparsers(dest="command", required=True)
    demo = sub.add_parser("demo", help="solve the paper's example and print a summary")
    demo.add_argument("example", nargs="?", default="sphere", choices=["sphere"])
    demo.add_argument("--steps", type=int, default=64)
    demo.add_argument("--verbose", action="store_true", help="print one line per Newton iteration")
    demo.set_defaults(run=_demo)
    args = parser.parse_args(argv)
    return args.run(args)


if __name__ == "__main__":
    sys.exit(main())
