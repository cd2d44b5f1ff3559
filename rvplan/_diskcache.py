"""rvplan's compiled programs on disk, so that a new process skips tracing, lowering and
XLA's compile of every program structure it has seen before.

Where: ``$RVPLAN_CACHE_DIR``, else ``$XDG_CACHE_HOME/rvplan``, else ``~/.cache/rvplan``;
``RVPLAN_CACHE=0`` switches it off. JAX's own configuration is never changed.

What an entry holds: the XLA executable's bytes (``Client.serialize_executable``) and the
structure of the program's outputs, in a format of rvplan's own (no pickle): a header with a
magic string, the entry's full key, the payload's length and its SHA-256 digest. An entry is
used only when all of these check out and XLA deserialises it; anything else (a stale,
truncated, corrupt or foreign entry, an XLA that refuses it) is ignored and the program is
built again, never run half-read.

What the key holds: the program's function, the pytree structure of its arguments (static
data included), the shapes, dtypes and weak types of its array leaves, its static
arguments, and a fingerprint of everything the compiled code depends on: rvplan's own
source files (any change to rvplan's code is a new key), the jax and jaxlib versions, the
backend, its devices and platform version, the CPU (model and feature flags), ``XLA_FLAGS``
and the JAX options that change lowering. Programs whose static data hold user callables (a
``potential``, a ``LevelSet`` function, an ``Obstacle`` barrier) cannot be keyed by value:
they are never stored (a process compiles them once and keeps them in memory).

The cache runs what it loads, so it is a way into the process: its directory must belong to
the user and be writable by nobody else (rvplan creates it with mode 0700, and refuses, with
a warning, one that is group- or world-writable or owned by someone else).
"""

from __future__ import annotations

import hashlib
import importlib
import json
import os
import pathlib
import platform
import struct
import sys
import types
import warnings

import jax

MAGIC = b"RVPLAN-PROGRAM-1\n"
#: the cache's size in bytes before the least recently used entries go (RVPLAN_CACHE_MAX_MB)
MAX_BYTES = int(float(os.environ.get("RVPLAN_CACHE_MAX_MB", "2048")) * 2**20)

_STATE = {"fingerprint": None, "failures": 0, "loads": 0, "stores": 0, "misses": 0, "warned": set()}


def _warn(what, message):
    if what not in _STATE["warned"]:
        _STATE["warned"].add(what)
        warnings.warn(message, RuntimeWarning, stacklevel=4)


def directory() -> pathlib.Path | None:
    """The cache directory (created, mode 0700), or None where the cache is off or refused."""
    if os.environ.get("RVPLAN_CACHE", "1").strip().lower() in ("0", "false", "off", "no"):
        return None
    path = _configured_path()
    try:
        path.mkdir(mode=0o700, parents=True, exist_ok=True)
        info = path.stat()
    except OSError as e:
        _warn(("dir", str(path)), f"rvplan: cache directory {path} unusable ({e}); compiling without a disk cache")
        return None
    if info.st_uid != os.getuid():
        _warn(("owner", str(path)), f"rvplan: cache directory {path} belongs to another user; not using it")
        return None
    if info.st_mode & 0o022:
        _warn(("mode", str(path)), f"rvplan: cache directory {path} is group- or world-writable; not using it")
        return None
    return path


def _configured_path() -> pathlib.Path:
    if os.environ.get("RVPLAN_CACHE_DIR"):
        return pathlib.Path(os.environ["RVPLAN_CACHE_DIR"]).expanduser()
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return pathlib.Path(base) / "rvplan"


def _cpu() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            lines = [line for line in f if line.startswith(("model name", "flags", "Features", "CPU part"))]
        return "".join(sorted(set(lines)))
    except OSError:
        return platform.processor() + platform.machine()


def fingerprint() -> str:
    """What every entry's compiled code depends on besides its own key (computed once)."""
    if _STATE["fingerprint"] is None:
        h = hashlib.sha256()
        package = pathlib.Path(__file__).resolve().parent
        for source in sorted(package.rglob("*.py")):
            h.update(str(source.relative_to(package)).encode())
            h.update(source.read_bytes())
        device = jax.devices()[0]
        client = device.client
        parts = [
            jax.__version__,
            getattr(importlib.import_module("jaxlib"), "__version__", "?"),
            sys.version,
            jax.default_backend(),
            device.device_kind,
            getattr(client, "platform_version", ""),
            str(len(jax.devices())),
            os.environ.get("XLA_FLAGS", ""),
            _cpu(),
            repr([getattr(jax.config, o, None) for o in ("jax_enable_x64", "jax_default_matmul_precision")]),
        ]
        for p in parts:
            h.update(p.encode())
            h.update(b"\0")
        _STATE["fingerprint"] = h.hexdigest()
    return _STATE["fingerprint"]


