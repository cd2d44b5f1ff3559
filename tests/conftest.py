"""Test configuration: float64 everywhere (the library itself never flips the flag)."""

import os

os.environ.setdefault("XLA_FLAGS", "--xla_force_host_platform_device_count=4")

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)

import hypothesis  # noqa: E402

hypothesis.settings.register_profile("rvplan", deadline=None, max_examples=25, derandomize=True, print_blob=True)
hypothesis.settings.load_profile("rvplan")
