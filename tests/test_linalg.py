"""The block-banded Cholesky solves against numpy's dense solve: blocks whose super-blocks (2b
rows) are at most ``WRITTEN_OUT`` are factorised by written-out arithmetic (a single solve in
its pentadiagonal b × b blocks, ``banded_factor`` in super-blocks), larger ones by LAPACK; both
paths, stopping at a failure or not, vmapped or not."""

import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from rvplan.solvers.linalg import (
    WRITTEN_OUT,
    banded_factor,
    banded_factor_solve,
    banded_matvec,
    banded_solve,
    banded_to_dense,
    solve_written_out,
)


def random_banded(K, b, seed):
    """A random symmetric positive-definite block-pentadiagonal matrix (diag, sub1, sub2)."""
    rng = np.random.default_rng(seed)
    sub1, sub2 = rng.normal(size=(K, b, b)), rng.normal(size=(K, b, b))
    sub1[0], sub2[:2] = 0.0, 0.0
    diag = rng.normal(size=(K, b, b))
    diag = diag + np.swapaxes(diag, 1, 2) + 12.0 * b * np.eye(b)  # diagonally dominant
    return jnp.asarray(diag), jnp.asarray(sub1), jnp.asarray(sub2)


@pytest.mark.parametrize("early", [False, True])
@pytest.mark.parametrize("written_out", [True, False, None])
@pytest.mark.parametrize("K, b", [(7, 2), (8, 3), (2, 4), (1, 2), (6, 5)])
def test_banded_solves_match_the_dense_solve(K, b, written_out, early):
    H = random_banded(K, b, seed=K * 10 + b)
    dense = np.asarray(banded_to_dense(*H))
    assert np.allclose(dense, dense.T)
    rhs = np.random.default_rng(0).normal(size=(K, b))
    exact = np.linalg.solve(dense, rhs.ravel()).reshape(K, b)
    x, ok = banded_solve(*H, jnp.asarray(rhs), written_out=written_out, early=early)
    assert bool(ok)
    np.testing.assert_allclose(np.asarray(x), exact, rtol=1e-12, atol=1e-12)
    F, C, ok_f = banded_factor(*H, written_out=written_out)
    assert bool(ok_f)
    np.testing.assert_allclose(
        np.asarray(banded_factor_solve(F, C, jnp.asarray(rhs), written_out=written_out)), exact, rtol=1e-12, atol=1e-12
    )
    np.testing.assert_allclose(np.asarray(banded_matvec(*H, x)), rhs, rtol=1e-11, atol=1e-11)


@pytest.mark.parametrize("early", [False, True])
@pytest.mark.parametrize("written_out", [True, False])
@pytest.mark.parametrize("b", [2, 5])
def test_an_indefinite_matrix_is_reported_not_solved(b, written_out, early):
    diag, sub1, sub2 = random_banded(6, b, seed=3)
    diag = diag.at[4].set(-diag[4])  # a negative diagonal block: not positive definite
    _, ok = banded_solve(diag, sub1, sub2, jnp.ones((6, b)), written_out=written_out, early=early)
    assert not bool(ok)
    assert not bool(banded_factor(diag, sub1, sub2, written_out=written_out)[2])


@pytest.mark.parametrize("written_out", [True, False])
def test_vmapped_solves_stopping_early_or_not_are_each_systems_own(written_out):
    # a batch with an indefinite member (failing at block 3 of 9) and two definite ones: each
    # member's verdict and solution as solved alone, whether its loop may stop early or not
    K, b = 9, 2
    mats = [random_banded(K, b, seed=s) for s in (4, 5, 6)]
    mats[1] = (mats[1][0].at[3].set(-mats[1][0][3]),) + mats[1][1:]
    H = tuple(jnp.stack(parts) for parts in zip(*mats))
    rhs = jnp.asarray(np.random.default_rng(2).normal(size=(3, K, b)))
    for early in (False, True):
        solve = jax.vmap(lambda d, s1, s2, r: banded_solve(d, s1, s2, r, written_out=written_out, early=early))
        x, ok = solve(*H, rhs)
        assert np.asarray(ok).tolist() == [True, False, True]
        for i in (0, 2):
            dense = np.asarray(banded_to_dense(*mats[i]))
            exact = np.linalg.solve(dense, np.asarray(rhs[i]).ravel()).reshape(K, b)
            np.testing.assert_allclose(np.asarray(x[i]), exact, rtol=1e-12, atol=1e-12)


