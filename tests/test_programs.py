"""The bounded cache of compiled programs (XLA:CPU maps memory per kernel; Linux caps mappings)."""

import json
import os
import pathlib
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import rvplan as rv
from rvplan import _programs


def many_kernels(x):
    # a chain of distinct operations, so the program has many kernels (and mappings)
    for k in range(12):
        x = jnp.sin(x * (k + 1.0)) + jnp.cumsum(x)[::-1] * 1e-3
    return jnp.sum(x)


@pytest.fixture
def small_cache():
    size = _programs.max_programs()
    rv.set_max_programs(2)
    yield
    rv.set_max_programs(size)


def test_programs_beyond_the_bound_are_dropped_and_rebuilt_on_demand(small_cache):
    f = _programs.program(many_kernels)
    expected = {n: float(jax.jit(many_kernels)(jnp.linspace(0.0, 1.0, n))) for n in range(3, 9)}
    built = _programs.compiles()
    for n in range(3, 9):
        assert float(f(jnp.linspace(0.0, 1.0, n))) == expected[n]
        assert _programs.cached_programs() <= 2
    assert _programs.compiles() == built + 6
    assert float(f(jnp.linspace(0.0, 1.0, 8))) == expected[8]  # still cached: not rebuilt
    assert _programs.compiles() == built + 6
    assert float(f(jnp.linspace(0.0, 1.0, 3))) == expected[3]  # evicted: rebuilt, same value
    assert _programs.compiles() == built + 7
    # under a transformation the enclosing program owns the code: same values, nothing cached
    g = jax.jit(jax.grad(f))(jnp.linspace(0.0, 1.0, 5))
    np.testing.assert_allclose(g, jax.grad(many_kernels)(jnp.linspace(0.0, 1.0, 5)), rtol=1e-12)
    assert _programs.compiles() == built + 7
    with pytest.raises(ValueError, match="count"):
        rv.set_max_programs(0)


def test_python_numbers_and_jnp_values_of_a_problem_share_one_program():
    # A weak type (a Python number, or jnp of one) is part of a program's key: the problem
    # holds every obstacle and collision leaf strongly typed, from the constructor and from
    # replace, so a cap written with floats and one computed by jnp (as under jax.grad) run
    # the same programs.
    from rvplan.examples import sphere_example

    base = sphere_example(steps=8, tau=0.9, sigma=0.75)
    first = rv.solve(base)
    built = _programs.compiles()
    computed = sphere_example(steps=8, tau=jnp.exp(jnp.log(0.9)), sigma=jnp.asarray(0.75))
    tilted = base.replace(obstacles=(rv.Cap(jnp.stack([jnp.sin(0.0), 0.0, jnp.cos(0.0)]), jnp.pi / 4, 1.0),))
    for prob in (computed, tilted):
        sol = rv.solve(prob)
        assert sol.converged
    assert _programs.compiles() == built
    np.testing.assert_allclose(rv.solve(computed).path, first.path, atol=1e-12)
    leaves = jax.tree.leaves((computed.obstacles, computed.collision, tilted.obstacles))
    assert not any(getattr(x, "weak_type", True) for x in leaves)


def test_programs_compiled_side_by_side_in_the_background_are_the_ones_asked_for():
    # the worker threads compile two programs at once (a solver beside its certificate): each
    # Pending program is its own, equal to jax.jit's, and waiting twice returns the same one
    assert _programs.WORKERS >= 2
    n = 37  # a structure no other test builds
    xs = [jnp.linspace(0.0, 1.0, n), jnp.linspace(0.0, 2.0, n + 1)]
    funs = [many_kernels, lambda x: jnp.sum(jnp.cos(many_kernels(x) * x))]
    pending = [
        _programs.build(f, (x,), name=f"side-by-side-{k}", disk=False, background=True)
        for k, (f, x) in enumerate(zip(funs, xs))
    ]
    assert all(isinstance(p, _programs.Pending) for p in pending)
    for p, f, x in zip(pending, funs, xs):
        assert float(p(x)) == float(jax.jit(f)(x))
        assert _programs.wait(p) is _programs.wait(p)


