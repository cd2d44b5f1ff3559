"""Frozen dataclasses registered as pytrees: the one pytree mechanism of rvplan.

A field is a pytree child (its arrays are leaves: traced under ``jit``, batched under ``vmap``,
differentiated) unless it is marked ``static_field()``, in which case it is part of the tree
structure (hashable, compared by value, a new value compiles a new program)::

    @pytree_dataclass
    class Cap:
        center: jax.Array
        radius: jax.Array
        cutoff: float | None = static_field(default=None)

Unflattening sets the fields directly (it never calls ``__init__``), so a class may keep a
constructor of its own that validates or converts its arguments (``Problem`` does).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np


def static_field(**kwargs):
    """A dataclass field that is static structure, not a pytree child."""
    return dataclasses.field(metadata={"static": True}, **kwargs)


def _split(cls):
    fields = dataclasses.fields(cls)
    data = tuple(f.name for f in fields if not f.metadata.get("static", False))
    meta = tuple(f.name for f in fields if f.metadata.get("static", False))
    return data, meta


def pytree_dataclass(cls=None, **dataclass_options):
    """Make ``cls`` a frozen dataclass registered as a pytree (fields: children unless
    ``static_field()``). ``dataclass_options`` go to ``dataclasses.dataclass``."""
    if cls is None:
        return lambda c: pytree_dataclass(c, **dataclass_options)
    cls = dataclasses.dataclass(frozen=True, **dataclass_options)(cls)
    data, meta = _split(cls)
    keys = tuple(jax.tree_util.GetAttrKey(name) for name in data)

    def flatten_with_keys(obj):
        return tuple(zip(keys, (getattr(obj, name) for name in data))), tuple(getattr(obj, name) for name in meta)

    def flatten(obj):
        return tuple(getattr(obj, name) for name in data), tuple(getattr(obj, name) for name in meta)

    def unflatten(static, children):
        return set_fields(object.__new__(cls), **dict(zip(data, children)), **dict(zip(meta, static)))

    jax.tree_util.register_pytree_with_keys(cls, flatten_with_keys, unflatten, flatten)
    return cls


def replace(obj, **changes):
    """A copy of a pytree dataclass with some fields replaced (``__init__`` is not called)."""
    data, meta = _split(type(obj))
    unknown = set(changes) - set(data) - set(meta)
    if unknown:
        raise ValueError(f"replace: {', '.join(sorted(unknown))} not a field of {type(obj).__name__}")
    return set_fields(
        object.__new__(type(obj)), **{name: changes.get(name, getattr(obj, name)) for name in data + meta}
    )


def set_fields(obj, **values):
    """Set fields of a frozen dataclass (for constructors of their own and unflattening)."""
    for name, value in values.items():
        object.__setattr__(obj, name, value)
    return obj


def is_concrete(tree) -> bool:
    """Whether no leaf of ``tree`` is a tracer (we are not inside jit, grad, vmap, ...)."""
    return not any(isinstance(leaf, jax.core.Tracer) for leaf in jax.tree.leaves(tree))


def stack(trees):
    """Pytrees of one structure stacked leaf by leaf along a new leading axis: on the host
    (numpy, one transfer per leaf) where every leaf is concrete, since an eager ``jnp.stack``
    compiles a program the first time it is used; with ``jnp`` (traceable) otherwise."""
    if is_concrete(trees):
        return jax.tree.map(lambda *leaves: jax.device_put(np.stack([np.asarray(v) for v in leaves])), *trees)
    return jax.tree.map(lambda *leaves: jnp.stack([jnp.asarray(v) for v in leaves]), *trees)
