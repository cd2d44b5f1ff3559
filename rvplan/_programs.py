"""rvplan's compiled programs: built once per structure, kept in memory, stored on disk.

In memory: one bounded least-recently-used cache. XLA:CPU maps a few pages of memory per
compiled kernel (one Newton solver program holds about 1,500 mappings, a feasible start about
800), and Linux caps a process at ``vm.max_map_count`` mappings (65,530 by default); past it
mmap fails and XLA aborts the process. ``jax.jit`` keeps every executable it ever compiled, so
a session that solved about 25 problem structures (a sweep over N, say) would die. rvplan
therefore compiles its programs ahead of time and keeps the ``max_programs()`` most recently
used ones; an evicted program is built again when it is needed again.

On disk (``_diskcache``): a program built once is stored, and a later process loads it instead
of tracing, lowering and compiling it again.

In the background (``build(..., background=True)``, ``program(...).prefetch``): a program
is traced and lowered in the calling thread (JAX's thread-local settings, x64 among them, are
the caller's) and compiled by one of ``WORKERS`` worker threads, while the caller goes on
(XLA:CPU releases the GIL while it compiles); its first call waits for it. A solve from a
user's path of many agents traces its solver first and compiles it that way, then traces its
certificate's programs while the solver compiles and compiles them on the second worker
beside it: a trace is single-threaded Python, an XLA compile runs its HLO passes on one
thread, so the two compiles share the cores where a compile beside the solver's trace took a
core from it (128 dense rings' first call 0.85-1.55 s shorter, 6 of 6 alternating pairs).

Python's cyclic garbage collector is paused while a program is traced and lowered
(``tracing``): a trace allocates hundreds of thousands of objects that stay alive until it
ends, so the collector's full passes, each over every object of the process, ran several
times per large trace and found nothing to free (128 dense rings' Newton–CG program: 5 full
passes, ~0.3 s of its ~1.8 s trace). It is resumed afterwards (where it was on), and collects
then what the trace left. ``RVPLAN_TRACE_GC=1`` leaves it on.

``RVPLAN_PROGRAM_LOG=1`` prints one line per program built (where from, trace, lower, compile
or load seconds, StableHLO ops and XLA:CPU kernels); ``build_log()`` returns them.

Small loops (``small_loop_bytes``): XLA:CPU runs a while-loop without library calls as one
kernel when its body reads and writes fewer bytes than ``xla_cpu_small_while_loop_byte_threshold``
(1,024 by default, too few for a banded factorisation's body: otherwise every op of the body is a
separate call per turn). That threshold is a backend option XLA reads only from the ``XLA_FLAGS``
environment variable, once, when JAX starts its CPU backend, so rvplan does not set it (it would
change every JAX program of the process, the user's own among them: Newton–CG's expanded
scatter loops become kernels too, which once lengthened 128 dense rings' first call 28 -> 30.5 s;
on issue 19's stop 42 code 13.2, 11.9 s without against 12.7, 13.1 s with, no difference); it
reads it, and where it is at least
``SMALL_LOOP_BYTES`` the banded Newton factorises small super-blocks by written-out arithmetic
(``solvers/linalg.py``). The command line and the benchmarks set it
(``request_small_loops``), a user's script or notebook by ``rv.use_small_loops()`` before JAX
starts: ``XLA_FLAGS=--xla_backend_extra_options=xla_cpu_small_while_loop_byte_threshold=65536``.

A whole solve as one kernel (``RVPLAN_SMALL_LOOPS=whole``, ``WHOLE_LOOP_BYTES``): with a
threshold above any body's bytes, every while loop without a library call is one kernel, the
banded Newton's iteration loop among them, so a warm solve makes no per-op calls at all (the
paper's example and the passing example at N = 128, 6 alternating pairs of fresh processes:
4.25 -> 3.0 and 5.1 -> 3.7 ms, 11 of 12 pairs faster, the same iterates), but that one kernel is a
single LLVM function, compiled on one thread: the banded Newton's compile 2.7 -> 6.3 s. For many
warm re-solves of one structure (the disk cache pays the compile once per machine); not for
batches (64 passing problems at N = 64: 101-104 -> 112 ms, compile 6.5 -> 16.7 s) and no
change for Newton–CG, whose loop calls libraries.
"""

