"""The package's rooms stay small enough to enter: no module over 500 lines and no
function over 80 in ``src/``, and no import cycle between the modules of
``stagrl.experiments`` (docs/architecture.md)."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

SRC = Path(__file__).resolve().parents[1] / "src"
MAX_MODULE_LINES = 500
MAX_FUNCTION_LINES = 80


def _modules() -> list[Path]:
    return sorted(SRC.rglob("*.py"))


def long_functions(source: str, limit: int = MAX_FUNCTION_LINES) -> list[tuple[str, int, int]]:
    """``(qualified name, first line, length)`` of every function longer than ``limit``
    lines (from its ``def`` to its last line, decorators not counted)."""
    found = []

    def visit(node: ast.AST, prefix: str) -> None:
        for child in ast.iter_child_nodes(node):
            name = prefix
            if isinstance(child, ast.FunctionDef | ast.AsyncFunctionDef | ast.ClassDef):
                name = f"{prefix}{child.name}."
                if not isinstance(child, ast.ClassDef):
                    length = child.end_lineno - child.lineno + 1
                    if length > limit:
                        found.append((name[:-1], child.lineno, length))
            visit(child, name)

    visit(ast.parse(source), "")
    return found


def test_the_check_finds_a_long_function() -> None:
    body = "\n".join(f"    x{i} = {i}" for i in range(MAX_FUNCTION_LINES))
    source = f"class A:\n    def f(self):\n{body}\n\n\ndef g():\n    return 1\n"
    source = source.replace("\n    x", "\n        x")
    assert long_functions(source) == [("A.f", 2, MAX_FUNCTION_LINES + 1)]
    assert long_functions("def g():\n    return 1\n") == []


def test_no_function_over_80_lines() -> None:
    assert _modules(), f"no modules under {SRC}"
    too_long = [
        f"{path.relative_to(SRC)}:{line} {name} ({length} lines)"
        for path in _modules()
        for name, line, length in long_functions(path.read_text(encoding="utf-8"))
    ]
    assert not too_long, f"functions over {MAX_FUNCTION_LINES} lines: {too_long}"


def test_no_module_over_500_lines() -> None:
    too_long = [
        f"{path.relative_to(SRC)} ({n} lines)"
        for path in _modules()
        if (n := len(path.read_text(encoding="utf-8").splitlines())) > MAX_MODULE_LINES
    ]
    assert not too_long, f"modules over {MAX_MODULE_LINES} lines: {too_long}"


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(SRC).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def import_graph(sources: dict[str, str], prefix: str) -> dict[str, set[str]]:
    """``{module: the modules under prefix it imports}`` from every import statement of
    ``sources`` (``{module name: source}``), those inside functions included."""
    graph: dict[str, set[str]] = {}
    for name, source in sources.items():
        if not name.startswith(prefix):
            continue
        deps = set()
        for node in ast.walk(ast.parse(source)):
            if isinstance(node, ast.ImportFrom) and node.module and not node.level:
                targets = [node.module, *(f"{node.module}.{a.name}" for a in node.names)]
            elif isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            else:
                continue
            deps |= {t for t in targets if t in sources and t.startswith(prefix) and t != name}
        graph[name] = deps
    return graph


def find_cycle(graph: dict[str, set[str]]) -> list[str]:
    """One import cycle of ``graph`` (``[a, b, ..., a]``), or [] when there is none."""
    done: set[str] = set()

    def visit(node: str, path: list[str]) -> list[str]:
        if node in path:
            return path[path.index(node) :] + [node]
        if node in done:
            return []
        for dep in sorted(graph.get(node, ())):
            if cycle := visit(dep, [*path, node]):
                return cycle
        done.add(node)
        return []

    for start in sorted(graph):
        if cycle := visit(start, []):
            return cycle
    return []


def test_the_cycle_check_finds_a_cycle() -> None:
    sources = {
        "p.a": "from p.b import f",
        "p.b": "def f():\n    import p.c",
        "p.c": "import p\nfrom p.b import f",
        "p": "",
    }
    assert find_cycle(import_graph(sources, "p.")) == ["p.b", "p.c", "p.b"]  # in a function too
    sources["p.c"] = "import p"
    assert find_cycle(import_graph(sources, "p.")) == []
    sources["p.c"] = "from p import a"  # the submodule p.a
    assert find_cycle(import_graph(sources, "p.")) == ["p.a", "p.b", "p.c", "p.a"]


def test_no_import_cycle_in_experiments() -> None:
    sources = {_module_name(p): p.read_text(encoding="utf-8") for p in _modules()}
    graph = import_graph(sources, "stagrl.experiments")
    assert "stagrl.experiments.trainers" in graph
    cycle = find_cycle(graph)
    assert not cycle, f"import cycle: {' -> '.join(cycle)}"


def test_trainer_modules_import_after_the_registry_in_a_fresh_interpreter() -> None:
    # the registry loads no trainer's module before it is looked up; each then imports
    code = (
        "import importlib, sys\n"
        "from stagrl.experiments.trainers import TRAINER_CLASSES, TRAINERS\n"
        "for name, where in TRAINER_CLASSES.items():\n"
        "    module = where.split(':')[0]\n"
        "    assert module not in sys.modules, module\n"
        "    importlib.import_module(module)\n"
        "print(sorted((name, cls.__name__) for name, cls in TRAINERS.items()))\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=False, cwd=SRC
    )
    assert out.returncode == 0, out.stderr
    assert "('ppo', 'PPOTrainer')" in out.stdout and "('maddpg', 'MADDPGTrainer')" in out.stdout
