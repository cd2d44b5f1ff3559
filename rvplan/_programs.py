"""rvplan's compiled programs, kept in one bounded least-recently-used cache.

XLA:CPU maps a few pages of memory per compiled kernel (one Newton solver program holds about
1,500 mappings, a feasible start about 800), and Linux caps a process at ``vm.max_map_count``
mappings (65,530 by default); past it mmap fails and XLA aborts the process. ``jax.jit`` keeps
every executable it ever compiled, so a session that solved about 25 problem structures (a
sweep over N, say) would die. rvplan therefore compiles its programs ahead of time and keeps
the ``max_programs()`` most recently used ones; an evicted program is compiled again when it is
needed again (from JAX's persistent compilation cache, where one is configured).
"""

from __future__ import annotations

import collections
import functools
import inspect

import jax

_CACHE: collections.OrderedDict = collections.OrderedDict()
_MAX = [24]
_BUILT = [0]


def max_programs() -> int:
    """How many compiled programs rvplan keeps alive at most."""
    return _MAX[0]


def set_max_programs(count: int) -> None:
    """Keep at most ``count`` compiled programs alive (the least recently used go first)."""
    if int(count) != count or count < 1:
        raise ValueError(f"count: must be a positive integer, got {count!r}")
    _MAX[0] = int(count)
    _trim()


def cached_programs() -> int:
    """How many compiled programs are alive now."""
    return len(_CACHE)


def compiles() -> int:
    """How many programs rvplan has compiled in this process (a retrace counter)."""
    return _BUILT[0]


def clear() -> None:
    """Drop every compiled program (their memory and mappings are released)."""
    _CACHE.clear()


def memory_mappings() -> int:
    """This process's memory mappings (Linux ``/proc/self/maps``; 0 where unavailable): what
    XLA:CPU's compiled kernels use up and ``vm.max_map_count`` caps."""
    try:
        with open("/proc/self/maps") as f:
            return sum(1 for _ in f)
    except OSError:
        return 0


def _trim():
    while len(_CACHE) > _MAX[0]:
        _CACHE.popitem(last=False)


def lookup(key, build):
    """The program cached under ``key``, built by ``build()`` (and cached) where missing.

    Returns ``(program, built)``.
    """
    exe = _CACHE.pop(key, None)
    built = exe is None
    if built:
        exe = build()
        _BUILT[0] += 1
    _CACHE[key] = exe
    _trim()
    return exe, built


#: XLA:CPU options for rvplan's programs: the legacy (non-"fusion emitter") kernel emitters
#: compile these programs about 20-35 % faster at the same run time (the README's numbers:
#: one rv.solve of the sphere example at N = 64 8.8 -> 6.7 s, Newton–CG for 128 flights
#: 19.3 -> 14.8 s)
CPU_OPTIONS = {"xla_cpu_use_fusion_emitters": False}


def compile_lowered(lowered):
    """``lowered.compile()``, with ``CPU_OPTIONS`` on the CPU backend where XLA accepts them."""
    if jax.default_backend() == "cpu":
        try:
            return lowered.compile(compiler_options=CPU_OPTIONS)
        except Exception:  # an XLA that no longer knows an option: compile with its defaults
            pass
    return lowered.compile()


def leaf_key(x):
    """What of a leaf makes a program's structure: its abstract value (shape, dtype, weak type)
    and its sharding."""
    return jax.typeof(x), getattr(x, "sharding", None)


def program(fun=None, *, static_argnames=()):
    """``jax.jit`` whose executables live in the bounded cache.

    Called on concrete values, the program for their structure (pytree structure, shapes,
    dtypes, shardings and the static arguments' values) is looked up or compiled ahead of
    time and run. Called on tracers (inside ``jit``, ``grad``, ``vmap``), it behaves as
    ``jax.jit``: the enclosing program owns the compiled code.
    """
    if fun is None:
        return functools.partial(program, static_argnames=static_argnames)
    static_argnames = tuple(static_argnames)
    jitted = jax.jit(fun, static_argnames=static_argnames)
    signature = inspect.signature(fun)

    @functools.wraps(fun)
    def call(*args, **kwargs):
        bound = signature.bind(*args, **kwargs)
        bound.apply_defaults()
        statics = tuple((k, v) for k, v in bound.arguments.items() if k in static_argnames)
        names = tuple(k for k in bound.arguments if k not in static_argnames)
        dynamic = tuple(bound.arguments[k] for k in names)
        leaves, treedef = jax.tree.flatten(dynamic)
        if any(isinstance(x, jax.core.Tracer) for x in leaves):
            return jitted(*args, **kwargs)
        key = (fun, names, treedef, tuple(leaf_key(x) for x in leaves), statics)

        def build():
            # a fresh function per build: JAX's caches hold compiled code per traced function
            # (weakly), so the code is released once this cache drops the program
            def fresh(*values):
                return fun(**dict(zip(names, values)), **dict(statics))

            fresh.__name__, fresh.__qualname__ = fun.__name__, fun.__qualname__
            return compile_lowered(jax.jit(fresh).lower(*dynamic))

        exe, _ = lookup(key, build)
        return exe(*dynamic)

    return call