def biharmonic(K, b, delta):
    """D2ᵀD2 ⊗ S + δ I (D2 the second difference, S SPD b × b): pentadiagonal, with the
    kinetic Hessian's near-null space (linear paths), condition number ~ 1/δ."""
    D = np.zeros((K - 2, K))
    for i in range(K - 2):
        D[i, i : i + 3] = (1.0, -2.0, 1.0)
    Q = np.linalg.qr(np.random.default_rng(b).normal(size=(b, b)))[0]
    M = np.kron(D.T @ D, Q @ np.diag(np.linspace(1.0, 3.0, b)) @ Q.T) + delta * np.eye(K * b)
    blocks, k = M.reshape(K, b, K, b), np.arange(K)
    diag = blocks[k, :, k, :]
    sub1, sub2 = np.zeros_like(diag), np.zeros_like(diag)
    sub1[1:], sub2[2:] = blocks[k[1:], :, k[:-1], :], blocks[k[2:], :, k[:-2], :]
    return M, (jnp.asarray(diag), jnp.asarray(sub1), jnp.asarray(sub2))


@pytest.mark.parametrize("written_out", [True, False])
@pytest.mark.parametrize("b", [2, 4, 5])
@pytest.mark.parametrize("delta", [1e-4, 1e-8])
def test_ill_conditioned_solves_are_backward_stable(b, delta, written_out):
    # The written-out factors (banded_factor's super-blocks: 2b <= WRITTEN_OUT, b = 2, 4;
    # banded_solve's blocks: b <= WRITTEN_OUT, b = 2, 4, 5) multiply by L⁻¹ where LAPACK
    # substitutes; both must be backward stable and within a small multiple of cond·eps of
    # the exact solution (measured: backward 3e-17-6e-17, forward 0.01-0.05 cond·eps, alike).
    assert (2 * 4 <= WRITTEN_OUT) and (2 * 5 > WRITTEN_OUT) and solve_written_out(5, True)
    K = 96
    M, H = biharmonic(K, b, delta)
    rhs = np.random.default_rng(1).normal(size=(K, b))
    exact = np.linalg.solve(M, rhs.ravel())
    cond = np.linalg.cond(M)
    x, ok = banded_solve(*H, jnp.asarray(rhs), written_out=written_out)
    F, C, ok_f = banded_factor(*H, written_out=written_out)
    again = banded_factor_solve(F, C, jnp.asarray(rhs), written_out=written_out)
    for sol in (np.asarray(x).ravel(), np.asarray(again).ravel()):
        backward = np.linalg.norm(M @ sol - rhs.ravel()) / (np.linalg.norm(M, 2) * np.linalg.norm(sol))
        assert backward < 1e-15
        assert np.linalg.norm(sol - exact) / np.linalg.norm(exact) < 0.5 * cond * np.finfo(float).eps
    assert bool(ok) and bool(ok_f)


def test_newton_with_written_out_factors_solves_as_with_lapacks(monkeypatch):
    # Where XLA_FLAGS asks for small loops as kernels (the command line and the benchmarks
    # do), the banded Newton of 2 agents on S² (super-blocks of 8 rows) factorises by written-
    # out arithmetic: the same minimiser, and its own program (cache keys carry the setting).
    import rvplan as rv
    from rvplan._programs import SMALL_LOOP_FLAG
    from rvplan.examples import sphere_example
    from rvplan.solvers.linalg import written_out_default

    prob = sphere_example(steps=16)
    assert not written_out_default()
    lapack = rv.solve(prob)
    monkeypatch.setenv("XLA_FLAGS", f"{os.environ.get('XLA_FLAGS', '')} {SMALL_LOOP_FLAG}")
    assert written_out_default()
    written = rv.solve(prob)
    assert lapack.converged and written.converged
    assert written.compile_time > 0  # not the LAPACK program again
    assert abs(written.iterations - lapack.iterations) <= 1
    np.testing.assert_allclose(float(written.energy), float(lapack.energy), rtol=1e-12)
    np.testing.assert_allclose(np.asarray(written.path), np.asarray(lapack.path), atol=1e-9)


