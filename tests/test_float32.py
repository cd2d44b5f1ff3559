"""float32 runs end to end without NaN (in a fresh process: the suite itself is float64)."""

import json
import subprocess
import sys

import jax.numpy as jnp

import rvplan as rv
from rvplan.examples import sphere_example

SCRIPT = r"""
import json
import jax, jax.numpy as jnp
import rvplan as rv
from rvplan.examples import sphere_example
assert not jax.config.jax_enable_x64
prob = sphere_example(steps=16)
assert prob.start.dtype == jnp.float32
sol = rv.solve(prob, tol=1e-3)
print(json.dumps(dict(dtype=str(sol.path.dtype), finite=bool(jnp.all(jnp.isfinite(sol.path))),
                      energy=float(sol.energy), converged=bool(sol.converged), status=sol.status)))
"""


def test_planner_runs_in_float32_without_nan():
    out = subprocess.run([sys.executable, "-c", SCRIPT], capture_output=True, text=True, timeout=600, check=True)
    res = json.loads(out.stdout.strip().splitlines()[-1])
    assert res["dtype"] == "float32"
    assert res["finite"]
    assert res["converged"], res["status"]
    # the same problem solved here in float64 (the suite's precision): float32 agrees to its own
    reference = rv.solve(sphere_example(steps=16))
    assert reference.path.dtype == jnp.float64 and reference.converged
    assert abs(res["energy"] - float(reference.energy)) < 1e-3 * float(reference.energy)
