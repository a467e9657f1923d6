"""The package layout by role: imports run one way, and the old module names keep working.

Layers, bottom to top (each may import the ones below it, never the ones beside or above):

- base: ``elasticflow._core`` (Rust), ``elasticflow.config``, ``elasticflow.user_input``;
- ``elasticflow.modeling``: networks, objectives, encoders, embeddings, checkpoints;
- ``elasticflow.training`` and ``elasticflow.deploy``, side by side (neither imports the other);
- ``elasticflow.benchmark``: Meta-World, evaluation, ``elasticflow run``; may import everything.
"""

from __future__ import annotations

import ast
import importlib
import json
import subprocess
import sys
from pathlib import Path

import pytest

import elasticflow
from elasticflow._moved import MOVED
from elasticflow.cli import COMMANDS

PACKAGE = Path(elasticflow.__file__).resolve().parent
BASE = {"elasticflow", "elasticflow._core", "elasticflow.config", "elasticflow.user_input"}
ROLES = ("modeling", "training", "deploy", "benchmark")
#: role -> the roles whose modules it may import (besides the base and itself)
ALLOWED: dict[str, set[str]] = {
    "modeling": set(),
    "training": {"modeling"},
    "deploy": {"modeling"},
    "benchmark": {"modeling", "training", "deploy"},
}


def _imports(path: Path) -> list[tuple[int, str]]:
    """Every ``elasticflow`` module a file imports, lazy imports inside functions included."""
    found: list[tuple[int, str]] = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            found += [(node.lineno, a.name) for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            found.append((node.lineno, node.module))
            # `from elasticflow.deploy import export` imports the module elasticflow.deploy.export
            found += [(node.lineno, f"{node.module}.{a.name}") for a in node.names]
    return [(n, m) for n, m in found if m == "elasticflow" or m.startswith("elasticflow.")]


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


@pytest.mark.parametrize("role", ROLES)
def test_imports_run_one_way(role: str) -> None:
    bad = []
    for path in _sources(role):
        for line, name in _imports(path):
            if not _is_module(name) or name in BASE:
                continue  # a name imported from a module (checked as that module), or the base
            if name in MOVED or name == "elasticflow.envs":
                bad.append(f"{path.name}:{line} imports {name}, the old alias of {MOVED.get(name)}")
                continue
            target = _role(name)
            if target is None:
                bad.append(f"{path.name}:{line} imports {name}, which belongs to no layer")
            elif target != role and target not in ALLOWED[role]:
                bad.append(f"{path.name}:{line} ({role}) imports {name} ({target})")
    assert not bad, "\n".join(bad)


def test_base_modules_import_no_role() -> None:
    for name in ("config", "user_input", "cli", "__init__"):
        for line, imported in _imports(PACKAGE / f"{name}.py"):
            if name in ("cli", "__init__"):
                continue  # they name the commands' and the lazy classes' modules as strings
            assert imported in BASE, f"{name}.py:{line} imports {imported}"


def test_the_checker_sees_a_bad_import(tmp_path: Path) -> None:
    """The static check is not vacuous: it finds lazy imports inside functions."""
    f = tmp_path / "x.py"
    f.write_text(
        "def f():\n    from elasticflow.training import data\n    import elasticflow.deploy\n"
    )
    assert _imports(f) == [
        (2, "elasticflow.training"),
        (2, "elasticflow.training.data"),
        (3, "elasticflow.deploy"),
    ]
    assert _role("elasticflow.training.data") == "training"
    assert _is_module("elasticflow.training.data") and not _is_module("elasticflow.deploy.nope")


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
old = ("elasticflow.data", "elasticflow.train", "elasticflow.demos", "elasticflow.evaluate")
bad = [n for n in sys.modules
       if n.startswith(("elasticflow.training", "elasticflow.benchmark", "elasticflow.envs"))
       or n in old or n.split(".")[0] in ("h5py", "metaworld", "mujoco", "gymnasium")]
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


@pytest.mark.parametrize("old", sorted(MOVED))
def test_old_module_names_are_the_new_modules(old: str) -> None:
    old_mod = importlib.import_module(old)
    new_mod = importlib.import_module(MOVED[old])
    if old == "elasticflow.runner":
        # split in two: the runner, and `elasticflow run` (loaded on first use of `main`)
        from elasticflow.benchmark import run

        assert old_mod.RealtimeRunner is new_mod.RealtimeRunner
        assert old_mod.Histogram is new_mod.Histogram  # private names too
        assert old_mod.main is run.main
        return
    assert old_mod is new_mod


def test_old_module_names_keep_their_public_names() -> None:
    """Every public top-level name each old module defined before the split (commit 378fa67,
    ``tests/data/old_public_names.json``: its functions, classes and constants) is still there."""
    table = json.loads((Path(__file__).parent / "data" / "old_public_names.json").read_text())
    assert set(table) == set(MOVED)
    missing = {
        old: [n for n in names if not hasattr(importlib.import_module(old), n)]
        for old, names in table.items()
    }
    assert not any(missing.values()), {k: v for k, v in missing.items() if v}


def test_every_old_module_has_an_alias() -> None:
    """Each top-level module left at an old path is a listed alias (nothing is orphaned)."""
    current = {"__init__", "_moved", "cli", "config", "user_input"}
    left = {p.stem for p in PACKAGE.glob("*.py")} - current
    assert {f"elasticflow.{n}" for n in left} == {n for n in MOVED if n.count(".") == 1}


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
