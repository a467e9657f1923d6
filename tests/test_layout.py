"""The package layout: roles, one-way imports, no cycles, short functions, tests that mirror it.

Layers, bottom to top (each may import the ones below it, never the ones beside or above):

- base: ``elasticflow._core`` (Rust), ``elasticflow.config``, ``elasticflow.checks``,
  ``elasticflow.outputs``, ``elasticflow.shipped``;
- ``elasticflow.modeling``: networks, objectives, encoders, embeddings, checkpoints, loading;
- ``elasticflow.training`` and ``elasticflow.deploy``, side by side (neither imports the other);
- ``elasticflow.benchmark``: Meta-World, evaluation, ``elasticflow run``; may import everything.

Imports are read from the source (every ``import`` statement, lazy ones inside functions
included; only ``if TYPE_CHECKING:`` blocks, which never run, are left out).
"""

from __future__ import annotations

import ast
import importlib
import re
import subprocess
import sys
from pathlib import Path

import pytest

import elasticflow
from elasticflow.cli import COMMANDS

PACKAGE = Path(elasticflow.__file__).resolve().parent
TESTS = Path(__file__).resolve().parent
BASE_MODULES = ("config", "checks", "outputs", "shipped")
BASE = {"elasticflow", "elasticflow._core", *(f"elasticflow.{m}" for m in BASE_MODULES)}
ROLES = ("modeling", "training", "deploy", "benchmark")
#: role -> the roles whose modules it may import (besides the base and itself)
ALLOWED: dict[str, set[str]] = {
    "modeling": set(),
    "training": {"modeling"},
    "deploy": {"modeling"},
    "benchmark": {"modeling", "training", "deploy"},
}
MAX_FUNCTION_LINES = 100
MAX_TOP_LEVEL_MODULES = 8


