"""The package as a whole: every public name resolves, and no module imports another that imports it back."""
import ast
from pathlib import Path

import torchmimesis

SRC = Path(torchmimesis.__file__).resolve().parent


def test_public_names_resolve():
    for name in torchmimesis.__all__:
        assert getattr(torchmimesis, name) is not None, name
    assert "torchmimesis" in repr(torchmimesis.Mimesis)


def _module_name(path: Path) -> str:
    rel = path.relative_to(SRC).with_suffix("")
    parts = [p for p in rel.parts if p != "__init__"]
    return ".".join(["torchmimesis", *parts])


def _package_imports(path: Path) -> set:
    """Every torchmimesis module that ``path`` imports, at module level or inside a function."""
    mod = _module_name(path)
    pkg = mod if path.name == "__init__.py" else mod.rsplit(".", 1)[0]
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom):
            if node.level:
                base = pkg.split(".")[: len(pkg.split(".")) - node.level + 1]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            if target.startswith("torchmimesis"):
                out.add(target)
                for a in node.names:  # "from . import convert" names a module
                    out.add(f"{target}.{a.name}")
        elif isinstance(node, ast.Import):
            out.update(a.name for a in node.names if a.name.startswith("torchmimesis"))
    return out


def test_no_import_cycle():
    files = {_module_name(p): p for p in SRC.rglob("*.py")}
    graph = {m: {t for t in _package_imports(p) if t in files and t != m} for m, p in files.items()}
    # the package's __init__ resolves names lazily; a cycle through it is not an import cycle
    graph = {m: {t for t in ts if t != "torchmimesis"} for m, ts in graph.items() if m != "torchmimesis"}
    state: dict = {}

    def visit(m, stack):
        state[m] = "open"
        for t in sorted(graph.get(m, ())):
            if state.get(t) == "open":
                raise AssertionError("import cycle: " + " -> ".join(stack[stack.index(t):] + [t]))
            if t not in state:
                visit(t, stack + [t])
        state[m] = "done"

    for m in sorted(graph):
        if m not in state:
            visit(m, [m])