from __future__ import annotations

import collections
import concurrent.futures
import contextlib
import functools
import gc
import inspect
import os
import re
import sys
import threading
import time

import jax
import jax.numpy as jnp

from . import _diskcache

#: the small-loop threshold under which the banded factorisation's loops of super-blocks up to 8
#: rows are one kernel each: the loop of the factors with the forward substitution needs between
#: 32 and 48 KB (any number of blocks, 33 to 1,025 measured), the back substitution less. At
#: 32,768 (its earlier value) the first ran op by op, 1,789 calls per banded solve at
#: K = 129 against 34 (``tests/test_linalg.py`` holds both loops to one kernel each)
SMALL_LOOP_BYTES = 65_536
#: XLA:CPU's backend option of the threshold (read once, from ``XLA_FLAGS``)
SMALL_LOOP_OPTION = "xla_cpu_small_while_loop_byte_threshold"


def _small_loop_flag(size: int) -> str:
    """The ``XLA_FLAGS`` entry that sets the small-loop threshold to ``size`` bytes."""
    return f"--xla_backend_extra_options={SMALL_LOOP_OPTION}={size}"


SMALL_LOOP_FLAG = _small_loop_flag(SMALL_LOOP_BYTES)
#: a threshold above any loop body's bytes: every loop without a library call is one kernel,
#: a solver's whole iteration loop too (``RVPLAN_SMALL_LOOPS=whole``; the module docstring)
WHOLE_LOOP_BYTES = 1 << 40
#: ``RVPLAN_SMALL_LOOPS``' values: the threshold each asks for (None: XLA's default)
SMALL_LOOP_CHOICES = {"0": None, "1": SMALL_LOOP_BYTES, "whole": WHOLE_LOOP_BYTES}


def small_loop_request(environ=os.environ) -> str | None:
    """The ``XLA_FLAGS`` option ``RVPLAN_SMALL_LOOPS`` asks for: ``SMALL_LOOP_FLAG`` where it is
    unset (or "1"), a threshold of ``WHOLE_LOOP_BYTES`` for "whole", None for "0". Raises
    ValueError for any other value."""
    choice = environ.get("RVPLAN_SMALL_LOOPS", "1").strip().lower() or "1"
    if choice not in SMALL_LOOP_CHOICES:
        expected = ", ".join(map(repr, SMALL_LOOP_CHOICES))
        raise ValueError(f"RVPLAN_SMALL_LOOPS: expected one of {expected}, got {choice!r}")
    size = SMALL_LOOP_CHOICES[choice]
    return None if size is None else _small_loop_flag(size)


def _small_loops_refused(environ) -> str | None:
    """Why a small-loop option cannot be added to ``XLA_FLAGS`` now (None: it can)."""
    if "--xla_backend_extra_options" in environ.get("XLA_FLAGS", ""):
        return "XLA_FLAGS already sets --xla_backend_extra_options (yours are kept)"
    try:
        from jax._src.xla_bridge import backends_are_initialized
    except ImportError:  # a JAX without it: leave XLA's defaults
        return "this JAX cannot say whether its backend has started"
    if backends_are_initialized():
        return "JAX's backend has already started (XLA reads XLA_FLAGS once, when it starts)"
    return None


def _add_flag(option: str, environ) -> None:
    flags = environ.get("XLA_FLAGS", "")
    environ["XLA_FLAGS"] = f"{flags} {option}".strip()