def _is_type_checking(node: ast.AST) -> bool:
    test = getattr(node, "test", None)
    return isinstance(node, ast.If) and (
        (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING")
        or (isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING")
    )


def _walk_runtime(tree: ast.AST) -> list[ast.AST]:
    """Every node of ``tree`` except those inside ``if TYPE_CHECKING:`` blocks."""
    out: list[ast.AST] = []
    todo: list[ast.AST] = [tree]
    while todo:
        node = todo.pop()
        out.append(node)
        if _is_type_checking(node):
            todo.extend(getattr(node, "orelse", []))
            continue
        todo.extend(ast.iter_child_nodes(node))
    return out


def _imports(path: Path) -> list[tuple[int, str]]:
    """Every ``elasticflow`` module a file imports at run time, lazy imports included."""
    found: list[tuple[int, str]] = []
    for node in _walk_runtime(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            found += [(node.lineno, a.name) for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            found.append((node.lineno, node.module))
            # `from elasticflow.deploy import export` imports the module elasticflow.deploy.export
            found += [(node.lineno, f"{node.module}.{a.name}") for a in node.names]
    return sorted((n, m) for n, m in found if m == "elasticflow" or m.startswith("elasticflow."))


def _module_name(path: Path) -> str:
    rel = path.relative_to(PACKAGE.parent).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _is_module(name: str) -> bool:
    parts = name.split(".")[1:]
    base = PACKAGE.joinpath(*parts)
    return base.with_suffix(".py").is_file() or (base / "__init__.py").is_file()


def _role(name: str) -> str | None:
    parts = name.split(".")
    return parts[1] if len(parts) > 1 and parts[1] in ROLES else None


def _sources(role: str) -> list[Path]:
    return sorted((PACKAGE / role).glob("*.py"))


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The import cycles of ``graph`` (module -> modules it imports), each as a path."""
    found: list[list[str]] = []
    state: dict[str, int] = {}  # 1: on the stack, 2: done
    stack: list[str] = []

    def visit(node: str) -> None:
        state[node] = 1
        stack.append(node)
        for nxt in sorted(graph.get(node, ())):
            if state.get(nxt) == 1:
                found.append([*stack[stack.index(nxt) :], nxt])
            elif nxt not in state:
                visit(nxt)
        stack.pop()
        state[node] = 2

    for node in sorted(graph):
        if node not in state:
            visit(node)
    return found


def _module_graph(role: str) -> dict[str, set[str]]:
    """Imports between the modules of one role (the package ``__init__`` left out: importing
    ``elasticflow.modeling.x`` runs it, but no module of the role imports it back)."""
    graph: dict[str, set[str]] = {}
    for path in _sources(role):
        if path.name == "__init__.py":
            continue
        me = _module_name(path)
        graph[me] = {
            name
            for _, name in _imports(path)
            if _is_module(name) and _role(name) == role and name != f"elasticflow.{role}"
        }
    return graph


@pytest.mark.parametrize("role", ROLES)
def test_imports_run_one_way(role: str) -> None:
    bad = []
    for path in _sources(role):
        for line, name in _imports(path):
            if not _is_module(name) or name in BASE:
                continue  # a name imported from a module (checked as that module), or the base
            target = _role(name)
            if target is None:
                bad.append(f"{path.name}:{line} imports {name}, which belongs to no layer")
            elif target != role and target not in ALLOWED[role]:
                bad.append(f"{path.name}:{line} ({role}) imports {name} ({target})")
    assert not bad, "\n".join(bad)


@pytest.mark.parametrize("role", ROLES)
def test_no_import_cycle_inside_a_role(role: str) -> None:
    cycles = _cycles(_module_graph(role))
    assert not cycles, "\n".join(" -> ".join(c) for c in cycles)


def test_the_cycle_check_finds_a_cycle() -> None:
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c", "a"]]
    assert _cycles({"a": {"b"}, "b": set()}) == []


def test_base_modules_import_no_role() -> None:
    for name in BASE_MODULES:
        for line, imported in _imports(PACKAGE / f"{name}.py"):
            if _is_module(imported):  # else a name imported from a module (checked as that)
                assert imported in BASE, f"{name}.py:{line} imports {imported}"


def test_the_checker_sees_lazy_imports_and_skips_type_checking(tmp_path: Path) -> None:
    """The static check is not vacuous: it finds lazy imports inside functions, and leaves out
    only what never runs."""
    f = tmp_path / "x.py"
    f.write_text(
        "from typing import TYPE_CHECKING\n"
        "if TYPE_CHECKING:\n    from elasticflow.benchmark import run\n"
        "def f():\n    from elasticflow.training import data\n    import elasticflow.deploy\n"
    )
    assert _imports(f) == [
        (5, "elasticflow.training"),
        (5, "elasticflow.training.data"),
        (6, "elasticflow.deploy"),
    ]
    assert _role("elasticflow.training.train") == "training"
    assert _is_module("elasticflow.training.train") and not _is_module("elasticflow.deploy.nope")


def test_top_level_holds_only_real_modules() -> None:
    """At most 8 modules beside the role subpackages, each with real content (no alias
    modules: a module that only re-exports another is a second place to land in)."""
    modules = sorted(PACKAGE.glob("*.py"))
    assert len(modules) <= MAX_TOP_LEVEL_MODULES, [p.name for p in modules]
    for path in modules:
        tree = ast.parse(path.read_text())
        defs = [
            n
            for n in tree.body
            if isinstance(n, (ast.FunctionDef, ast.ClassDef, ast.Assign, ast.AnnAssign))
        ]
        assert len(defs) >= 2, f"{path.name} defines nothing of its own"
    assert not (PACKAGE / "envs").exists()


def _long_functions(root: Path) -> list[str]:
    out = []
    for path in sorted(root.rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                n = (node.end_lineno or node.lineno) - node.lineno + 1
                if n > MAX_FUNCTION_LINES:
                    out.append(f"{path.relative_to(root.parent)}:{node.lineno} {node.name} ({n})")
    return out


def test_no_function_over_100_lines() -> None:
    long = _long_functions(PACKAGE)
    assert not long, "\n".join(long)


def test_the_length_check_sees_a_long_function(tmp_path: Path) -> None:
    pkg = tmp_path / "pkg"
    pkg.mkdir()
    body = "\n".join(f"    x{i} = {i}" for i in range(MAX_FUNCTION_LINES))
    (pkg / "m.py").write_text(f"def short():\n    pass\n\n\ndef long():\n{body}\n")
    assert _long_functions(pkg) == [f"pkg/m.py:5 long ({MAX_FUNCTION_LINES + 1})"]


def test_tests_mirror_the_package() -> None:
    """One test folder per role, and one for the Rust core."""
    for folder in (*ROLES, "core"):
        assert list((TESTS / folder).glob("test_*.py")), f"tests/{folder}/ has no tests"
    flat = {p.name for p in TESTS.glob("test_*.py")}
    assert flat <= {"test_layout.py", "test_readme.py", "test_wheel.py", "test_outputs.py",
                    "test_checks.py", "test_config.py"}, flat  # fmt: skip


def _fresh(code: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)


def test_deploy_loads_no_training_or_benchmark_code() -> None:
    code = """
import importlib, pkgutil, sys
import elasticflow.deploy as d
for m in pkgutil.iter_modules(d.__path__):
    importlib.import_module("elasticflow.deploy." + m.name)
from elasticflow import ExportedPolicy, Observation, RealtimeRunner, Robot
print("deploy modules:", sorted(n for n in sys.modules if n.startswith("elasticflow.deploy.")))
bad = [n for n in sys.modules
       if n.startswith(("elasticflow.training", "elasticflow.benchmark"))
       or n.split(".")[0] in ("h5py", "metaworld", "mujoco", "gymnasium")]
print("loaded:", bad)
"""
    out = _fresh(code)
    assert out.returncode == 0, out.stderr[-3000:]
    assert "elasticflow.deploy.runner" in out.stdout and "elasticflow.deploy.export" in out.stdout
    assert "loaded: []" in out.stdout, out.stdout


def test_modeling_loads_no_other_role() -> None:
    code = """
import importlib, pkgutil, sys
import elasticflow.modeling as m
for mod in pkgutil.iter_modules(m.__path__):
    importlib.import_module("elasticflow.modeling." + mod.name)
roles = ("elasticflow.training", "elasticflow.deploy", "elasticflow.benchmark")
print("loaded:", [n for n in sys.modules if n.startswith(roles)])
"""
    out = _fresh(code)
    assert out.returncode == 0, out.stderr[-3000:]
    assert "loaded: []" in out.stdout, out.stdout


@pytest.mark.parametrize("command", sorted(COMMANDS))
def test_every_command_resolves(command: str) -> None:
    module = importlib.import_module(COMMANDS[command][0])
    assert callable(module.main)
    assert _role(module.__name__) is not None, "commands live in the role subpackages"


@pytest.mark.parametrize("role", ROLES)
def test_every_module_says_what_it_owns(role: str) -> None:
    init = importlib.import_module(f"elasticflow.{role}")
    assert init.__doc__ and "import" in init.__doc__, f"{role}/__init__.py: what may it import?"
    for path in _sources(role):
        doc = ast.get_docstring(ast.parse(path.read_text()))
        assert doc and len(doc) > 40, f"{role}/{path.name} has no module docstring"


def test_design_document_is_in_the_repository() -> None:
    """Code cites ``docs/design.md section N``; the document exists and has those sections."""
    root = PACKAGE.parents[1]
    design = root / "docs" / "design.md"
    assert design.is_file()
    headings = [line for line in design.read_text().splitlines() if line.startswith("## ")]
    cited: set[str] = set()
    for path in [*PACKAGE.rglob("*.py"), *(root / "crates").rglob("*.rs")]:
        cited |= set(re.findall(r"docs/design\.md\s+sections?\s+(\d+)", path.read_text()))
    assert len(cited) >= 5, cited
    for n in sorted(cited):
        assert any(h.startswith(f"## {n}.") for h in headings), f"section {n} is cited, not there"
