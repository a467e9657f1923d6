"""Demonstration files checked at open (issue 24): shapes, dtypes, finiteness, magnitudes and
lengths, every error naming the file, the demo and the key; and ``elasticflow data metaworld``
on a full disk (one line, nothing left behind, a user's ``OUT.tmp`` untouched)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import h5py
import numpy as np
import pytest

from elasticflow.training.demo_file import MAX_ABS_VALUE, DemoDataset

RunCli = Callable[..., tuple[int, str]]


def _set(key: str, value: object) -> Callable[[h5py.File], None]:
    """Replaces dataset ``data/demo_1/KEY`` (or attribute ``KEY`` after ``@``) by ``value``."""

    def damage(f: h5py.File) -> None:
        g = f["data/demo_1"]
        if key.startswith("@"):
            g.attrs[key[1:]] = value
            return
        del g[key]
        g[key] = value

    return damage


def _scale(key: str, value: float) -> Callable[[h5py.File], None]:
    def damage(f: h5py.File) -> None:
        ds = f["data/demo_1"][key]
        x = ds[()]
        x[7, 0] = value
        ds[...] = x

    return damage


def _data_attr(value: object) -> Callable[[h5py.File], None]:
    def damage(f: h5py.File) -> None:
        f["data"].attrs["control_hz"] = value

    return damage


L = 60
CASES = [
    (_scale("actions", 1e30), "demo demo_1: actions has a value of magnitude 1e+30 at step 7"),
    (_scale("actions", float("nan")), "demo demo_1: actions contains NaN/inf, first at step 7"),
    (_scale("actions", float("-inf")), "demo demo_1: actions contains NaN/inf"),
    (_scale("actions", 2 * MAX_ABS_VALUE), "actions has a value of magnitude 2e+06"),
    (_scale("obs/state", 1e30), "demo demo_1: state obs/state has a value of magnitude 1e+30"),
    (_scale("obs/state", float("nan")), "demo demo_1: state obs/state contains NaN/inf"),
    (_set("actions", np.full((L, 3), 1e39)), "actions has a value of magnitude 1e+39"),
    (_set("actions", np.ones((L, 3), np.complex64)), "actions must be a real [L, D] array"),
    (_set("actions", np.ones((L, 3), bool)), "actions must be a real [L, D] array"),
    (_set("actions", np.ones((L, 0), np.float32)), "actions must be a real [L, D] array"),
    (_set("actions", np.ones(L, np.float32)), "actions must be a real [L, D] array"),
    (_set("obs/state", np.ones((L, 4), np.complex64)), "demo demo_1: obs/state is not low-dim"),
    (_set("obs/goal", np.float32(1)), "demo demo_1: obs/goal is a scalar"),
    (_set("obs/goal", np.ones((L - 1, 1), np.float32)), "obs/goal has 59 steps but actions"),
    (_set("@num_samples", "many"), "demo demo_1: attrs['num_samples'] must be a whole number"),
    (_set("@num_samples", np.arange(3)), "attrs['num_samples'] must be a whole number"),
    (_set("@num_samples", L + 1), "attrs['num_samples'] = 61 but actions has 60 rows"),
    (_data_attr("fast"), "data.attrs['control_hz'] must be a number"),
    (_data_attr(np.arange(2.0)), "data.attrs['control_hz'] must be a number"),
    (_data_attr(1e300), "control rate 1e+300 Hz"),
]


@pytest.mark.parametrize(("damage", "needle"), CASES)
def test_bad_demo_is_refused_naming_the_demo_and_key(
    damage: Callable[[h5py.File], None], needle: str, demo_file: Path
) -> None:
    with h5py.File(demo_file, "r+") as f:
        damage(f)
    with pytest.raises(ValueError) as e:
        DemoDataset(demo_file, state_keys=["goal", "state"])
    assert needle in str(e.value) and str(demo_file) in str(e.value), e.value
    assert "\n" not in str(e.value)


def test_huge_actions_through_train_are_one_line(
    demo_file: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str], run_cli: RunCli
) -> None:
    with h5py.File(demo_file, "r+") as f:
        _scale("actions", 1e30)(f)
    out = tmp_path / "run"
    code, err = run_cli(["train", "--config", "tiny", "model.action_dim=3", "model.state_dim=5",
                         f"train.data=[{demo_file}]", f"train.out_dir={out}"], capsys)  # fmt: skip
    assert code == 2 and "demo demo_1: actions has a value of magnitude 1e+30" in err, err
    assert len(err.strip().splitlines()) == 1 and not out.exists()


def test_in_bounds_values_still_load(demo_file: Path) -> None:
    with h5py.File(demo_file, "r+") as f:
        _scale("actions", 0.5 * MAX_ABS_VALUE)(f)
        _set("actions", f["data/demo_2/actions"][()].astype(np.float64))(f)
    ds = DemoDataset(demo_file)
    assert ds.action_dim == 3 and ds.state_dim == 5 and len(ds) == 9


def _metaworld_args(out: Path) -> list[str]:
    return ["data", "metaworld", "--tasks", "reach-v3", "--episodes-per-task", "1",
            "--workers", "1", "--max-tries", "1", "--out", str(out)]  # fmt: skip


@pytest.mark.slow
def test_data_metaworld_on_a_full_disk_is_one_line_and_leaves_nothing(
    full_disk: Path, capsys: pytest.CaptureFixture[str], run_cli: RunCli
) -> None:
    pytest.importorskip("metaworld")
    with open(full_disk / "fill", "wb") as f:  # leave a few kB: the file needs ~50 kB
        try:
            f.write(b"\0" * ((2 << 20) - 8192))
        except OSError:
            pass
    (full_disk / "demos.hdf5.tmp").write_bytes(b"mine")
    out = full_disk / "demos.hdf5"
    code, err = run_cli(_metaworld_args(out), capsys)
    assert code == 2 and "--out" in err and "no space left on device" in err, err
    lines = [ln for ln in err.replace("\r", "\n").splitlines() if ln.strip()]
    assert [ln for ln in lines if not ln.startswith("tasks:")] == [lines[-1]], err
    assert "Traceback" not in err
    assert sorted(p.name for p in full_disk.iterdir()) == ["demos.hdf5.tmp", "fill"]
    assert (full_disk / "demos.hdf5.tmp").read_bytes() == b"mine"


@pytest.mark.slow
def test_data_metaworld_writes_a_file_that_loads(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], run_cli: RunCli
) -> None:
    pytest.importorskip("metaworld")
    out = tmp_path / "demos.hdf5"
    (tmp_path / "demos.hdf5.tmp").write_bytes(b"mine")
    code, err = run_cli(_metaworld_args(out), capsys)
    assert code == 0, err
    assert DemoDataset(out).state_dim == 39
    assert (tmp_path / "demos.hdf5.tmp").read_bytes() == b"mine"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["demos.hdf5", "demos.hdf5.tmp"]


@pytest.mark.slow
def test_data_metaworld_ctrl_c_is_one_line_from_every_process(tmp_path: Path) -> None:
    """SIGINT to the whole process group, as a terminal's Ctrl-C: the pool workers leave it to
    the parent, which exits 130 with one line; no traceback, no output file."""
    pytest.importorskip("metaworld")
    out = tmp_path / "demos.hdf5"
    args = ["data", "metaworld", "--tasks", "mt10", "--episodes-per-task", "50", "--workers",
            "2", "--out", str(out)]  # fmt: skip
    proc = subprocess.Popen(
        [sys.executable, "-m", "elasticflow.cli", *args], stdout=subprocess.PIPE,
        stderr=subprocess.PIPE, text=True, start_new_session=True,
        env=dict(os.environ, PYTHONWARNINGS="ignore"),
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )  # fmt: skip
    try:
        time.sleep(8)  # imports, and the workers are collecting
        assert proc.poll() is None, proc.communicate()
        os.killpg(proc.pid, signal.SIGINT)
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    assert proc.returncode == 130, err
    lines = [ln for ln in err.replace("\r", "\n").splitlines() if ln.strip()]
    assert "Traceback" not in err
    assert [ln for ln in lines if not ln.startswith("tasks:")] == [lines[-1]], err
    assert "interrupted (Ctrl-C)" in lines[-1]
    assert list(tmp_path.iterdir()) == []