def request_small_loops(environ=os.environ) -> bool:
    """Add ``small_loop_request()``'s option (``SMALL_LOOP_FLAG`` by default) to ``XLA_FLAGS``
    for this process, if JAX has not started its backend yet and ``XLA_FLAGS`` sets no backend
    options of its own (the command line and the benchmarks call it first; a library import
    does not; ``RVPLAN_SMALL_LOOPS=0`` declines, ``=whole`` asks for whole loops as kernels).
    Returns whether it did."""
    option = small_loop_request(environ)
    if option is None or _small_loops_refused(environ) is not None:
        return False
    _add_flag(option, environ)
    return True


def use_small_loops(whole: bool = False) -> bool:
    """Ask XLA:CPU for this process to run small while loops as single kernels: the banded
    Newton then factorises by written-out arithmetic, each of its two loops one kernel (warm
    solves of the paper's example at N = 128 1.4-2x faster than with XLA's defaults; batches
    of 16 and 64 at N = 64 no slower), as ``rvplan demo`` and the benchmarks do. ``whole``:
    every loop without a library call, a solver's whole iteration loop among them (warm
    solves faster again, the solver's compile two to three times as long; not for batches).
    Call it right after ``import rvplan``, before any JAX computation: XLA reads the option
    from ``XLA_FLAGS`` once, when JAX starts its CPU backend, and it applies to every JAX
    program of the process, the caller's own too (Newton–CG's first call for 128 dense rings:
    no difference measured). ``RVPLAN_SMALL_LOOPS`` is not consulted here.

    Returns True where the option is set; where it cannot be (JAX's backend has started, or
    ``XLA_FLAGS`` sets backend options of its own) nothing changes and a ``UserWarning`` says
    why. Without it rvplan runs with XLA's defaults (LAPACK's factors), as correct."""
    size = WHOLE_LOOP_BYTES if whole else SMALL_LOOP_BYTES
    if small_loop_bytes() == size:
        return True  # asked for before (by this call, the command line or the environment)
    why = _small_loops_refused(os.environ)
    if why is not None:
        import warnings

        warnings.warn(f"rv.use_small_loops: not set: {why}", UserWarning, stacklevel=2)
        return False
    _add_flag(_small_loop_flag(size), os.environ)
    return True


def small_loop_bytes(environ=os.environ) -> int:
    """XLA:CPU's small-loop threshold as ``XLA_FLAGS`` sets it (1,024, XLA's default, where it
    does not); see the module docstring."""
    match = re.search(rf"{SMALL_LOOP_OPTION}=(\d+)", environ.get("XLA_FLAGS", ""))
    return int(match.group(1)) if match else 1024


_CACHE: collections.OrderedDict = collections.OrderedDict()
_MAX = [24]
_BUILT = [0]
#: guards ``_CACHE`` and ``_BUILT`` (the background compiler thread records and stores only)
_LOCK = threading.RLock()
_WORKER: list = []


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
    """Drop every compiled program held in memory (their memory and mappings are released;
    the disk cache keeps its entries)."""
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
    with _LOCK:
        while len(_CACHE) > _MAX[0]:
            _CACHE.popitem(last=False)


def lookup(key, build):
    """The program cached under ``key``, built by ``build()`` (and cached) where missing.

    Returns ``(program, built)``.
    """
    with _LOCK:
        exe = _CACHE.pop(key, None)
    built = exe is None
    if built:
        exe = build()
        with _LOCK:
            _BUILT[0] += 1
    with _LOCK:
        _CACHE[key] = exe
    _trim()
    if built and isinstance(exe, Pending):  # a compile that fails is not kept (as a build that raises)
        exe.future.add_done_callback(lambda f: f.exception() is not None and _forget(key, exe))
    return exe, built


def _forget(key, exe):
    with _LOCK:
        if _CACHE.get(key) is exe:
            del _CACHE[key]


#: threads that compile programs in the background (two: a solver and its certificate at once)
WORKERS = 2