def test_the_small_loop_switch_asks_for_what_it_names_and_refuses_the_rest():
    # RVPLAN_SMALL_LOOPS: unset or "1" the factorisation's loops as kernels, "whole" every loop
    # without a library call (a solve's whole iteration loop), "0" nothing; anything else is refused
    from rvplan._programs import SMALL_LOOP_FLAG, WHOLE_LOOP_BYTES, request_small_loops, small_loop_request

    whole = f"--xla_backend_extra_options=xla_cpu_small_while_loop_byte_threshold={WHOLE_LOOP_BYTES}"
    assert small_loop_request({}) == SMALL_LOOP_FLAG == small_loop_request({"RVPLAN_SMALL_LOOPS": "1"})
    assert small_loop_request({"RVPLAN_SMALL_LOOPS": " Whole "}) == whole
    assert small_loop_request({"RVPLAN_SMALL_LOOPS": "0"}) is None
    for bad in ("fast", "32768", "yes"):
        with pytest.raises(ValueError, match="RVPLAN_SMALL_LOOPS"):
            small_loop_request({"RVPLAN_SMALL_LOOPS": bad})
        with pytest.raises(ValueError, match="RVPLAN_SMALL_LOOPS"):
            request_small_loops({"RVPLAN_SMALL_LOOPS": bad})
    # backend options of the caller's own, or a JAX already started (as here): nothing is changed
    environ = {"RVPLAN_SMALL_LOOPS": "whole", "XLA_FLAGS": "--xla_backend_extra_options=a=1"}
    assert not request_small_loops(environ) and environ["XLA_FLAGS"] == "--xla_backend_extra_options=a=1"
    import jax

    jax.devices()  # the backend started
    environ = {"RVPLAN_SMALL_LOOPS": "whole"}
    assert not request_small_loops(environ) and "XLA_FLAGS" not in environ


SMALL_LOOPS_SCRIPT = """
import json, re
from rvplan import _programs
assert _programs.request_small_loops()  # the default switch, as the command line and benchmarks ask
import jax
import jax.numpy as jnp
jax.config.update("jax_enable_x64", True)
from rvplan.solvers.linalg import banded_solve, uses_written_out
out = {}
for K in (33, 129, 1025):
    z, r = jnp.zeros((K, 4, 4)), jnp.zeros((K, 4))
    text = _programs.compile_lowered(jax.jit(banded_solve).trace(z, z, z, r).lower()).as_text()
    # the factorisation's loop, and the back substitution's in the branch that runs where it succeeded
    loop = re.compile(r'op_name="jit[(]banded_solve[)]/(cond/branch_1_fun/)?while"')
    lines = [l for l in text.splitlines() if loop.search(l)]
    whiles = [l for l in lines if re.search(r" while[(]", l)]
    small = [l for l in lines if re.search(r" call[(]", l) and 'xla_cpu_small_call="true"' in l]
    out[K] = [len(whiles), len(small)]
print(json.dumps({"written_out": uses_written_out(4), "loops": out}))
"""