# -- what may be keyed ---------------------------------------------------------------------


def _user_callable(value) -> bool:
    """A callable that is not rvplan's own (a user's potential, barrier, level-set function)."""
    if isinstance(value, types.FunctionType | types.BuiltinFunctionType | types.MethodType):
        return not getattr(value, "__module__", "").startswith("rvplan")
    return callable(value) and not isinstance(value, type) and not type(value).__module__.startswith("rvplan")


def _static_values(treedef):
    """Every piece of static data in a pytree structure (node data, recursively)."""
    out = []
    stack = [treedef]
    while stack:
        t = stack.pop()
        data = t.node_data()
        if data is not None:
            out.append(data[1])
        stack.extend(t.children())
    return out


def _flatten_values(value):
    if isinstance(value, tuple | list):
        for v in value:
            yield from _flatten_values(v)
    elif isinstance(value, dict):
        for v in value.values():
            yield from _flatten_values(v)
    else:
        yield value


def keyable(treedef, statics) -> bool:
    """Whether a program of this argument structure can be keyed by value (no user callables)."""
    values = list(_flatten_values([*_static_values(treedef), *statics]))
    return not any(_user_callable(v) for v in values)


def key_of(parts) -> str:
    return hashlib.sha256((fingerprint() + "\n" + repr(parts)).encode()).hexdigest()


# -- the output structure, encoded without pickle -----------------------------------------


def encode_tree(treedef):
    """A JSON-able description of an output pytree structure (leaves, None, tuples, lists,
    dicts with string keys, and rvplan's NamedTuples), or None where it has other nodes."""
    data = treedef.node_data()
    if data is None:
        return "*" if treedef.num_leaves == 1 and treedef.num_nodes == 1 else None
    kind, aux = data
    children = [encode_tree(c) for c in treedef.children()]
    if any(c is None for c in children):
        return None
    if kind is type(None):
        return {"none": True}
    if kind is tuple:
        return {"tuple": children}
    if kind is list:
        return {"list": children}
    if kind is dict:
        if not all(isinstance(k, str) for k in aux):
            return None
        return {"dict": list(aux), "children": children}
    if isinstance(kind, type) and issubclass(kind, tuple) and hasattr(kind, "_fields"):
        if not kind.__module__.startswith("rvplan."):
            return None
        return {"namedtuple": [kind.__module__, kind.__qualname__], "children": children}
    return None


def _template(code):
    """A pytree with 0 at the leaves whose structure ``code`` describes."""
    if code == "*":
        return 0
    if "none" in code:
        return None
    if "tuple" in code:
        return tuple(_template(c) for c in code["tuple"])
    if "list" in code:
        return [_template(c) for c in code["list"]]
    if "dict" in code:
        return {k: _template(c) for k, c in zip(code["dict"], code["children"])}
    module, name = code["namedtuple"]
    if not module.startswith("rvplan."):
        raise ValueError(f"not an rvplan type: {module}")
    cls = importlib.import_module(module)
    for part in name.split("."):
        cls = getattr(cls, part)
    if not (isinstance(cls, type) and issubclass(cls, tuple) and hasattr(cls, "_fields")):
        raise ValueError(f"not a NamedTuple: {module}.{name}")
    return cls(*(_template(c) for c in code["children"]))


def decode_tree(code):
    return jax.tree.structure(_template(code))


# -- entries -------------------------------------------------------------------------------


def _initialise_libraries():
    """Initialise what a lowering would have: LAPACK's function table, which jax fills the
    first time it lowers a linear-algebra call (``prepare_lapack_call``). A program loaded
    from disk skips the lowering; run without it, its LAPACK calls jump to null pointers."""
    from jax._src.lax import linalg  # noqa: PLC0415  (jax's own module, not rvplan's)

    linalg.initialize_lapack()


