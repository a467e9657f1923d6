"""The wheel a deploy script installs: the Rust extension, the runner and the shipped policy
(exported, and as the checkpoint `--model default` loads) inside the package, usable from
outside the source checkout."""

from __future__ import annotations

import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

pytestmark = [pytest.mark.slow]

ROOT = Path(__file__).resolve().parents[1]


def _maturin() -> str:
    exe = Path(sys.executable).with_name("maturin")
    if exe.is_file():
        return str(exe)
    found = shutil.which("maturin")
    if found is None:
        pytest.skip("maturin is not installed")
    return found


@pytest.fixture(scope="module")
def wheel(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("wheel")
    # --release reuses the build of the editable install (same profile), so this is quick.
    p = subprocess.run([_maturin(), "build", "--release", "--out", str(out), "--quiet"],
                       cwd=ROOT, capture_output=True, text=True, timeout=1800)  # fmt: skip
    assert p.returncode == 0, p.stderr[-3000:]
    (whl,) = out.glob("elasticflow-*.whl")
    return whl


def test_wheel_carries_the_shipped_policies(wheel: Path) -> None:
    from elasticflow.shipped import SHIPPED

    names = zipfile.ZipFile(wheel).namelist()
    # every shipped policy, exported and as the checkpoint `--model NAME` loads in eval
    for model in SHIPPED:
        files = [f"{model}.pt2", f"{model}/config.json", f"{model}/model.safetensors"]
        for name in files:
            member = f"elasticflow/models/{name}"
            assert member in names, member
            size = (ROOT / "models" / name).stat().st_size
            assert zipfile.ZipFile(wheel).getinfo(member).file_size == size
    assert any(n.startswith("elasticflow/_core") and n.endswith(".so") for n in names)
    for package in ("modeling", "training", "deploy", "benchmark"):
        assert f"elasticflow/{package}/__init__.py" in names
    for module in (
        "deploy/runner",
        "deploy/planner",
        "deploy/tick_loop",
        "deploy/exported",
        "deploy/robot",
        "benchmark/metaworld",
        "modeling/loading",
        "shipped",
    ):
        assert f"elasticflow/{module}.py" in names
    assert "elasticflow/benchmark/instructions.json" in names


def test_installed_wheel_runs_the_default_policy(wheel: Path, tmp_path: Path) -> None:
    target = tmp_path / "site"
    p = subprocess.run([sys.executable, "-m", "pip", "install", "--no-deps", "--quiet",
                        "--target", str(target), str(wheel)],
                       capture_output=True, text=True, timeout=600)  # fmt: skip
    assert p.returncode == 0, p.stderr[-3000:]
    code = f"""
import sys
sys.path.insert(0, {str(target)!r})
import elasticflow
from elasticflow import RealtimeRunner
from elasticflow.deploy.exported import DEFAULT_EXPORTED_MODEL, ExportedPolicy
assert elasticflow.__file__.startswith({str(target)!r}), elasticflow.__file__
assert str(DEFAULT_EXPORTED_MODEL).startswith({str(target)!r}), DEFAULT_EXPORTED_MODEL
plan = ExportedPolicy("default").plan([0.0] * 39, "open the drawer")
from elasticflow.modeling.loading import DEFAULT_MODEL, load_policy
assert str(DEFAULT_MODEL).startswith({str(target)!r}), DEFAULT_MODEL
loaded = load_policy("default")  # what `elasticflow eval --model default` loads
assert str(loaded.path).startswith({str(target)!r}), loaded.path
print("ok", plan.knots.shape, RealtimeRunner.__name__, type(loaded.network).__name__)
"""
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         cwd=tmp_path, timeout=600)  # fmt: skip
    assert run.returncode == 0, run.stderr[-3000:]
    assert "ok (16, 4) RealtimeRunner MLPPolicy" in run.stdout