def test_the_default_small_loop_switch_makes_each_loop_of_the_banded_solve_one_kernel():
    # RVPLAN_SMALL_LOOPS unset: SMALL_LOOP_BYTES must cover the bodies of the written-out
    # factorisation of the largest super-blocks (8 rows, 2 agents on S²), with its forward
    # substitution in the same loop, and of the back substitution, at any length: otherwise
    # XLA:CPU runs each of their ops as its own call (at 32,768 bytes the first loop did)
    import json
    import subprocess
    import sys

    env = dict(os.environ, RVPLAN_CACHE="0")
    env.pop("RVPLAN_SMALL_LOOPS", None)
    env.pop("XLA_FLAGS", None)
    command = [sys.executable, "-c", SMALL_LOOPS_SCRIPT]
    out = subprocess.run(command, env=env, capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr[-2000:]
    result = json.loads(out.stdout.strip().splitlines()[-1])
    assert result["written_out"]
    for K, loops in result["loops"].items():
        assert loops == [2, 2], (K, loops)  # two loops, each a small call (one kernel)


WHOLE_SCRIPT = """
import json, os
from rvplan import _programs
assert _programs.request_small_loops()
import jax
jax.config.update("jax_enable_x64", True)
import numpy as np
import rvplan as rv
from rvplan.examples import sphere_example
sol = rv.solve(sphere_example(steps=16))
(text,) = [_programs.wait(exe).as_text() for key, exe in _programs._CACHE.items() if key[0] == "solver"]
small = [line for line in text.splitlines() if 'xla_cpu_small_call="true"' in line]
print(json.dumps({"energy": float(sol.energy), "iterations": sol.iterations, "converged": bool(sol.converged),
                  "path": np.asarray(sol.path).tolist(), "loop": any('op_name="jit(run)/while"' in l for l in small),
                  "small": len(small)}))
"""


PUBLIC_SCRIPT = """
import json, os, re, warnings
import rvplan as rv
from rvplan import _programs
from rvplan.solvers.linalg import banded_solve, uses_written_out
result = {}
if os.environ["CASE"] == "before":
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no warning where it takes effect, nor when asked again
        result["set"] = rv.use_small_loops() and rv.use_small_loops()
    result["bytes"] = _programs.small_loop_bytes()
    import jax
    import jax.numpy as jnp
    import numpy as np
    from rvplan.examples import sphere_example
    # float32 (x64 left off, as a user may): the written-out factors' loops, and a whole solve
    z, r = jnp.zeros((129, 4, 4)), jnp.zeros((129, 4))
    text = _programs.compile_lowered(jax.jit(banded_solve).trace(z, z, z, r).lower()).as_text()
    loop = re.compile(r'op_name="jit[(]banded_solve[)]/(cond/branch_1_fun/)?while"')
    lines = [l for l in text.splitlines() if loop.search(l)]
    result["small"] = sum(bool(re.search(r" call[(]", l) and 'xla_cpu_small_call="true"' in l) for l in lines)
    sol = rv.solve(sphere_example(steps=16))
    path = np.asarray(sol.path)
    result["float32"] = [str(path.dtype), bool(sol.converged), bool(np.isfinite(path).all()), sol.status]
    with warnings.catch_warnings(record=True) as caught:  # another setting, once XLA_FLAGS has one
        warnings.simplefilter("always")
        result["whole_later"] = rv.use_small_loops(whole=True)
elif os.environ["CASE"] == "whole":
    caught = []
    result["set"] = rv.use_small_loops(whole=True)
    result["bytes"] = _programs.small_loop_bytes()
else:
    import jax
    jax.devices()  # the backend started
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        result["set"] = rv.use_small_loops()
    result["bytes"] = _programs.small_loop_bytes()
result["written_out"] = uses_written_out(4)
result["flags"] = os.environ.get("XLA_FLAGS", "")
result["warnings"] = [str(w.message) for w in caught]
print(json.dumps(result))
"""


def test_use_small_loops_sets_the_threshold_before_jax_starts_and_says_why_not_after():
    # rv.use_small_loops(): the library's way to ask for what ``rvplan demo`` asks for (the
    # banded solve's two loops one kernel each), from a script or a notebook; after JAX's
    # backend started, or over a caller's own backend options, nothing changes and it warns
    import json
    import subprocess
    import sys

    from rvplan._programs import SMALL_LOOP_BYTES, SMALL_LOOP_FLAG, WHOLE_LOOP_BYTES

    def run(case):
        env = dict(os.environ, CASE=case, RVPLAN_CACHE="0")  # the suite's XLA_FLAGS kept (conftest)
        command = [sys.executable, "-c", PUBLIC_SCRIPT]
        out = subprocess.run(command, env=env, capture_output=True, text=True, timeout=600)
        assert out.returncode == 0, out.stderr[-2000:]
        return json.loads(out.stdout.strip().splitlines()[-1])

    before = run("before")
    assert before["set"] and before["bytes"] == SMALL_LOOP_BYTES and before["written_out"]
    assert before["small"] == 2  # both loops of the banded solve one kernel each
    assert before["float32"][:3] == ["float32", True, True], before["float32"]  # no NaN, converged
    inherited = os.environ.get("XLA_FLAGS", "")
    assert "--xla_backend_extra_options" not in inherited
    assert before["flags"] == f"{inherited} {SMALL_LOOP_FLAG}".strip() and before["whole_later"] is False
    assert len(before["warnings"]) == 1 and "already sets" in before["warnings"][0]
    whole = run("whole")
    assert whole["set"] and whole["bytes"] == WHOLE_LOOP_BYTES and whole["written_out"]
    after = run("after")
    assert after["set"] is False and after["flags"] == inherited and after["bytes"] == 1024
    assert not after["written_out"]
    assert len(after["warnings"]) == 1 and "already started" in after["warnings"][0]


@pytest.mark.study
def test_a_whole_solve_as_one_kernel_takes_the_same_steps():
    # RVPLAN_SMALL_LOOPS=whole: the banded Newton's iteration loop is one kernel (a small call
    # in the compiled program; with the default switch only the factorisation's loops are), and
    # it takes the same steps to the same minimiser (fresh processes: the setting is read once)
    import json
    import subprocess
    import sys

    def run(choice):
        env = dict(os.environ, RVPLAN_SMALL_LOOPS=choice, RVPLAN_CACHE="0")
        out = subprocess.run([sys.executable, "-c", WHOLE_SCRIPT], env=env, capture_output=True, text=True, timeout=600)
        assert out.returncode == 0, out.stderr[-2000:]
        return json.loads(out.stdout.strip().splitlines()[-1])

    kernels, whole = run("1"), run("whole")
    assert whole["loop"] and not kernels["loop"]
    assert whole["small"] > kernels["small"] > 0
    assert kernels["converged"] and whole["converged"] and whole["iterations"] == kernels["iterations"]
    np.testing.assert_allclose(whole["energy"], kernels["energy"], rtol=1e-12)
    np.testing.assert_allclose(np.asarray(whole["path"]), np.asarray(kernels["path"]), atol=1e-10)


def test_put_is_at_set_and_add_without_a_scatter_under_vmap():
    # static-index updates written as a pad and a select (manifolds._numerics.put): the same
    # values as .at[].set/.add, one by one and under vmap, where .at[] becomes a scatter
    import jax

    from rvplan.manifolds._numerics import put

    rng = np.random.default_rng(0)
    x = jnp.asarray(rng.normal(size=(5, 4, 3)))
    cases = [
        (0, 1.5),
        (slice(None, 2), 0.0),
        ((slice(None), 0), rng.normal(size=(5, 3))),
        ((0, 1), rng.normal(size=3)),
        (slice(1, None), rng.normal(size=(4, 4, 3))),
        (slice(None, -1), 2.0),
        ((-1, slice(None), 2), rng.normal(size=4)),
        (slice(2, 2), 3.0),  # an empty box
    ]
    xs = jnp.stack([x, 2.0 * x])
    for index, value in cases:
        for add in (False, True):
            want = jax.vmap(lambda a: a.at[index].add(value) if add else a.at[index].set(value))(xs)
            got = jax.vmap(lambda a: put(a, index, value, add))(xs)
            np.testing.assert_array_equal(np.asarray(got), np.asarray(want))
            jaxpr = str(jax.make_jaxpr(jax.vmap(lambda a: put(a, index, value, add)))(xs))
            assert "scatter" not in jaxpr
    with pytest.raises(ValueError, match="step-1"):
        put(x, slice(None, None, 2), 0.0)
    with pytest.raises(ValueError, match="out of range"):
        put(x, 5, 0.0)
