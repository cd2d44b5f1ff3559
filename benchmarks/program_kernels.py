"""Where a solver program's XLA:CPU kernels come from (issues 19 and 20: its compile time grows
with them): the functions a solver's loop turn calls are wrapped in ``jax.named_scope`` for this
run, the solver's program is compiled, and its kernels (fusions and library calls of the
compiled HLO) are counted by the scopes in their op names, outermost first and nested.

The wrapping replaces module attributes of rvplan for this process only (the functions the
solvers look up at trace time); nothing of the library changes, so the program is the one a
user compiles, up to op names. Kernels outside every scope are the loop's own bookkeeping
(conditions, selects of the state, history rows).

    python benchmarks/program_kernels.py --scenario rings --agents 128
    python benchmarks/program_kernels.py --scenario sphere --steps 128
"""

from __future__ import annotations

import argparse
import collections
import functools
import json
import os
import pathlib
import re
import sys

os.environ["RVPLAN_CACHE"] = "0"  # compile here: a program loaded from disk has no text to count
import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)

import rvplan as rv  # noqa: E402
from rvplan import _programs  # noqa: E402

HERE = pathlib.Path(__file__).parent

#: module → functions a solver's turn calls, wrapped in a scope of their name
SCOPED = {
    "rvplan.solvers.newton_cg": [
        "agent_systems",
        "agent_bands",
        "own_blocks",
        "pair_terms",
        "factor_agents",
        "steihaug",
        "precondition",
        "pair_product",
        "neighbour_lists",
        "trial_energy",
        "energy_of_path",
        "listed_segments_clear",
        "obstacles_clear",
    ],
    "rvplan.solvers.newton": ["banded_solve"],
    "rvplan.solvers.tangent": [
        "frame",
        "retract",
        "gradient_and_hessian",
        "node_gradient_norm",
        "energy_at",
        "clear_where_feasible",
        "segments_clear",
    ],
    "rvplan.clearance": ["_sub_arc", "_pair_segment_proven", "segment_motion", "listed_pair_bounds", "segments_clear"],
}


def _wrap(module, name):
    f = getattr(module, name)

    @functools.wraps(f)
    def scoped(*args, **kwargs):
        with jax.named_scope(f"K.{name}"):
            return f(*args, **kwargs)

    setattr(module, name, scoped)


def install_scopes():
    wrapped = []
    for mod_name, names in SCOPED.items():
        module = sys.modules[mod_name]
        for name in names:
            if callable(getattr(module, name, None)):
                _wrap(module, name)
                wrapped.append(f"{mod_name}.{name}")
    return wrapped


def capture():
    """Record the compiled HLO text of every program rvplan compiles from here on."""
    texts = []
    original = _programs.compile_lowered

    def compile_lowered(lowered, once=False, loops=True, reductions=True):
        compiled = original(lowered, once, loops, reductions)
        texts.append(compiled.as_text() or "")
        return compiled

    _programs.compile_lowered = compile_lowered
    return texts


def count(hlo):
    """Kernels of a compiled HLO text by outermost scope and by nested scopes."""
    outer, nested = collections.Counter(), collections.Counter()
    for line in hlo.splitlines():
        if " fusion(" not in line and " custom-call(" not in line:
            continue
        m = re.search(r'op_name="([^"]*)"', line)
        scopes = re.findall(r"K\.(\w+)", m.group(1)) if m else []
        outer[scopes[0] if scopes else "(loop bookkeeping)"] += 1
        nested["/".join(scopes) if scopes else "(loop bookkeeping)"] += 1
    return outer, nested


def problem(scenario, agents, steps):
    from rvplan.examples import dense_rings_example, flights_example, latitude_start, passing_example, sphere_example

    if scenario == "rings":
        prob = dense_rings_example(agents, steps=steps, travel=1.5, cutoff=0.3)
        return prob, latitude_start(prob)
    if scenario == "flights":
        return flights_example(n_agents=agents, steps=steps), None
    if scenario == "passing":
        prob = passing_example(steps=steps)
        return prob, latitude_start(prob)
    return sphere_example(steps=steps), None


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scenario", choices=["rings", "flights", "passing", "sphere"], default="rings")
    parser.add_argument("--agents", type=int, default=128, help="rings and flights")
    parser.add_argument("--steps", type=int, default=64)
    parser.add_argument("--nested", type=int, default=25, help="how many nested rows to print")
    parser.add_argument("--out", default=None, help="results/<out>.json")
    args = parser.parse_args()
    wrapped = install_scopes()
    texts = capture()
    prob, init = problem(args.scenario, args.agents, args.steps)
    first = len(texts)
    sol = rv.solve(prob, init=init)
    solver = [e for e in _programs.build_log() if e["name"].startswith("rvplan.solvers.")]
    hlo = max(texts[first:], key=len)  # the solver's program is the largest rvplan compiles here
    outer, nested = count(hlo)
    total = sum(outer.values())
    print(f"{args.scenario}, {prob.n_agents} agents, N = {prob.steps}: {sol.method}, {sol.status}, {sol.iterations} it")
    print(f"solver program: {total} kernels ({', '.join(e['name'] for e in solver)})")
    for name, k in outer.most_common():
        print(f"  {k:5d}  {name}")
    print("nested:")
    for name, k in nested.most_common(args.nested):
        print(f"  {k:5d}  {name}")
    if args.out:
        out = HERE / "results" / f"{args.out}.json"
        record = dict(
            scenario=args.scenario,
            agents=prob.n_agents,
            steps=prob.steps,
            method=sol.method,
            kernels=total,
            outer=dict(outer),
            nested=dict(nested),
            wrapped=wrapped,
        )
        out.write_text(json.dumps(record, indent=1))
        print(f"wrote {out}")


if __name__ == "__main__":
    main()
