"""Bad input to the benchmark commands (``elasticflow eval``, ``data``, ``run`` on MuJoCo)
never crashes, hangs, overwrites data or shows a traceback.

CLI cases assert exit code 2, a message naming the argument or file and no traceback; data-loss
cases assert that what was there is byte-for-byte unchanged.
"""

from __future__ import annotations

import os
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import pytest

from elasticflow.deploy.exported import DEFAULT_EXPORTED_MODEL

ROOT = Path(__file__).resolve().parents[2]
SHIPPED = ROOT / "models" / "elasticflow-mt50"


# ---------------------------------------------------------------------------------------------
# Commands: exit 2, the argument named, no traceback, nothing run
# ---------------------------------------------------------------------------------------------
EVAL = [
    (["--guidance-scale", "0"], "--guidance-scale"),
    (["--guidance-scale", "-3"], "--guidance-scale"),
    (["--guidance-scale", "inf"], "--guidance-scale"),
    (["--guidance-scale", "nan"], "--guidance-scale"),
    (["--latency-calls", "0"], "--latency-calls"),
    (["--nfe", "0"], "--nfe"),
    (["--nfe", "1000000000"], "--nfe"),
    (["--episodes", "0"], "--episodes"),
    (["--horizon", "nan"], "--horizon"),
    (["--replan-every", "0"], "--replan-every"),
    (["--latency", "1e300"], "--latency"),
    (["--instruction", " "], "--instruction: empty instruction"),
    (["--instruction", "\u200b"], "--instruction: empty instruction"),
]


@pytest.mark.parametrize(("args", "needle"), EVAL)
def test_eval_bad_arguments(
    args: list[str],
    needle: str,
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    run_cli: Callable[..., tuple[int, str]],
) -> None:
    out = tmp_path / "r.json"
    code, err = run_cli(["eval", "--model", "expert", "--tasks", "reach-v3", *args, "--json",
                         str(out)], capsys)  # fmt: skip
    assert code == 2 and needle in err, err
    assert not out.exists()


def test_eval_checks_its_outputs_before_any_episode(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], run_cli: Callable[..., tuple[int, str]]
) -> None:
    for json_path, needle in [("/proc/x.json", "--json"), (str(tmp_path), "directory"),
                              ("/dev/full", "not a regular file")]:  # fmt: skip
        code, err = run_cli(["eval", "--model", "expert", "--tasks", "reach-v3", "--episodes",
                             "1", "--json", json_path], capsys)  # fmt: skip
        assert code == 2 and needle in err, err
        assert "episode" not in capsys.readouterr().out
    same = tmp_path / "x.json"
    code, err = run_cli(["eval", "--model", "expert", "--tasks", "reach-v3", "--json", str(same),
                         "--plot", str(same)], capsys)  # fmt: skip
    assert code == 2 and "--plot" in err and not same.exists()


RUN = [
    (["--guidance-scale", "0"], "--guidance-scale"),
    (["--guidance-scale", "inf"], "--guidance-scale"),
    (["--seconds", "nan"], "--seconds"),
    (["--seconds", "1e12"], "--seconds"),
    (["--control-hz", "0"], "--control-hz"),
    (["--replan-every", "0"], "--replan-every"),
    (["--inference-timeout-ms", "0"], "--inference-timeout-ms"),
    (["--json", "/dev/full"], "--json"),
    (["--log", "/proc/x.mcap"], "--log"),
]


@pytest.mark.parametrize(("args", "needle"), RUN)
def test_run_bad_arguments(
    args: list[str],
    needle: str,
    capsys: pytest.CaptureFixture[str],
    run_cli: Callable[..., tuple[int, str]],
) -> None:
    code, err = run_cli(["run", "--task", "reach-v3", *args], capsys)
    assert code == 2 and needle in err, err


def test_outputs_never_overwrite_the_shipped_model(
    capsys: pytest.CaptureFixture[str], run_cli: Callable[..., tuple[int, str]]
) -> None:
    exported = Path(DEFAULT_EXPORTED_MODEL)
    before = exported.read_bytes()
    code, err = run_cli(["run", "--task", "reach-v3", "--json", str(exported)], capsys)
    assert code == 2 and "input" in err
    code, err = run_cli(["eval", "--model", "default", "--json", str(SHIPPED / "config.json")],
                        capsys)  # fmt: skip
    assert code == 2 and "inside" in err
    assert exported.read_bytes() == before


def test_run_report_never_overwrites_its_log(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], run_cli: Callable[..., tuple[int, str]]
) -> None:
    same = tmp_path / "x.mcap"
    same.write_bytes(b"earlier run")
    code, err = run_cli(["run", "--task", "reach-v3", "--log", str(same), "--json", str(same)],
                        capsys)  # fmt: skip
    assert code == 2 and "--json" in err
    assert same.read_bytes() == b"earlier run"


DATA = [
    (["--expert-noise", "inf"], "--expert-noise"),
    (["--expert-noise", "nan"], "--expert-noise"),
    (["--expert-noise", "-1"], "--expert-noise"),
    (["--episodes-per-task", "0"], "--episodes-per-task"),
    (["--workers", "-1"], "--workers"),
]


