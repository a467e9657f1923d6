"""The wheel a deploy script installs: the Rust extension, the runner and the default policy
(exported, and as the checkpoint `--model default` loads) inside the package, usable from
outside the source checkout; the other shipped models stay in the repository's ``models/``,
so the wheel stays under 60 MB. ``maturin`` is in the ``test`` extra: these run in CI."""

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
    # the `test` extra brings maturin: a missing one is a broken setup, never a skip
    assert found is not None, "maturin is not installed (pip install -e '.[test]')"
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


#: PyPI refuses files over 100 MB; the wheel keeps room for a model more (issue 37).
MAX_WHEEL_MB = 60


def test_wheel_carries_the_default_policy_and_stays_small(wheel: Path) -> None:
    from elasticflow.shipped import IN_WHEEL, SHIPPED

    names = zipfile.ZipFile(wheel).namelist()
    assert set(IN_WHEEL) <= set(SHIPPED) and "elasticflow-mt50" in IN_WHEEL
    # the wheel's policies, exported and as the checkpoint `--model NAME` loads in eval
    for model in SHIPPED:
        files = [f"{model}.pt2", f"{model}/config.json", f"{model}/model.safetensors"]
        for name in files:
            member = f"elasticflow/models/{name}"
            if model not in IN_WHEEL:  # in the repository's models/ only
                assert member not in names, member
                continue
            assert member in names, member
            size = (ROOT / "models" / name).stat().st_size
            assert zipfile.ZipFile(wheel).getinfo(member).file_size == size
    mb = wheel.stat().st_size / 1e6
    assert mb <= MAX_WHEEL_MB, f"the wheel is {mb:.1f} MB (at most {MAX_WHEEL_MB})"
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
from elasticflow.deploy.exported import ModelFileError
try:  # a shipped name the wheel does not carry: one line saying where it is
    ExportedPolicy("elasticflow-multimodal")
    raise SystemExit("the wheel carries elasticflow-multimodal")
except ModelFileError as e:
    assert "not in the wheel" in str(e) and "models/elasticflow-multimodal.pt2" in str(e), e
print("ok", plan.knots.shape, RealtimeRunner.__name__, type(loaded.network).__name__)
"""
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         cwd=tmp_path, timeout=600)  # fmt: skip
    assert run.returncode == 0, run.stderr[-3000:]
    assert "ok (16, 4) RealtimeRunner MLPPolicy" in run.stdout