def _worker():
    """The threads that compile programs in the background (started on first use)."""
    with _LOCK:
        if not _WORKER:
            _WORKER.append(concurrent.futures.ThreadPoolExecutor(WORKERS, thread_name_prefix="rvplan-compile"))
        return _WORKER[0]


class Pending:
    """A program compiling in the background: ``wait()`` returns it once compiled (raising
    what its compile raised); calling it waits, then runs it."""

    def __init__(self, future):
        self.future = future

    def wait(self):
        return self.future.result()

    def __call__(self, *args):
        return self.wait()(*args)


def wait(exe):
    """``exe`` compiled: a ``Pending`` program waited for, any other returned as it is."""
    return exe.wait() if isinstance(exe, Pending) else exe


#: XLA:CPU options for rvplan's programs: the legacy (non-"fusion emitter") kernel emitters
#: compile these programs about 20-35 % faster at the same run time (the README's numbers:
#: one rv.solve of the sphere example at N = 64 8.8 -> 6.7 s, Newton–CG for 128 flights
#: 19.3 -> 14.8 s)
#: and no YNNPACK library fusions (``xla_cpu_experimental_ynn_fusion_type`` set to no type):
#: jaxlib 0.10's XLA:CPU hands reductions of small broadcast products (the windows' Hessian
#: contractions, the segment test's) to YNNPACK, whose per-call cost is large on these shapes:
#: the sphere example's gradient + Hessian at N = 128 0.72 -> 0.41 ms, its segment test
#: 0.32 -> 0.21 ms; Newton–CG for 128 dense rings 0.27 -> 0.10 s per iteration (issue 19).
CPU_OPTIONS = {"xla_cpu_use_fusion_emitters": False, "xla_cpu_experimental_ynn_fusion_type": ""}

#: and for the programs that run once per problem (validation, starts, certificates,
#: residuals, neighbour lists: everything but the solvers' iterations), LLVM's optimisation
#: level 0: the same arithmetic (XLA never enables fast-math), slower kernels, a much shorter
#: compile (the sphere demo's start program 1.42 -> ~0.6 s, its run 2 -> 3 ms). The solvers'
#: programs, which iterate and are re-run warm, keep XLA's default level.
ONCE_OPTIONS = CPU_OPTIONS | {"xla_backend_optimization_level": 0}

#: three optional HLO loop passes, off for programs whose run they do not speed up
#: (``loops=False``; which solvers: ``solve._loop_passes``)
LOOP_PASSES = ("while-loop-invariant-code-motion", "simplify-while-loops", "post_scatter_expansion_simplification")

#: XLA's rewrite of every reduction of more than 32 elements into a reduce-window and a
#: reduce: each of those reduce-windows is a kernel of its own (17 per turn of the banded
#: Newton at N = 128, the segment test's and J_h's sums). Off (``reductions=False``) for the
#: banded Newton's unbatched programs (``solve._tree_reductions``): with the small loops its
#: runtime calls per warm solve of the paper's example 3,500 -> 3,132, its warm solve 6-18 %
#: faster in one process (three processes, alternating; the passing example 1-9 %, the whole
#: setting 2-18 %), XLA's defaults 0.96-1.01, the same iterations and J_h to 2e-16 (the sums'
#: rounding order changes); batches
#: 0.97-1.14 slower or even, Newton–CG even (but another path through rounding from the 128
#: rings' symmetric start): both keep it.
TREE_REDUCTION_PASS = "tree_reduction_rewriter"


def _flag_passes(environ=os.environ) -> list:
    """The HLO passes ``XLA_FLAGS`` disables (a program's own list replaces it: kept in it)."""
    match = re.search(r"--xla_disable_hlo_passes=(\S+)", environ.get("XLA_FLAGS", ""))
    return [p for p in match.group(1).split(",") if p] if match else []


