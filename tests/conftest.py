"""Test configuration: float64 everywhere (the library itself never flips the flag)."""

import os
import tempfile

_flags = os.environ.get("XLA_FLAGS", "")
if "xla_force_host_platform_device_count" not in _flags:
    _flags += " --xla_force_host_platform_device_count=4"
# rvplan compiles its own programs with XLA:CPU's legacy kernel emitters (rvplan._programs);
# the tests' own jax.jit programs (implicit derivatives, notebooks) get them here: measured
# ~20 % less compile time (90 -> 70 s for two implicit tests, cold cache), same results.
if "xla_cpu_use_fusion_emitters" not in _flags:
    _flags += " --xla_cpu_use_fusion_emitters=false"
# The suite's time is XLA:CPU compile time, not run time (solves of milliseconds): LLVM's
# optimisation level 0 compiles the same programs (XLA never enables fast-math; the
# arithmetic is the same, the kernels slower) in ~30 % less time (the SO(3) Newton
# program: 8.6 -> 6 s). Users' programs compile at XLA's default.
if "xla_backend_optimization_level" not in _flags:
    _flags += " --xla_backend_optimization_level=0"
# Of XLA's own passes, three optional loop optimisations were ~40 % of the SO(3) Newton
# program's compile at that level (while-loop-invariant-code-motion 1.2 s, simplify-while-loops
# 0.9 s, the post-scatter-expansion simplification 0.8 s of 6.2 s): off here, 6.2 -> 3.8 s.
# (For users' programs, at XLA's default level: the sphere demo's compile 5.8 -> 4.7 s, its
# warm solve 6.6 -> 7.6 ms, so rvplan leaves them on.)
_LOOP_PASSES = ("while-loop-invariant-code-motion", "simplify-while-loops", "post_scatter_expansion_simplification")
if "xla_disable_hlo_passes" not in _flags:
    _flags += " --xla_disable_hlo_passes=" + ",".join(_LOOP_PASSES)
os.environ["XLA_FLAGS"] = _flags.strip()

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)
# Share compiled programs between the xdist workers, the notebooks' kernels and repeated runs:
# compile time, not run time, dominates this suite. rvplan's own programs go to rvplan's disk
# cache (a directory of the suite's, unless the caller chose one); the tests' own jax.jit
# programs to JAX's persistent cache (the tests may set JAX's configuration; the library never does).
os.environ.setdefault("RVPLAN_CACHE_DIR", os.path.join(tempfile.gettempdir(), f"rvplan-test-cache-{os.getuid()}"))
jax.config.update("jax_compilation_cache_dir", os.path.join(tempfile.gettempdir(), "rvplan-test-jax-cache"))
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)

import hypothesis  # noqa: E402

hypothesis.settings.register_profile("rvplan", deadline=None, max_examples=15, derandomize=True, print_blob=True)
hypothesis.settings.load_profile("rvplan")

import pytest  # noqa: E402

#: XLA:CPU maps memory pages per compiled kernel and Linux caps a process at vm.max_map_count
#: (65,530) mappings; rvplan bounds its own programs (rvplan._programs), but the tests' own
#: jax.jit calls are kept by JAX. Past this many mappings a worker drops JAX's caches.
MAX_MAPPINGS = 40_000


#: ``RVPLAN_TEST_BUILD_LOG=<file prefix>``: each worker writes the programs rvplan built, with
#: the test that built them and their seconds, to ``<prefix>-<worker>.json`` (where the suite's
#: time goes: it is compile time).
_BUILD_LOG = os.environ.get("RVPLAN_TEST_BUILD_LOG")
_BUILDS = []
#: and, per test, JAX's own tracing and XLA compiles (every program: rvplan's, the tests' own
#: jax.jit ones, and each op run eagerly the first time), counted and timed
_JAX_EVENTS = {
    "/jax/core/compile/jaxpr_trace_duration": "trace",
    "/jax/core/compile/backend_compile_duration": "compile",
}
_JAX_TALLY = {}
if _BUILD_LOG:

    def _tally(event, seconds, **_):
        kind = _JAX_EVENTS.get(event)
        if kind is not None:
            n, total = _JAX_TALLY.get(kind, (0, 0.0))
            _JAX_TALLY[kind] = (n + 1, total + seconds)

    jax.monitoring.register_event_duration_secs_listener(_tally)


@pytest.fixture(autouse=True)
def _bounded_compiled_code(request):
    from rvplan import _programs

    before = len(_programs.build_log())
    _JAX_TALLY.clear()
    yield
    if _BUILD_LOG:
        _BUILDS.extend(dict(e, test=request.node.nodeid) for e in _programs.build_log()[before:])
        tally = {k: list(v) for k, v in _JAX_TALLY.items()}  # kind: [count, seconds]
        _BUILDS.append({"name": "jax events", "test": request.node.nodeid, **tally})

    if _programs.memory_mappings() > MAX_MAPPINGS:
        _programs.clear()
        jax.clear_caches()


def pytest_sessionfinish(session):
    if _BUILD_LOG:
        import json

        worker = os.environ.get("PYTEST_XDIST_WORKER", "main")
        with open(f"{_BUILD_LOG}-{worker}.json", "w") as f:
            json.dump(_BUILDS, f)
