"""Shared fixtures: small demonstration files in the robomimic / LIBERO HDF5 layout, and the
in-process CLI runner and file snapshots of the bad-input tests (``tests/*/test_bad_input.py``)."""

from __future__ import annotations

import os
import subprocess
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import pytest

try:  # tiny models run fastest single-threaded, and parallel test processes don't oversubscribe
    import torch

    torch.set_num_threads(1)
except ImportError:  # pragma: no cover - torch is part of the test extra
    pass


@pytest.fixture(scope="session", autouse=True)
def _native_trust_list(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Path]:
    """The tests' own trust list of compiled native libraries
    (:mod:`elasticflow.deploy.native_code`), so no test writes to the user's config folder;
    subprocesses inherit it."""
    path = tmp_path_factory.mktemp("trust") / "trusted-native-libraries.txt"
    old = os.environ.get("ELASTICFLOW_TRUSTED_NATIVE")
    os.environ["ELASTICFLOW_TRUSTED_NATIVE"] = str(path)
    yield path
    if old is None:
        os.environ.pop("ELASTICFLOW_TRUSTED_NATIVE", None)
    else:
        os.environ["ELASTICFLOW_TRUSTED_NATIVE"] = old


TASKS = {
    "reach the red button": 0.6,
    "push the block to the left": -0.4,
    "open the drawer slowly": 0.1,
}


def write_demo_file(
    path: Path, demos_per_task: int = 3, length: int = 60, hz: float = 20.0, seed: int = 0
) -> Path:
    """Writes ``data/demo_<i>/{actions, obs/state, obs/goal}`` with a per-demo instruction and
    ``data.attrs["control_hz"]``: each task's actions are a smooth task-specific curve."""
    import h5py

    rng = np.random.default_rng(seed)
    with h5py.File(path, "w") as f:
        data = f.create_group("data")
        data.attrs["control_hz"] = hz
        i = 0
        for instruction, offset in TASKS.items():
            for _ in range(demos_per_task):
                t = np.arange(length) / hz
                phase = rng.uniform(0, 0.3)
                actions = np.stack(
                    [np.sin(2 * t + phase) + offset, np.cos(1.5 * t) * offset, 0.2 * t - offset],
                    axis=1,
                ).astype(np.float32)
                g = data.create_group(f"demo_{i}")
                g.attrs["instruction"] = instruction
                g.attrs["num_samples"] = length
                g.create_dataset("actions", data=actions)
                state = np.concatenate([actions * 0.5, rng.normal(0, 0.1, (length, 1))], axis=1)
                g.create_dataset("obs/state", data=state.astype(np.float32))
                g.create_dataset("obs/goal", data=np.full((length, 1), offset, np.float32))
                i += 1
        data.attrs["total"] = i * length
    return path


@pytest.fixture
def demo_file(tmp_path: Path) -> Path:
    """Three tasks x three demos, 3-D actions, 5-D state (obs/goal + obs/state), 20 Hz."""
    return write_demo_file(tmp_path / "demos.hdf5")


def _run_cli(args: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str]:
    """``elasticflow ARGS`` in this process: (exit code, stderr). argparse exits via SystemExit;
    any other exception fails the test (it would be a traceback for the user)."""
    from elasticflow.cli import main as cli_main

    try:
        code = cli_main(args)
    except SystemExit as e:
        code = int(e.code or 0)
    err = capsys.readouterr().err
    assert "Traceback" not in err, err
    return code, err


def _tree_bytes(path: Path) -> dict[str, bytes]:
    """Every file under ``path`` (or the file itself) -> its bytes: to show nothing changed."""
    if path.is_file():
        return {"": path.read_bytes()}
    return {str(p.relative_to(path)): p.read_bytes() for p in sorted(path.rglob("*"))
            if p.is_file()}  # fmt: skip


@pytest.fixture
def run_cli() -> Callable[[list[str], pytest.CaptureFixture[str]], tuple[int, str]]:
    """``run_cli(args, capsys) -> (exit code, stderr)``: ``elasticflow ARGS`` in this process,
    failing the test on a traceback."""
    return _run_cli


@pytest.fixture
def tree_bytes() -> Callable[[Path], dict[str, bytes]]:
    """``tree_bytes(path) -> {relative path: bytes}`` of a file or a directory tree."""
    return _tree_bytes


@pytest.fixture
def full_disk(tmp_path: Path) -> Iterator[Path]:
    """A real 2 MB file system (tmpfs) that a test can fill: writes past its size fail with
    ENOSPC, as on a full disk. Mounting needs root (CAP_SYS_ADMIN); elsewhere the test skips."""
    mnt = tmp_path / "full"
    mnt.mkdir()
    try:
        r = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=2m", "tmpfs", str(mnt)],
                           capture_output=True, text=True, timeout=30)  # fmt: skip
    except (OSError, subprocess.TimeoutExpired) as e:
        pytest.skip(f"cannot mount a tmpfs: {e}")
    if r.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs (needs root): {r.stderr.strip()}")
    try:
        yield mnt
    finally:
        subprocess.run(["umount", "-l", str(mnt)], capture_output=True, timeout=30)


def _fill_disk(folder: Path, leave: int = 0) -> Path:
    """Fills the file system of ``folder`` (a :func:`full_disk`) with one file, then frees
    ``leave`` bytes of it; returns the filler."""
    filler = folder / "filler"
    fd = os.open(filler, os.O_WRONLY | os.O_CREAT, 0o600)
    try:
        while True:
            os.write(fd, bytes(1 << 16))
    except OSError:
        pass
    finally:
        os.close(fd)
    os.truncate(filler, max(0, filler.stat().st_size - leave))
    return filler


@pytest.fixture
def fill_disk() -> Callable[..., Path]:
    """``fill_disk(folder, leave=0) -> filler``: fills the file system of ``folder`` (a
    :func:`full_disk`) but ``leave`` bytes."""
    return _fill_disk