def cpu_options(once: bool, loops: bool = True, reductions: bool = True) -> dict:
    """The XLA:CPU options of a program (``ONCE_OPTIONS`` for one that runs once per problem;
    without ``LOOP_PASSES`` where ``loops`` is False, without ``TREE_REDUCTION_PASS`` where
    ``reductions`` is False; with the passes ``XLA_FLAGS`` disables)."""
    options = ONCE_OPTIONS if once else CPU_OPTIONS
    off = ([] if loops else list(LOOP_PASSES)) + ([] if reductions else [TREE_REDUCTION_PASS])
    if not off:
        return options
    off = list(dict.fromkeys(_flag_passes() + off))
    return options | {"xla_disable_hlo_passes": ",".join(off)}


def compile_lowered(lowered, once=False, loops=True, reductions=True):
    """``lowered.compile()``, with ``cpu_options(once, loops, reductions)`` on the CPU backend
    where XLA accepts them."""
    if jax.default_backend() == "cpu":
        try:
            return lowered.compile(compiler_options=cpu_options(once, loops, reductions))
        except Exception:  # an XLA that no longer knows an option: compile with its defaults
            pass
    return lowered.compile()


def leaf_key(x):
    """What of a leaf makes a program's structure: its abstract value (shape, dtype, weak type)
    and its sharding."""
    return jax.typeof(x), getattr(x, "sharding", None)


def _disk_leaf(x):
    """A leaf's part of a disk key (shape, dtype, weak type), or None where the leaf lives on
    more than one device (such programs are not stored)."""
    sharding = getattr(x, "sharding", None)
    if sharding is not None and len(sharding.device_set) != 1:
        return None
    aval = jax.typeof(x)
    return tuple(aval.shape), str(aval.dtype), bool(getattr(aval, "weak_type", False))


_LOG: list = []


def build_log() -> list:
    """One dict per program this process built: name, source ("compiled" or "disk"), seconds
    (trace, lower, compile, load) and, with ``RVPLAN_PROGRAM_LOG=1``, the program's size."""
    return list(_LOG)


def _logging() -> bool:
    return os.environ.get("RVPLAN_PROGRAM_LOG", "0") not in ("", "0")


def _record(entry):
    _LOG.append(entry)
    if _logging():
        times = " ".join(f"{k} {entry[k]:.3f}s" for k in ("trace", "lower", "compile", "load") if k in entry)
        size = "".join(f" {k} {entry[k]}" for k in ("stablehlo_ops", "kernels") if k in entry)
        print(f"rvplan program {entry['name']} [{entry['source']}]: {times}{size}", file=sys.stderr)


def sizes(lowered, compiled):
    """Approximate sizes: StableHLO ops of the lowered program, XLA:CPU kernels of the compiled
    one (fusions and library calls). Only asked for where logging is on: the texts of large
    programs are megabytes."""
    stablehlo = sum(line.count("stablehlo.") for line in lowered.as_text().splitlines())
    hlo = (compiled.as_text() or "").splitlines()
    kernels = sum(1 for line in hlo if " fusion(" in line or " custom-call(" in line)
    return {"stablehlo_ops": stablehlo, "kernels": kernels}


def build(fun, args, *, name, parts=(), disk=True, once=False, loops=True, reductions=True, background=False):
    """The compiled program of ``fun`` for the structure of ``args`` (a tuple of positional
    pytrees): loaded from the disk cache where it holds one for this function, ``parts``
    (hashable, printable data the program depends on besides its arguments) and the
    arguments' structure; otherwise traced, lowered and compiled, and stored. ``disk``: False
    for a function whose code the cache's fingerprint does not cover (not rvplan's).
    ``once``: a program that runs once per problem (``ONCE_OPTIONS``); ``loops``: False
    compiles it without ``LOOP_PASSES``, ``reductions`` False without ``TREE_REDUCTION_PASS``;
    ``background``: compiled by a worker thread (a
    ``Pending`` program; traced and lowered here)."""
    leaves, treedef = jax.tree.flatten(args)
    avals = [_disk_leaf(x) for x in leaves]
    key = None
    usable = disk and None not in avals and _diskcache.keyable(treedef, parts)
    if usable and _diskcache.directory() is not None:
        options = cpu_options(once, loops, reductions) if jax.default_backend() == "cpu" else {}
        key = _diskcache.key_of((name, parts, str(treedef), tuple(avals), sorted(options.items()), small_loop_bytes()))
        t0 = time.perf_counter()
        loaded = _diskcache.load(key, name)
        if loaded is not None:
            _record({"name": name, "source": "disk", "load": time.perf_counter() - t0})
            return _FromDisk(loaded, key, lambda: _compile(fun, args, name, None, once, loops, reductions))
    return _compile(fun, args, name, key, once, loops, reductions, background=background)


