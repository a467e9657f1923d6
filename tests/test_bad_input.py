"""Bad input never crashes, hangs, overwrites data or shows a traceback.

Each case stands for its class: CLI cases assert exit code 2, a message naming the argument or
file and no traceback; crash cases run in a subprocess and assert a clean ``ValueError``;
data-loss cases assert that what was there is byte-for-byte unchanged.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import textwrap
import zipfile
from pathlib import Path

import numpy as np
import pytest

from elasticflow import _core
from elasticflow.cli import main as cli_main
from elasticflow.deploy.exported import DEFAULT_EXPORTED_MODEL, ExportedPolicy, ModelFileError
from elasticflow.user_input import InputError, check_output, json_text, write_output

ROOT = Path(__file__).resolve().parents[1]
SHIPPED = ROOT / "models" / "elasticflow-mt50"


def run_cli(args: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str]:
    """``elasticflow ARGS`` in this process: (exit code, stderr). argparse exits via SystemExit;
    any other exception fails the test (it would be a traceback for the user)."""
    try:
        code = cli_main(args)
    except SystemExit as e:
        code = int(e.code or 0)
    err = capsys.readouterr().err
    assert "Traceback" not in err, err
    return code, err


def tree_bytes(path: Path) -> dict[str, bytes]:
    if path.is_file():
        return {"": path.read_bytes()}
    return {str(p.relative_to(path)): p.read_bytes() for p in sorted(path.rglob("*"))
            if p.is_file()}  # fmt: skip


# ---------------------------------------------------------------------------------------------
# The Rust core: no input may abort or segfault the interpreter
# ---------------------------------------------------------------------------------------------
CRASH_CASES = {
    "horizon_labels 10**12 knots": """
        _core.horizon_labels(np.random.rand(50, 4), 0.0125, 10**12, np.array([.2, .5, 1.]), .01)
    """,
    "horizon_labels 2**64-1 knots": """
        _core.horizon_labels(np.random.rand(50, 4), 0.0125, 2**64 - 1, np.array([.2]), .01)
    """,
    "self-referencing dict": """
        d = {}; d["s"] = d
        _core.McapLogger(path).log("/a", 1, d)
    """,
    "dict nested 20,000 deep": """
        d = x = {}
        for _ in range(20_000):
            x["k"] = {}; x = x["k"]
        _core.McapLogger(path).log("/a", 1, d)
    """,
    "list nested 20,000 deep in a dict": """
        d = {"l": []}; x = d["l"]
        for _ in range(20_000):
            x.append([]); x = x[0]
        _core.McapLogger(path).log("/a", 1, d)
    """,
    "scheduler blend longer than its buffer": """
        _core.ActionScheduler(4, 8, 80.0, 10**12)
    """,
    "log on a device": """
        _core.McapLogger("/dev/null")
    """,
}


@pytest.mark.parametrize("case", list(CRASH_CASES))
def test_core_raises_instead_of_crashing(case: str, tmp_path: Path) -> None:
    body = textwrap.indent(textwrap.dedent(CRASH_CASES[case]).strip(), "    ")
    code = "\n".join([
        "import numpy as np",
        "from elasticflow import _core",
        f"path = {str(tmp_path / 'x.mcap')!r}",
        "try:",
        body,
        "except ValueError as e:",
        "    print('ValueError:', e)",
    ])  # fmt: skip
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, (case, r.returncode, r.stderr[-2000:])
    assert r.stdout.startswith("ValueError:"), (case, r.stdout, r.stderr[-2000:])


def test_deep_payload_error_names_the_topic_and_loses_nothing(tmp_path: Path) -> None:
    from elasticflow.deploy.logger import read_log

    path = tmp_path / "deep.mcap"
    log = _core.McapLogger(path)
    log.log("/ok", 1, {"v": 1})
    d: dict = {}
    d["s"] = d
    with pytest.raises(ValueError, match=r'nested more than 64 levels.*topic "/bad"'):
        log.log("/bad", 2, d)
    log.log("/ok", 3, {"v": 2})
    log.close()
    assert [m.data["v"] for m in read_log(path).messages] == [1, 2]


# ---------------------------------------------------------------------------------------------
# Commands: exit 2, the argument named, no traceback, nothing run
# ---------------------------------------------------------------------------------------------
LOOP_DEMO = [
    (["--seconds", "0"], "--seconds"),
    (["--seconds", "-1"], "--seconds"),
    (["--seconds", "nan"], "--seconds"),
    (["--seconds", "inf"], "--seconds"),
    (["--seconds", "1e9"], "--seconds"),
    (["--control-hz", "0"], "--control-hz"),
    (["--control-hz", "nan"], "--control-hz"),
    (["--control-hz", "1e9"], "--control-hz"),
    (["--horizon", "0"], "--horizon"),
    (["--horizon", "inf"], "--horizon"),
    (["--latency-ms", "1e12"], "--latency-ms"),
    (["--latency-ms", "-1"], "--latency-ms"),
    (["--seconds", "0.2", "--log", "/proc/no/x.mcap"], "--log"),
    (["--seconds", "0.2", "--json", "/dev/full"], "--json"),
    (["--seconds", "0.2", "--json", "/proc/x.json"], "--json"),
]


@pytest.mark.parametrize(("args", "needle"), LOOP_DEMO)
def test_loop_demo_bad_arguments(
    args: list[str], needle: str, capsys: pytest.CaptureFixture[str]
) -> None:
    code, err = run_cli(["loop-demo", *args], capsys)
    assert code == 2 and needle in err, err


def test_loop_demo_outputs_never_overwrite_each_other(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    same = tmp_path / "x.mcap"
    same.write_bytes(b"earlier run")
    code, err = run_cli(["loop-demo", "--seconds", "0.2", "--log", str(same), "--json",
                         str(same)], capsys)  # fmt: skip
    assert code == 2 and "--json" in err and "--log" in err
    assert same.read_bytes() == b"earlier run"
    code, err = run_cli(["loop-demo", "--seconds", "0.2", "--json", str(tmp_path)], capsys)
    assert code == 2 and "directory" in err


def test_loop_demo_json_through_a_link_and_strict(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    target = tmp_path / "real" / "report.json"
    target.parent.mkdir()
    target.write_text("old")
    link = tmp_path / "link.json"
    link.symlink_to(target)
    code, _ = run_cli(["loop-demo", "--seconds", "0.2", "--json", str(link)], capsys)
    assert code == 0
    assert link.is_symlink() and os.readlink(link) == str(target)  # the link was followed
    report = json.loads(target.read_text())  # strict JSON (NaN would not parse)
    assert report["ticks"] == 16


def test_loop_demo_latency_far_above_its_run_ends_on_time() -> None:
    """A simulated call longer than the demo ends with the demo (no wait for the sleep)."""
    import time

    from elasticflow.deploy.loop_demo import run_loop_demo

    t0 = time.monotonic()
    r = run_loop_demo(seconds=0.3, latency_ms=50_000)
    assert time.monotonic() - t0 < 10 and r.chunks == 0


EVAL = [
    (["--cfg-scale", "0"], "--cfg-scale"),
    (["--cfg-scale", "-3"], "--cfg-scale"),
    (["--cfg-scale", "inf"], "--cfg-scale"),
    (["--cfg-scale", "nan"], "--cfg-scale"),
    (["--latency-calls", "0"], "--latency-calls"),
    (["--nfe", "0"], "--nfe"),
    (["--nfe", "1000000000"], "--nfe"),
    (["--episodes", "0"], "--episodes"),
    (["--horizon", "nan"], "--horizon"),
    (["--replan-every", "0"], "--replan-every"),
    (["--latency", "1e300"], "--latency"),
]


@pytest.mark.parametrize(("args", "needle"), EVAL)
def test_eval_bad_arguments(
    args: list[str], needle: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "r.json"
    code, err = run_cli(["eval", "--model", "expert", "--tasks", "reach-v3", *args, "--json",
                         str(out)], capsys)  # fmt: skip
    assert code == 2 and needle in err, err
    assert not out.exists()


def test_eval_checks_its_outputs_before_any_episode(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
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


def test_export_refuses_bad_values_and_its_own_input(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    ck = tmp_path / "ck"
    shutil.copytree(SHIPPED, ck)
    before = tree_bytes(ck)
    cases = [
        (["--nfe", "1000000000", "--out", str(tmp_path / "a.pt")], "--nfe"),
        (["--cfg-scale", "0", "--out", str(tmp_path / "a.pt")], "--cfg-scale"),
        (["--cfg-scale", "nan", "--out", str(tmp_path / "a.pt")], "--cfg-scale"),
        (["--out", str(ck)], "directory"),
        (["--out", str(ck), "--format", "checkpoint"], "input"),
        (["--out", str(ck / "model.safetensors"), "--format", "checkpoint"], "inside"),
        (["--out", str(tmp_path)], "directory"),
        (["--out", "/dev/full"], "not a regular file"),
        (["--out", "/proc/x.pt"], "cannot write"),
    ]
    for args, needle in cases:
        code, err = run_cli(["export", str(ck), *args], capsys)
        assert code == 2 and needle in err, (args, err)
    assert tree_bytes(ck) == before
    assert not (tmp_path / "a.pt").exists()


def test_export_nfe_is_bounded_in_the_api(tmp_path: Path) -> None:
    from elasticflow.deploy.export import export_model

    with pytest.raises(ValueError, match="nfe: must be <= 1000"):
        export_model(SHIPPED, tmp_path / "a.pt", nfe=10**9)


RUN = [
    (["--cfg-scale", "0"], "--cfg-scale"),
    (["--cfg-scale", "inf"], "--cfg-scale"),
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
    args: list[str], needle: str, capsys: pytest.CaptureFixture[str]
) -> None:
    code, err = run_cli(["run", "--task", "reach-v3", *args], capsys)
    assert code == 2 and needle in err, err


def test_outputs_never_overwrite_the_shipped_model(capsys: pytest.CaptureFixture[str]) -> None:
    exported = Path(DEFAULT_EXPORTED_MODEL)
    before = exported.read_bytes()
    code, err = run_cli(["run", "--task", "reach-v3", "--json", str(exported)], capsys)
    assert code == 2 and "input" in err
    code, err = run_cli(["eval", "--model", "default", "--json", str(SHIPPED / "config.json")],
                        capsys)  # fmt: skip
    assert code == 2 and "inside" in err
    assert exported.read_bytes() == before


def test_run_report_never_overwrites_its_log(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    same = tmp_path / "x.mcap"
    same.write_bytes(b"earlier run")
    code, err = run_cli(["run", "--task", "reach-v3", "--log", str(same), "--json", str(same)],
                        capsys)  # fmt: skip
    assert code == 2 and "--json" in err
    assert same.read_bytes() == b"earlier run"


TRAIN = [
    (["train.steps=0"], "train.steps"),
    (["train.steps=-5"], "train.steps"),
    (["train.log_every=0"], "train.log_every"),
    (["train.ckpt_every=0"], "train.ckpt_every"),
    (["train.warmup_steps=-1"], "train.warmup_steps"),
    (["train.threads=-1"], "train.threads"),
    (["train.lr=1e30"], "must be in (0, 10]"),
    (["train.lr=.nan"], "finite"),
    (["train.batch_size=0"], "train.batch_size"),
    (["train.ema_decay=1"], "train.ema_decay"),
    (["train.horizon=bogus"], "train.horizon"),
    (["train.horizon=-1"], "train.horizon"),
    (["model.hidden=100000"], "model.hidden: must be <= 16384"),
    (["model.num_knots=100000"], "model.num_knots"),
    (["train.batch_size=100000000"], "train.batch_size"),
]


@pytest.mark.parametrize(("overrides", "needle"), TRAIN)
def test_train_bad_settings(
    overrides: list[str], needle: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "run"
    code, err = run_cli(["train", "--config", "tiny", *overrides, f"train.out_dir={out}"],
                        capsys)  # fmt: skip
    assert code == 2 and needle in err, err
    assert not out.exists()


def test_numbers_yaml_reads_as_text_are_numbers() -> None:
    """YAML 1.1 reads 1e-3 (no dot) as a string; the config takes it as the number it is."""
    from elasticflow.config import load_config

    assert load_config("tiny", ["train.lr=1e-3"]).train.lr == 1e-3
    assert load_config("tiny", ["objective.cfg_scale=2e0"]).objective.cfg_scale == 2.0


def test_train_refuses_duplicate_yaml_sections(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    cfg = tmp_path / "dup.yaml"
    cfg.write_text("model:\n  hidden: 32\ntrain:\n  steps: 2\nmodel:\n  depth: 1\n")
    code, err = run_cli(["train", "--config", str(cfg)], capsys)
    assert code == 2 and "duplicate key 'model' on line 5 (first on line 1)" in err, err


def test_train_never_overwrites_an_earlier_run(
    tmp_path: Path, demo_file: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "run"
    (out / "last").mkdir(parents=True)
    (out / "last" / "config.json").write_text("{}")
    (out / "log.csv").write_text("step,loss\n1,0.5\n")
    (out / "config.yaml").write_text("earlier: true\n")
    before = tree_bytes(out)
    base = ["train", "--config", "tiny", f"train.data=[{demo_file}]", f"train.out_dir={out}",
            "train.steps=2", "model.language_encoder=hash:32", "model.state_dim=5",
            "model.action_dim=3", "--no-progress"]  # fmt: skip
    code, err = run_cli(base, capsys)
    assert code == 2 and "--resume" in err and "--overwrite" in err, err
    assert tree_bytes(out) == before
    code, err = run_cli([*base, "--overwrite", "--resume"], capsys)
    assert code == 2 and "--overwrite" in err
    assert tree_bytes(out) == before
    (out / "notes.txt").write_text("mine")
    code, err = run_cli([*base, "--overwrite"], capsys)
    assert code == 0, err
    assert (out / "notes.txt").read_text() == "mine"  # only the run's own files are replaced
    assert (out / "last" / "model.safetensors").exists()
    assert "earlier" not in (out / "config.yaml").read_text()


DATA = [
    (["--expert-noise", "inf"], "--expert-noise"),
    (["--expert-noise", "nan"], "--expert-noise"),
    (["--expert-noise", "-1"], "--expert-noise"),
    (["--episodes-per-task", "0"], "--episodes-per-task"),
    (["--workers", "-1"], "--workers"),
]


@pytest.mark.parametrize(("args", "needle"), DATA)
def test_data_bad_arguments(
    args: list[str], needle: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "d.hdf5"
    code, err = run_cli(["data", "metaworld", "--tasks", "reach-v3", *args, "--out", str(out)],
                        capsys)  # fmt: skip
    assert code == 2 and needle in err, err
    assert not out.exists()


def test_data_never_replaces_an_existing_file_unasked(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "d.hdf5"
    out.write_bytes(b"my demonstrations")
    code, err = run_cli(["data", "metaworld", "--tasks", "reach-v3", "--out", str(out)], capsys)
    assert code == 2 and "--overwrite" in err
    assert out.read_bytes() == b"my demonstrations"
    code, err = run_cli(["data", "metaworld", "--tasks", "reach-v3", "--out", str(tmp_path)],
                        capsys)  # fmt: skip
    assert code == 2 and "directory" in err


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
        assert f["data/demo_0/obs/corner2_image"].shape[1:] == (16, 16, 3)
    bad = dict(env, MUJOCO_GL="no-such-backend")
    r = subprocess.run(
        [sys.executable, "-m", "elasticflow.cli", "data", "metaworld", "--tasks", "reach-v3",
         "--episodes-per-task", "1", "--images", "--out", str(tmp_path / "no.hdf5")],
        capture_output=True, text=True, env=bad, timeout=600,
    )  # fmt: skip
    assert r.returncode == 2, r.stderr[-3000:]
    assert "no-such-backend" in r.stderr and "Traceback" not in r.stderr


# ---------------------------------------------------------------------------------------------
# Exported models with inconsistent metadata are refused at load
# ---------------------------------------------------------------------------------------------
def _with_metadata(tmp_path: Path, change: dict) -> Path:
    src = Path(DEFAULT_EXPORTED_MODEL)
    dst = tmp_path / "bad.pt"
    with zipfile.ZipFile(src) as zin, zipfile.ZipFile(dst, "w") as zout:
        for item in zin.infolist():
            data = zin.read(item.filename)
            if item.filename.endswith("/extra/elasticflow.json"):
                meta = json.loads(data)
                for key, value in change.items():
                    if key.startswith("norm_stats."):
                        meta["norm_stats"][key.split(".", 1)[1]] = value
                    else:
                        meta[key] = value
                data = json.dumps(meta).encode()
            zout.writestr(item, data)
    return dst


@pytest.mark.parametrize(
    ("change", "needle"),
    [
        ({"num_knots": 0}, "num_knots"),
        ({"num_knots": True}, "num_knots"),
        ({"norm_stats": {}}, "norm_stats.action_min"),
        ({"t_max_s": 0.1, "t_min_s": 0.2}, "t_max_s"),
        ({"control_hz": 0}, "control_hz"),
        ({"control_hz": float("nan")}, "control_hz"),
        ({"norm_stats.action_min": [-1.0, -1.0]}, "norm_stats.action_min"),
        ({"norm_stats.state_std": [-1.0] * 39}, "norm_stats.state_std"),
        ({"norm_stats.action_max": [-2.0] * 4}, "norm_stats.action_min"),
        ({"action_dim": 0}, "action_dim"),
        ({"cfg_scale": -1}, "cfg_scale"),
        ({"language_encoder": ""}, "language_encoder"),
    ],
)
def test_inconsistent_export_metadata_is_refused(change: dict, needle: str, tmp_path: Path) -> None:
    with pytest.raises(ModelFileError, match=f"inconsistent metadata: {needle}"):
        ExportedPolicy(_with_metadata(tmp_path, change))


def test_cli_run_refuses_inconsistent_metadata(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    bad = _with_metadata(tmp_path, {"num_knots": 0})
    code, err = run_cli(["run", "--task", "reach-v3", "--model", str(bad)], capsys)
    assert code == 2 and "num_knots" in err


# ---------------------------------------------------------------------------------------------
# Output helpers
# ---------------------------------------------------------------------------------------------
def test_reports_are_strict_json() -> None:
    text = json_text({"a": float("nan"), "b": [np.float32(np.inf), 1.5], "c": np.int64(3)})
    assert json.loads(text) == {"a": None, "b": [None, 1.5], "c": 3}


def test_write_output_follows_links_and_refuses_devices(tmp_path: Path) -> None:
    target = tmp_path / "t.json"
    target.write_text("old")
    link = tmp_path / "l.json"
    link.symlink_to(target)
    write_output(link, "new")
    assert link.is_symlink() and target.read_text() == "new"
    with pytest.raises(InputError, match="not a regular file"):
        write_output("/dev/null", "x")
    with pytest.raises(InputError, match="directory"):
        write_output(tmp_path, "x")
    with pytest.raises(InputError, match="also this command's input"):
        check_output("--out", link, inputs=[target])


def test_api_counts_are_bounded() -> None:
    from elasticflow.deploy.loop_demo import run_loop_demo
    from elasticflow.modeling.inference import ChunkPolicy

    with pytest.raises(ModelFileError, match="threads"):
        ExportedPolicy("default", threads=0)
    with pytest.raises(ValueError, match="nfe: must be <= 1000"):
        ChunkPolicy("default", nfe=10**9)
    with pytest.raises(ValueError, match="cfg_scale"):
        ChunkPolicy("default", cfg_scale=float("inf"))
    with pytest.raises(ValueError, match="latency_calls"):
        ChunkPolicy("default").measure_latency(np.zeros(39), "reach", calls=0)
    with pytest.raises(ValueError, match="dim: must be <= 4096"):
        run_loop_demo(seconds=0.1, dim=10**9)


def test_loop_demo_sigint_is_a_clean_stop(tmp_path: Path) -> None:
    import signal
    import time

    from elasticflow.deploy.logger import read_log

    log = tmp_path / "int.mcap"
    proc = subprocess.Popen(
        [sys.executable, "-m", "elasticflow.cli", "loop-demo", "--seconds", "600", "--log",
         str(log)],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        # Ctrl-C as in a terminal: a shell starts background jobs (`cmd &`) with SIGINT
        # ignored, which Python then keeps, so a suite run in the background would not test it
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )  # fmt: skip
    try:
        # The demo runs far longer than this wait: the signal lands in a running loop.
        deadline = time.monotonic() + 120
        while not (log.exists() and log.stat().st_size > 2000) and time.monotonic() < deadline:
            if proc.poll() is not None:
                break
            time.sleep(0.1)
        running = proc.poll() is None
        size = log.stat().st_size if log.exists() else None
        proc.send_signal(signal.SIGINT)
        assert running and size is not None and size > 2000, (running, size)
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:  # a failed check leaves no demo running on
            proc.kill()
            proc.communicate()
    assert proc.returncode == 130, err[-2000:]
    assert "interrupted" in err and "Traceback" not in err
    contents = read_log(log)
    assert contents.complete and len(contents.topic("/action")) > 10  # closed properly
