"""The bounded cache of compiled programs (XLA:CPU maps memory per kernel; Linux caps mappings)."""

import os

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
