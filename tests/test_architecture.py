"""The house stays one-way: rvplan's modules, read with ``ast``, import each other without a
circle (imports inside functions counted), take no other module's private names, and import
relatively only at the top of a file (the CLI's deliberate lazy imports of ``rvplan`` aside)."""

import ast
import pathlib

import pytest

PACKAGE = pathlib.Path(__file__).resolve().parent.parent / "rvplan"


def _module_name(path: pathlib.Path) -> str:
    parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _modules() -> dict:
    return {_module_name(p): p for p in sorted(PACKAGE.rglob("*.py"))}


def _resolve(module: str, is_package: bool, node: ast.ImportFrom) -> str:
    """The absolute module an ``ImportFrom`` names (``from .x import y`` inside ``module``)."""
    if node.level == 0:
        return node.module or ""
    base = module.split(".")
    if not is_package:
        base = base[:-1]
    base = base[: len(base) - (node.level - 1)]
    return ".".join(base + ([node.module] if node.module else []))


class _Reader(ast.NodeVisitor):
    """Every rvplan import of one module (with where it stands) and every use of a private
    name of another rvplan module."""

    def __init__(self, module, is_package, modules):
        self.module, self.is_package, self.modules = module, is_package, modules
        self.imports = []  # (target module, line, inside a function)
        self.private = []  # (what, line)
        self.aliases = {}  # local name -> rvplan module
        self.depth = 0

    def _target(self, name):
        return name if name in self.modules else None

    def visit_FunctionDef(self, node):
        self.depth += 1
        self.generic_visit(node)
        self.depth -= 1

    visit_AsyncFunctionDef = visit_FunctionDef
    visit_Lambda = visit_FunctionDef

    def visit_Import(self, node):
        for alias in node.names:
            if alias.name.split(".")[0] == "rvplan":
                self.imports.append((alias.name, node.lineno, self.depth > 0, False))
                if alias.asname:
                    self.aliases[alias.asname] = alias.name

    def visit_ImportFrom(self, node):
        source = _resolve(self.module, self.is_package, node)
        if source.split(".")[0] != "rvplan":
            return
        relative = node.level > 0
        for alias in node.names:
            full = f"{source}.{alias.name}"
            if full in self.modules:  # ``from . import tangent``: the submodule itself
                self.imports.append((full, node.lineno, self.depth > 0, relative))
                self.aliases[alias.asname or alias.name] = full
            else:
                self.imports.append((source, node.lineno, self.depth > 0, relative))
                if alias.name.startswith("_") and not alias.name.startswith("__") and source != self.module:
                    self.private.append((f"{source}.{alias.name}", node.lineno))

    def visit_Attribute(self, node):
        if isinstance(node.value, ast.Name) and node.value.id in self.aliases:
            target = self.aliases[node.value.id]
            if node.attr.startswith("_") and not node.attr.startswith("__") and target != self.module:
                self.private.append((f"{target}.{node.attr}", node.lineno))
        self.generic_visit(node)


def _read():
    modules = _modules()
    readers = {}
    for name, path in modules.items():
        reader = _Reader(name, path.name == "__init__.py", modules)
        reader.visit(ast.parse(path.read_text(), filename=str(path)))
        readers[name] = reader
    return modules, readers


def _graph(modules, readers):
    """Module → the rvplan modules it imports (the package ``rvplan`` itself excluded: only
    the CLI imports it, deliberately and lazily, as a user would)."""
    graph = {name: set() for name in modules}
    for name, reader in readers.items():
        for target, *_ in reader.imports:
            if target in modules and target != name and target != "rvplan":
                graph[name].add(target)
    return graph


def _cycles(graph):
    """The strongly connected components with more than one module (Tarjan)."""
    index, low, stack, on, out = {}, {}, [], set(), []

    def visit(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in graph[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in graph:
        if v not in index:
            visit(v)
    return out


def test_no_import_circle():
    modules, readers = _read()
    assert _cycles(_graph(modules, readers)) == []


def test_no_module_takes_another_modules_private_name():
    _, readers = _read()
    found = [f"{name}:{line}: {what}" for name, r in readers.items() for what, line in r.private]
    assert found == []


def test_no_relative_import_inside_a_function():
    _, readers = _read()
    found = [
        f"{name}:{line}: {target}"
        for name, r in readers.items()
        if name != "rvplan.cli"
        for target, line, inside, relative in r.imports
        if inside and relative
    ]
    assert found == []


def test_the_reader_sees_what_it_must():
    """The checks above could fail: on a made-up package the reader finds a circle, a
    private name taken and an import inside a function."""
    modules = {"rvplan": None, "rvplan.a": None, "rvplan.b": None, "rvplan.s": None, "rvplan.s.t": None}
    a = _Reader("rvplan.a", False, modules)
    a.visit(ast.parse("from . import b\nfrom .s import t\ndef f():\n    from .b import _hidden\n    return t._x\n"))
    b = _Reader("rvplan.b", False, modules)
    b.visit(ast.parse("import rvplan.a as aa\n"))
    graph = _graph(modules, {"rvplan.a": a, "rvplan.b": b, "rvplan": _Reader("rvplan", True, modules)} | {
        "rvplan.s": _Reader("rvplan.s", True, modules), "rvplan.s.t": _Reader("rvplan.s.t", False, modules)
    })  # fmt: skip
    assert _cycles(graph) == [["rvplan.a", "rvplan.b"]]
    assert [w for w, _ in a.private] == ["rvplan.b._hidden", "rvplan.s.t._x"]
    assert [(t, inside, rel) for t, _, inside, rel in a.imports if inside] == [("rvplan.b", True, True)]


@pytest.mark.parametrize("name", sorted(_modules()))
def test_every_module_imports(name):
    __import__(name)
