"""Dependency direction: every module imports; no import cycles; the model never imports the client or
the service; the client never imports torch (it may use the torch-free crt6d.model.draw only)."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
PACKAGES = {"model": "crt6d.model", "service": "crt6d.service", "client": "crt6d.client", "proto": "crt6d.proto"}


def _modules() -> dict[str, Path]:
    out = {}
    for folder, pkg in PACKAGES.items():
        for path in sorted((REPO / folder).rglob("*.py")):
            rel = path.relative_to(REPO / folder).with_suffix("")
            parts = [p for p in rel.parts if p != "__init__"]
            out[".".join([pkg, *parts])] = path
    return out


def _imports(name: str, path: Path, top_level_only: bool) -> set[str]:
    """Absolute names this module imports (``top_level_only``: at module level, ``if TYPE_CHECKING``
    blocks included, not inside functions)."""
    tree = ast.parse(path.read_text())
    is_pkg = path.name == "__init__.py"
    package = name if is_pkg else name.rpartition(".")[0]
    found = set()

    def visit(nodes):
        for node in nodes:
            if isinstance(node, ast.Import):
                found.update(a.name for a in node.names)
            elif isinstance(node, ast.ImportFrom):
                base = package
                for _ in range(node.level - 1):
                    base = base.rpartition(".")[0]
                mod = (base + ("." + node.module if node.module else "")) if node.level else node.module
                found.add(mod)
                found.update(f"{mod}.{a.name}" for a in node.names)  # from pkg import submodule
            if top_level_only:
                if isinstance(node, (ast.If, ast.Try, ast.With)):
                    visit(ast.iter_child_nodes(node))
                elif isinstance(node, ast.ClassDef):
                    visit(node.body)
            elif not isinstance(node, (ast.Import, ast.ImportFrom)):
                visit(ast.iter_child_nodes(node))

    visit(tree.body)
    return found


def test_every_module_imports():
    names = [n for n in _modules() if not n.endswith("__main__")]
    code = "import importlib, sys\nfor n in sys.argv[1:]:\n    importlib.import_module(n)\nprint('ok')"
    out = subprocess.run([sys.executable, "-c", code, *names], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0 and out.stdout.strip() == "ok", out.stderr[-3000:]


def test_no_import_cycles():
    mods = _modules()
    graph = {n: {m for m in _imports(n, p, top_level_only=True) if m in mods and m != n} for n, p in mods.items()}
    # a package's __init__ importing its own submodules is the package's API, not a cycle
    graph = {n: {m for m in deps if not (m.startswith(n + ".") and mods[n].name == "__init__.py")}
             for n, deps in graph.items()}
    state: dict[str, int] = {}
    stack: list[str] = []

    def dfs(n: str) -> None:
        state[n] = 1
        stack.append(n)
        for m in sorted(graph[n]):
            if state.get(m) == 1:
                raise AssertionError("import cycle: " + " -> ".join(stack[stack.index(m):] + [m]))
            if m not in state:
                dfs(m)
        stack.pop()
        state[n] = 2

    for n in sorted(graph):
        if n not in state:
            dfs(n)


def test_dependency_direction():
    mods = _modules()
    bad = []
    for name, path in mods.items():
        imports = _imports(name, path, top_level_only=False)
        if name.startswith("crt6d.model"):
            bad += [(name, m) for m in imports if m.startswith(("crt6d.client", "crt6d.service"))]
        if name.startswith("crt6d.client"):
            bad += [(name, m) for m in imports if m.split(".")[0] in ("torch", "torchvision", "timm")]
            bad += [(name, m) for m in imports if m.startswith("crt6d.service")]
            bad += [(name, m) for m in imports if m.startswith("crt6d.model") and m not in ("crt6d.model", "crt6d.model.draw")
                    and not m.startswith("crt6d.model.draw.")]
    assert not bad, bad


def test_client_modules_import_without_torch():
    names = [n for n in _modules() if n.startswith(("crt6d.client", "crt6d.proto")) and not n.endswith("generate")]
    code = ("import importlib, sys\nsys.modules['torch'] = None\nsys.modules['torchvision'] = None\n"
            "for n in sys.argv[1:]:\n    importlib.import_module(n)\nprint('ok')")
    out = subprocess.run([sys.executable, "-c", code, *names], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0 and out.stdout.strip() == "ok", out.stderr[-3000:]
