"""The shipped type stubs describe the built extension module exactly (mypy stubtest)."""

import subprocess
import sys
from pathlib import Path

import pytest

import elasticflow
import elasticflow._core as core

PKG = Path(elasticflow.__file__).parent


@pytest.mark.slow
def test_stubs_match_the_built_module() -> None:
    r = subprocess.run(
        [sys.executable, "-m", "mypy.stubtest", "elasticflow._core"],
        capture_output=True,
        text=True,
    )
    assert r.returncode == 0, r.stdout + r.stderr


def test_package_ships_stubs_and_py_typed() -> None:
    assert (PKG / "_core.pyi").is_file()
    assert (PKG / "py.typed").is_file()


def test_public_names_are_re_exported() -> None:
    for name in core.__all__:
        assert getattr(elasticflow, name) is getattr(core, name)
