"""The layout of docs/architecture.md holds: each layer imports only the layers below it, no module circle,
and a function-local import only defers a heavy optional package, with its reason on the line."""
import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
#: orchestrator's layers, bottom to top (docs/architecture.md); a module may import its own layer and those below.
LAYERS = ("store", "spec", "engine", "results", "interop", "commands", "cli")
#: Packages a function may import locally (heavy or optional; each such import says why on its line).
DEFERRED = {"numpy", "scipy", "matplotlib", "dask", "distributed", "pyarrow", "psutil", "libcosimpy", "pythonfmu",
            "tqdm", "pymor", "orjson"}
#: Modules of the suite that only some paths need and that load a heavy package (imported where needed, with why).
DEFERRED_MODULES = {"fmus.controller.model", "fmus.controller.report", "fmus.native.generate", "fmus.ph"}
#: The one module that defers the project's own modules: the parser, so that --help loads no numpy.
DEFERS_ALL = {"orchestrator.cli"}


def _modules():
    out = {}
    for pkg in ("orchestrator", "fmus"):
        for path in sorted((ROOT / pkg).rglob("*.py")):
            parts = path.relative_to(ROOT).with_suffix("").parts
            out[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = path
    return out


MODULES = _modules()


def _imports(name, path):
    """(target module, line, is function-local, node) for every import of a project module in ``path``."""
    tree = ast.parse(path.read_text())
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                up = package.split(".")[:len(package.split(".")) - node.level + 1]
                base = ".".join(up + ([node.module] if node.module else []))
            targets = [f"{base}.{a.name}" if f"{base}.{a.name}" in MODULES else base for a in node.names]
        else:
            continue
        for t in targets:
            yield t, node.lineno, node.col_offset > 0, node


def _layer(module: str) -> int:
    parts = module.split(".")
    if parts[0] != "orchestrator" or len(parts) == 1:
        return len(LAYERS) if parts[0] == "orchestrator" else -1     # __init__/__main__ on top; fmus below all
    return LAYERS.index(parts[1]) if parts[1] in LAYERS else len(LAYERS)


def _graph():
    return {m: {t for t, *_ in _imports(m, p) if t in MODULES and t != m} for m, p in MODULES.items()}


def test_every_orchestrator_module_is_in_a_layer():
    loose = [m for m in MODULES if m.startswith("orchestrator.") and m.split(".")[1] not in LAYERS + ("__main__",)]
    assert loose == [], f"modules outside the layers of docs/architecture.md: {loose}"


def test_imports_only_go_down_the_layers():
    up = [f"{m} imports {t} (line {line})" for m, p in MODULES.items() for t, line, *_ in _imports(m, p)
          if t in MODULES and _layer(t) > _layer(m)]
    assert up == []


def test_the_units_import_nothing_from_the_orchestrator():
    up = [f"{m} imports {t}" for m, p in MODULES.items() if m.startswith("fmus")
          for t, *_ in _imports(m, p) if t.split(".")[0] == "orchestrator"]
    assert up == []


def test_no_circle_between_modules():
    graph, state, stack, circles = _graph(), {}, [], []

    def visit(m):
        state[m] = "open"
        stack.append(m)
        for t in sorted(graph[m]):
            if state.get(t) == "open":
                circles.append(" -> ".join(stack[stack.index(t):] + [t]))
            elif t not in state:
                visit(t)
        stack.pop()
        state[m] = "done"

    for m in sorted(graph):
        if m not in state:
            visit(m)
    assert circles == []


def test_the_layer_test_sees_an_upward_import(tmp_path, monkeypatch):
    """The checks above can fail: an engine module importing the results layer is reported."""
    bad = tmp_path / "bad.py"
    bad.write_text("def f():\n    from orchestrator.results.summary import OUTPUT\n")
    found = [(t, local) for t, _, local, _ in _imports("orchestrator.engine.bad", bad)]
    assert found == [("orchestrator.results.summary", True)]
    assert _layer("orchestrator.results.summary") > _layer("orchestrator.engine.bad")


@pytest.mark.parametrize("name", sorted(MODULES))
def test_function_local_imports_defer_a_heavy_package_and_say_why(name):
    path = MODULES[name]
    lines = path.read_text().splitlines()
    bad = []
    for _, line, local, node in _imports(name, path):
        if not local:
            continue
        top = (node.module or "") if isinstance(node, ast.ImportFrom) else node.names[0].name
        if (getattr(node, "level", 0) or top.split(".")[0] not in DEFERRED) and name not in DEFERS_ALL \
                and top not in DEFERRED_MODULES:
            bad.append(f"line {line}: {top} (import it at the top of the module)")
            continue
        k = line - 1                       # the reason: on the line, or a comment above its block of imports
        while k > 0 and (lines[k - 1].strip().startswith(("from ", "import ")) or not lines[k - 1].strip()):
            k -= 1
        if "#" not in lines[line - 1] and not lines[k - 1].strip().startswith("#") and "#" not in lines[k]:
            bad.append(f"line {line}: {top} has no reason")
    assert bad == []
