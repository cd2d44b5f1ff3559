"""The ``rvplan`` command line."""

from __future__ import annotations

import argparse
import sys


def _demo(args) -> int:
    import jax

    jax.config.update("jax_enable_x64", True)
    import rvplan as rv

    print(f"rvplan {rv.__version__} (jax {jax.__version__}, {jax.default_backend()})")
    print("manifolds:")
    for M in (
        rv.Euclidean(2),
        rv.Sphere(2),
        rv.SO3(),
        rv.SE2(),
        rv.Hyperbolic(2),
        rv.Product([rv.Sphere(2), rv.SO3()]),
    ):
        x = M.random_point(jax.random.PRNGKey(0))
        y = M.random_point(jax.random.PRNGKey(1))
        print(f"  {M!r:36s} dim={M.dim}  dist(x, y)={float(M.dist(x, y)):.6f}")
    return 0


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="rvplan", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    demo = sub.add_parser("demo", help="solve the paper's example and show the result")
    demo.set_defaults(run=_demo)
    args = parser.parse_args(argv)
    return args.run(args)


if __name__ == "__main__":
    sys.exit(main())