class Loaded:
    """A program loaded from disk: called on the flattened leaves of its arguments."""

    def __init__(self, executable, out_tree, name):
        self.executable, self.out_tree, self.name = executable, out_tree, name

    def __call__(self, *args):
        leaves = [x if isinstance(x, jax.Array) else jax.device_put(x) for x in jax.tree.leaves(args)]
        results = self.executable.execute_sharded(leaves)
        outs = [arrays[0] for arrays in results.disassemble_into_single_device_arrays()]
        return jax.tree.unflatten(self.out_tree, outs)


def _path(key) -> pathlib.Path | None:
    d = directory()
    return None if d is None else d / f"{key[:2]}" / f"{key}.xla"


def load(key, name):
    """The program stored under ``key`` (a ``Loaded``), or None."""
    path = _path(key)
    if path is None or not path.exists():
        _STATE["misses"] += 1
        return None
    try:
        blob = path.read_bytes()
        if not blob.startswith(MAGIC):
            raise ValueError("bad magic")
        head = len(MAGIC)
        (meta_len,) = struct.unpack_from("<Q", blob, head)
        meta = json.loads(blob[head + 8 : head + 8 + meta_len])
        payload = blob[head + 8 + meta_len :]
        if meta["key"] != key or meta["length"] != len(payload):
            raise ValueError("foreign or truncated entry")
        if hashlib.sha256(payload).hexdigest() != meta["sha256"]:
            raise ValueError("digest mismatch")
        out_tree = decode_tree(meta["out_tree"])
        _initialise_libraries()
        device = jax.devices()[0]
        executable = device.client.deserialize_executable(payload, executable_devices=[device])
    except Exception as e:  # noqa: BLE001  (any failure: rebuild, never run a half-read entry)
        _STATE["failures"] += 1
        if _STATE["failures"] >= 3 and _STATE["loads"] == 0:
            _warn(
                "never",
                f"rvplan: {_STATE['failures']} cache entries in {directory()} failed to load and none loaded "
                f"({type(e).__name__}: {e}); this host may reject cached executables (see jax issue #38445); "
                "set RVPLAN_CACHE=0 to stop trying",
            )
        _STATE["misses"] += 1
        return None
    _STATE["loads"] += 1
    try:
        os.utime(path)  # least recently used goes first
    except OSError:
        pass
    return Loaded(executable, out_tree, name)


def store(key, compiled, name) -> bool:
    """Write ``compiled`` (a ``jax.stages.Compiled``) under ``key``; False where it cannot be
    (outputs of a structure the entries do not encode, an executable XLA cannot serialise)."""
    path = _path(key)
    if path is None:
        return False
    try:
        out_tree = encode_tree(compiled.out_tree)
        if out_tree is None:
            return False
        executable = compiled._executable.xla_executable  # noqa: SLF001  (jax's compiled program)
        payload = executable.client.serialize_executable(executable)
        meta = json.dumps(
            {
                "key": key,
                "name": name,
                "length": len(payload),
                "sha256": hashlib.sha256(payload).hexdigest(),
                "out_tree": out_tree,
            }  # fmt: skip
        ).encode()
        path.parent.mkdir(mode=0o700, exist_ok=True)
        tmp = path.with_name(f"{path.name}.{os.getpid()}.{os.urandom(4).hex()}.tmp")
        with open(tmp, "wb") as f:
            f.write(MAGIC + struct.pack("<Q", len(meta)) + meta + payload)
        os.replace(tmp, path)  # atomic: a reader sees the old entry or the new one, whole
    except Exception:  # noqa: BLE001  (a cache that cannot write is no cache, not an error)
        return False
    _STATE["stores"] += 1
    _prune(path.parent.parent)
    return True


def discard(key):
    """Drop the entry under ``key`` (one that loaded but would not run)."""
    _STATE["failures"] += 1
    path = _path(key)
    try:
        if path is not None:
            path.unlink()
    except OSError:
        pass


def _prune(root):
    """Drop the least recently used entries beyond ``MAX_BYTES``."""
    try:
        entries = [(info.st_mtime, info.st_size, p) for p in root.glob("*/*.xla") for info in (p.stat(),)]
    except OSError:
        return
    total = sum(size for _, size, _ in entries)
    for _, size, p in sorted(entries):
        if total <= MAX_BYTES:
            break
        try:
            p.unlink()
            total -= size
        except OSError:
            pass


def stats() -> dict:
    """This process's cache counters: entries loaded, stored, missed, failed to load."""
    return {k: _STATE[k] for k in ("loads", "stores", "misses", "failures")}