_PAUSES = [0]  # traces under way that paused the collector (nested builds: the outermost resumes it)


@contextlib.contextmanager
def tracing():
    """Python's cyclic garbage collector paused for a trace and its lowering (the module's
    docstring: why), and resumed after it where it was running; ``RVPLAN_TRACE_GC=1``: not
    paused."""
    if os.environ.get("RVPLAN_TRACE_GC", "0") not in ("", "0"):
        yield
        return
    with _LOCK:
        pause = _PAUSES[0] == 0 and gc.isenabled()
        if pause or _PAUSES[0]:
            _PAUSES[0] += 1
        if pause:
            gc.disable()
    try:
        yield
    finally:
        with _LOCK:
            if _PAUSES[0]:
                _PAUSES[0] -= 1
                if _PAUSES[0] == 0:
                    gc.enable()


def _compile(fun, args, name, key, once=False, loops=True, reductions=True, background=False):
    """Trace, lower and compile ``fun`` for ``args``; store it under ``key`` (unless None).
    ``background``: the compile is a worker thread's (a ``Pending`` program)."""
    with tracing():
        t0 = time.perf_counter()
        traced = jax.jit(fun, keep_unused=True).trace(*args)
        t1 = time.perf_counter()
        lowered = traced.lower()
        t2 = time.perf_counter()

    def finish():
        t3 = time.perf_counter()
        compiled, from_jax_cache = _compiled_and_where_from(lowered, once, loops, reductions)
        t4 = time.perf_counter()
        source = "jax cache" if from_jax_cache else "compiled"
        entry = {"name": name, "source": source, "trace": t1 - t0, "lower": t2 - t1, "compile": t4 - t3}
        if background:
            entry["background"] = True
        if _logging():
            entry.update(sizes(lowered, compiled))
        # an executable JAX loaded from its own persistent cache serialises without its kernels
        # (measured: the re-serialised entry fails with "Function ... not found"): not stored
        if key is not None and not from_jax_cache and _storable(compiled):
            _diskcache.store(key, compiled, name)
        _record(entry)
        return compiled

    return Pending(_worker().submit(finish)) if background else finish()


def _compiled_and_where_from(lowered, once=False, loops=True, reductions=True):
    """(compiled program, whether JAX's persistent compilation cache served it)."""
    hits = []
    me = threading.get_ident()

    def listener(event, **_):  # (events of this thread's compile only)
        if event == "/jax/compilation_cache/cache_hits" and threading.get_ident() == me:
            hits.append(event)

    jax.monitoring.register_event_listener(listener)
    try:
        compiled = compile_lowered(lowered, once, loops, reductions)
    finally:
        jax.monitoring.unregister_event_listener(listener)
    return compiled, bool(hits)


class _FromDisk:
    """A program loaded from the disk cache, checked on its first run: where XLA cannot run
    it after all (an entry whose executable lost a kernel), the entry is dropped and the
    program compiled instead; the caller never sees the failure."""

    def __init__(self, loaded, key, rebuild):
        self.loaded, self.key, self.rebuild, self.trusted, self.fallback = loaded, key, rebuild, False, None

    def __call__(self, *args):
        if self.fallback is not None:
            return self.fallback(*args)
        if self.trusted:
            return self.loaded(*args)
        try:
            out = jax.block_until_ready(self.loaded(*args))
        except jax.errors.JaxRuntimeError:
            _diskcache.discard(self.key)
            self.fallback = self.rebuild()
            return self.fallback(*args)
        self.trusted = True
        return out