def test_the_collector_is_paused_for_a_trace_only_and_left_as_the_caller_had_it(monkeypatch):
    import gc

    seen = []

    def traced(x):
        seen.append(gc.isenabled())
        return jnp.sin(x) * 2.0

    assert gc.isenabled()
    exe = _programs.build(traced, (jnp.arange(5.0),), name="gc-paused", disk=False)
    assert seen == [False] and gc.isenabled()  # paused while traced, on again after
    with _programs.tracing():  # nested: the outermost resumes it
        with _programs.tracing():
            assert not gc.isenabled()
        assert not gc.isenabled()
    assert gc.isenabled()
    gc.disable()  # a caller that turned it off keeps it off
    try:
        with _programs.tracing():
            pass
        assert not gc.isenabled()
    finally:
        gc.enable()
    monkeypatch.setenv("RVPLAN_TRACE_GC", "1")  # the switch: left on
    seen.clear()
    _programs.build(traced, (jnp.arange(6.0),), name="gc-on", disk=False)
    assert seen == [True]
    np.testing.assert_allclose(exe(jnp.arange(5.0)), np.sin(np.arange(5.0)) * 2.0)


@pytest.mark.skipif(not os.path.exists("/proc/self/maps"), reason="needs Linux /proc")
def test_memory_mappings_stay_bounded_over_many_program_structures(small_cache):
    f = _programs.program(many_kernels)
    _programs.clear()
    base = _programs.memory_mappings()
    f(np.linspace(0.0, 1.0, 20))
    per_program = _programs.memory_mappings() - base
    assert per_program > 10  # the measurement can see a program
    for n in range(21, 41):
        f(np.linspace(0.0, 1.0, n))  # numpy inputs: no eager jax programs per shape
    # 21 structures compiled, 2 alive (measured: +177 mappings; with plain jax.jit +1,131)
    assert _programs.memory_mappings() - base < 3 * per_program


# -- the disk cache ------------------------------------------------------------------------

SCRIPT = r"""
import json, sys
import jax
jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp
import rvplan as rv
from rvplan import _diskcache, _programs

potential = (lambda X: 0.1 * jnp.sum(X[:, 0])) if "potential" in sys.argv else None
agent = rv.Agent(jnp.array([0.0, 0.0]), jnp.array([1.0, 0.0]), end=jnp.array([1.0, 1.0]), end_velocity=jnp.zeros(2))
prob = rv.Problem(rv.Euclidean(2), [agent], horizon=1.0, steps=8, obstacles=[rv.Disk(jnp.array([0.8, 0.2]), 0.1, 1e-3)],
                  potential=potential)
sol = rv.solve(prob)
print(json.dumps({"energy": float(sol.energy), "converged": sol.converged, "stats": _diskcache.stats(),
                  "sources": [e["source"] for e in _programs.build_log()]}))
"""


def run_cached(directory, *flags, env=None, background=False):
    environ = dict(os.environ, RVPLAN_CACHE_DIR=str(directory), **(env or {}))
    cmd = [sys.executable, "-c", SCRIPT, *flags]
    if background:
        return subprocess.Popen(cmd, env=environ, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    out = subprocess.run(cmd, env=environ, capture_output=True, text=True, timeout=600, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1]), out.stderr


def entries(directory):
    return sorted(pathlib.Path(directory).glob("*/*.xla"))