@pytest.mark.parametrize(("args", "needle"), DATA)
def test_data_bad_arguments(
    args: list[str],
    needle: str,
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    run_cli: Callable[..., tuple[int, str]],
) -> None:
    out = tmp_path / "d.hdf5"
    code, err = run_cli(["data", "metaworld", "--tasks", "reach-v3", *args, "--out", str(out)],
                        capsys)  # fmt: skip
    assert code == 2 and needle in err, err
    assert not out.exists()


def test_data_never_replaces_an_existing_file_unasked(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], run_cli: Callable[..., tuple[int, str]]
) -> None:
    out = tmp_path / "d.hdf5"
    out.write_bytes(b"my demonstrations")
    code, err = run_cli(["data", "metaworld", "--tasks", "reach-v3", "--out", str(out)], capsys)
    assert code == 2 and "--overwrite" in err
    assert out.read_bytes() == b"my demonstrations"
    code, err = run_cli(["data", "metaworld", "--tasks", "reach-v3", "--out", str(tmp_path)],
                        capsys)  # fmt: skip
    assert code == 2 and "directory" in err
    code, err = run_cli(["data", "metaworld", "--tasks", "reach-v3", "--out", str(out),
                         "--overwrite"], capsys)  # fmt: skip
    assert code == 2 and "not an ElasticFlow output" in err  # not ours: never replaced
    assert out.read_bytes() == b"my demonstrations"


@pytest.mark.mujoco
def test_eval_replaces_its_own_report_only_with_overwrite(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], run_cli: Callable[..., tuple[int, str]]
) -> None:
    report, plot = tmp_path / "eval.json", tmp_path / "eval.png"
    args = ["eval", "--model", "expert", "--tasks", "reach-v3", "--episodes", "1",
            "--json", str(report), "--plot", str(plot)]  # fmt: skip
    assert run_cli(args, capsys)[0] == 0
    first = report.read_bytes()
    assert first.startswith(b'{\n "written_by": "elasticflow eval"')
    code, err = run_cli(args, capsys)
    assert code == 2 and "exists; pass --overwrite" in err and report.read_bytes() == first
    assert run_cli([*args, "--overwrite"], capsys)[0] == 0  # its own report and plot
    mine = tmp_path / "mine.json"
    mine.write_text('{"my": "numbers"}')
    code, err = run_cli([*args[:-4], "--json", str(mine), "--overwrite"], capsys)
    assert code == 2 and "not an ElasticFlow output" in err
    assert mine.read_text() == '{"my": "numbers"}'


@pytest.mark.slow
@pytest.mark.mujoco
def test_data_images_choose_an_offscreen_backend(tmp_path: Path) -> None:
    """Without MUJOCO_GL the command picks a working off-screen backend itself."""
    env = {k: v for k, v in os.environ.items() if k != "MUJOCO_GL"}
    out = tmp_path / "img.hdf5"
    r = subprocess.run(
        [sys.executable, "-m", "elasticflow.cli", "data", "metaworld", "--tasks", "reach-v3",
         "--episodes-per-task", "1", "--images", "--image-size", "16", "--workers", "1",
         "--out", str(out)],
        capture_output=True, text=True, env=env, timeout=600,
    )  # fmt: skip
    assert r.returncode == 0, r.stderr[-3000:]
    import h5py  # type: ignore[import-untyped]

    with h5py.File(out) as f:
        assert f["data/demo_0/obs/corner3_image"].shape[1:] == (16, 16, 3)
    bad = dict(env, MUJOCO_GL="no-such-backend")
    r = subprocess.run(
        [sys.executable, "-m", "elasticflow.cli", "data", "metaworld", "--tasks", "reach-v3",
         "--episodes-per-task", "1", "--images", "--out", str(tmp_path / "no.hdf5")],
        capture_output=True, text=True, env=bad, timeout=600,
    )  # fmt: skip
    assert r.returncode == 2, r.stderr[-3000:]
    assert "no-such-backend" in r.stderr and "Traceback" not in r.stderr


@pytest.mark.mujoco
def test_a_simulator_out_of_memory_is_one_line_naming_what_to_lower() -> None:
    """MuJoCo's own allocation failure (a scene that asks for 4 TB of arena, as 1,000 lockstep
    LIBERO scenes on a small machine do) becomes one error that names --lockstep and
    --workers; any other error of an environment passes through unchanged."""
    import mujoco

    from elasticflow.benchmark.evaluate import OutOfMemoryError, _make_env

    huge = (
        '<mujoco><size memory="4000G"/><worldbody><body><freejoint/><geom size="0.1"/>'
        "</body></worldbody></mujoco>"
    )

    class Scenes:  # builds a real MuJoCo scene: the failure is the simulator's own
        def make_env(self, task: str, camera: object) -> object:
            return mujoco.MjData(mujoco.MjModel.from_xml_string(huge))

    class Broken:
        def make_env(self, task: str, camera: object) -> object:
            raise ValueError("task: no such task")

    with pytest.raises(OutOfMemoryError) as e:
        _make_env(Scenes(), "reach-v3", None, 1000)  # type: ignore[arg-type]
    msg = str(e.value)
    assert "Could not allocate memory" in msg and "lower --lockstep or --workers" in msg
    assert "1000 environments of reach-v3" in msg and "\n" not in msg
    with pytest.raises(ValueError, match="no such task"):
        _make_env(Broken(), "reach-v3", None, 1)  # type: ignore[arg-type]