def _storable(compiled) -> bool:
    """Whether the loaded form can run it: every argument kept, no effects, no callbacks."""
    try:
        call = compiled._executable.unsafe_call  # noqa: SLF001  (jax's executable wrapper)
        kept = call.kept_var_idx == set(range(len(jax.tree.leaves(compiled.args_info))))
        plain = not (call.ordered_effects or call.has_unordered_effects or call.has_host_callbacks)
        return kept and plain and not compiled._params.const_args  # noqa: SLF001
    except Exception:  # noqa: BLE001  (a jax without these internals: do not store)
        return False


def program(fun=None, *, static_argnames=(), once=False):
    """``jax.jit`` whose executables live in the bounded cache (and on disk); ``once``: a
    program that runs once per problem in little time, compiled with ``ONCE_OPTIONS``.

    Called on concrete values, the program for their structure (pytree structure, shapes,
    dtypes, shardings and the static arguments' values) is looked up, loaded or compiled
    ahead of time and run. Called on tracers (inside ``jit``, ``grad``, ``vmap``), it behaves
    as ``jax.jit``: the enclosing program owns the compiled code.
    """
    if fun is None:
        return functools.partial(program, static_argnames=static_argnames, once=once)
    static_argnames = tuple(static_argnames)
    jitted = jax.jit(fun, static_argnames=static_argnames)
    signature = inspect.signature(fun)
    name = f"{fun.__module__}.{fun.__qualname__}"

    def bind(args, kwargs):
        bound = signature.bind(*args, **kwargs)
        bound.apply_defaults()
        statics = tuple((k, v) for k, v in bound.arguments.items() if k in static_argnames)
        names = tuple(k for k in bound.arguments if k not in static_argnames)
        dynamic = tuple(bound.arguments[k] for k in names)
        leaves, treedef = jax.tree.flatten(dynamic)
        traced = any(isinstance(x, jax.core.Tracer) for x in leaves)
        return traced, (fun, names, treedef, tuple(leaf_key(x) for x in leaves), statics), dynamic

    def make(key, dynamic, background=False):
        _, names, _, _, statics = key

        # a fresh function per build: JAX's caches hold compiled code per traced function
        # (weakly), so the code is released once this cache drops the program
        def fresh(*values):
            return fun(**dict(zip(names, values)), **dict(statics))

        fresh.__name__, fresh.__qualname__ = fun.__name__, fun.__qualname__
        disk = fun.__module__.startswith("rvplan.")
        return build(fresh, dynamic, name=name, parts=(names, statics), disk=disk, once=once, background=background)

    @functools.wraps(fun)
    def call(*args, **kwargs):
        traced, key, dynamic = bind(args, kwargs)
        if traced:
            return jitted(*args, **kwargs)
        exe, _ = lookup(key, lambda: make(key, dynamic))
        return exe(*dynamic)

    def prefetch(*args, **kwargs):
        """Build the program these (concrete) arguments call, in the background: traced and
        lowered now, compiled by a worker thread while the caller goes on; the call then
        waits for it (nothing where the program is cached already)."""
        traced, key, dynamic = bind(args, kwargs)
        if not traced:
            lookup(key, lambda: make(key, dynamic, background=True))

    call.prefetch = prefetch
    return call


@program(once=True)
def stacked(trees):
    """Pytrees of one structure (a tuple of them) stacked leaf by leaf along a new leading
    axis, in one program: device arrays stay on the device (``_pytree.stack`` goes through
    the host, one transfer per leaf and tree; a problem's certificate paid ~2 ms for it)."""
    return jax.tree.map(lambda *leaves: jnp.stack(leaves), *trees)
