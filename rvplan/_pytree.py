"""Frozen dataclasses registered as pytrees (array fields are leaves, the rest static)."""

import dataclasses

import jax


def pytree_dataclass(cls, data, meta=()):
    """Make ``cls`` a frozen dataclass whose ``data`` fields are pytree leaves."""
    cls = dataclasses.dataclass(frozen=True)(cls)
    return jax.tree_util.register_dataclass(cls, data_fields=list(data), meta_fields=list(meta))