def test_a_fresh_process_loads_what_an_earlier_one_compiled(tmp_path):
    cold, _ = run_cached(tmp_path)
    assert cold["converged"] and cold["stats"]["stores"] >= 3 and cold["stats"]["loads"] == 0
    assert len(entries(tmp_path)) == cold["stats"]["stores"]
    warm, _ = run_cached(tmp_path)
    assert set(warm["sources"]) == {"disk"} and warm["stats"]["failures"] == 0  # nothing traced or compiled
    assert warm["energy"] == cold["energy"]
    # corrupt one entry, truncate another, swap two more (foreign keys): each is ignored and rebuilt
    files = entries(tmp_path)
    assert len(files) >= 4
    blob = bytearray(files[0].read_bytes())
    blob[len(blob) // 2] ^= 0xFF
    files[0].write_bytes(bytes(blob))
    files[1].write_bytes(files[1].read_bytes()[:-100])
    a, b = files[2].read_bytes(), files[3].read_bytes()
    files[2].write_bytes(b)
    files[3].write_bytes(a)
    mended, _ = run_cached(tmp_path)
    assert mended["stats"]["failures"] == 4 and mended["sources"].count("compiled") == 4
    assert mended["energy"] == cold["energy"]
    again, _ = run_cached(tmp_path)
    assert set(again["sources"]) == {"disk"} and again["energy"] == cold["energy"]


@pytest.mark.study  # moved out of the quick tier (its 8-minute aim)
def test_two_processes_writing_at_once_leave_whole_entries(tmp_path):
    procs = [run_cached(tmp_path, background=True) for _ in range(2)]
    results = [json.loads(p.communicate(timeout=600)[0].strip().splitlines()[-1]) for p in procs]
    assert all(r["converged"] for r in results) and results[0]["energy"] == results[1]["energy"]
    assert not list(pathlib.Path(tmp_path).glob("*/*.tmp"))
    after, _ = run_cached(tmp_path)
    assert set(after["sources"]) == {"disk"} and after["stats"]["failures"] == 0
    assert after["energy"] == results[0]["energy"]


def test_user_callables_are_never_stored_and_the_switch_turns_it_off(tmp_path):
    with_potential, _ = run_cached(tmp_path / "a", "potential")
    without, _ = run_cached(tmp_path / "b")
    # the user's V sits in the problem's static data: no program that holds it is stored (the
    # ones that do not take the problem, none here, would be)
    assert with_potential["converged"] and with_potential["stats"]["stores"] == 0 < without["stats"]["stores"]
    assert entries(tmp_path / "a") == []
    off, _ = run_cached(tmp_path / "c", env={"RVPLAN_CACHE": "0"})
    assert off["stats"]["stores"] == 0 and not (tmp_path / "c").exists()


def test_a_directory_others_can_write_or_own_is_refused(tmp_path, monkeypatch):
    from rvplan import _diskcache

    shared = tmp_path / "shared"
    shared.mkdir()
    shared.chmod(0o777)
    monkeypatch.setenv("RVPLAN_CACHE_DIR", str(shared))
    with pytest.warns(RuntimeWarning, match="world-writable"):
        assert _diskcache.directory() is None
    mine = tmp_path / "mine"
    monkeypatch.setenv("RVPLAN_CACHE_DIR", str(mine))
    assert _diskcache.directory() == mine and (mine.stat().st_mode & 0o777) == 0o700
    monkeypatch.setattr(os, "getuid", lambda: mine.stat().st_uid + 1)
    with pytest.warns(RuntimeWarning, match="another user"):
        assert _diskcache.directory() is None


def test_output_structures_are_encoded_without_pickle():
    from rvplan import _diskcache
    from rvplan.solvers.driver import Result
    from rvplan.solvers.tangent import Iterate

    for tree in (Result(Iterate(1, 2), 3, 4, 5, 6, 7, {"a": 1, "b": None}), (1, None, [2, {"x": 3}]), 1.0):
        treedef = jax.tree.structure(tree)
        code = _diskcache.encode_tree(treedef)
        assert json.loads(json.dumps(code)) == code and _diskcache.decode_tree(code) == treedef
    assert _diskcache.encode_tree(jax.tree.structure(rv.Cap(jnp.zeros(3), 0.1, 1.0))) is None  # not a NamedTuple
    with pytest.raises(ValueError, match="rvplan"):
        _diskcache.decode_tree({"namedtuple": ["os", "stat_result"], "children": []})


def test_tree_reductions_can_be_switched_off_per_program_keeping_the_flags_passes(monkeypatch):
    # reductions=False: XLA's tree reduction rewriter (a reduce-window kernel per reduction of
    # more than 32 elements) is off for that program, the passes XLA_FLAGS disables stay off
    # (a program's own list replaces the flag's), and the sum is the same to rounding
    x = jnp.linspace(0.0, 1.0, 4096) ** 2
    lowered = jax.jit(lambda v: jnp.sum(jnp.sin(v))).trace(x).lower()
    tree = _programs.compile_lowered(lowered)
    flat = _programs.compile_lowered(lowered, reductions=False)
    assert "reduce-window" in tree.as_text() and "reduce-window" not in flat.as_text()
    np.testing.assert_allclose(float(flat(x)), float(tree(x)), rtol=1e-13)
    monkeypatch.setenv("XLA_FLAGS", "--xla_disable_hlo_passes=a-pass,b-pass --xla_cpu_use_fusion_emitters=false")
    options = _programs.cpu_options(False, loops=False, reductions=False)
    off = options["xla_disable_hlo_passes"].split(",")
    assert off[:2] == ["a-pass", "b-pass"] and set(_programs.LOOP_PASSES) < set(off)
    assert _programs.TREE_REDUCTION_PASS in off
    assert _programs.cpu_options(False) == _programs.CPU_OPTIONS  # nothing of its own: the flag's apply
    # which solvers: the unbatched banded Newton only (measured: README, Performance)
    from rvplan.solve import _tree_reductions

    assert not _tree_reductions("newton", batched=False)
    assert _tree_reductions("newton", batched=True) and _tree_reductions("newton-cg", batched=False)
