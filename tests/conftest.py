"""Test configuration: float64 everywhere (the library itself never flips the flag)."""

import os
import tempfile

os.environ.setdefault("XLA_FLAGS", "--xla_force_host_platform_device_count=4")

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)
# Share compiled programs between the xdist workers (and repeated runs): compile time,
# not run time, dominates this suite.
jax.config.update("jax_compilation_cache_dir", os.path.join(tempfile.gettempdir(), "rvplan-test-jax-cache"))
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)

import hypothesis  # noqa: E402

hypothesis.settings.register_profile("rvplan", deadline=None, max_examples=15, derandomize=True, print_blob=True)
hypothesis.settings.load_profile("rvplan")
