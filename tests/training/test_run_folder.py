"""The run folder is the run's own (issue 24): ``--overwrite`` removes only what a run wrote,
checks everything before it removes anything and never follows a link; a lock keeps a second
run out; ``--resume`` refuses another config, a bad step and NaN weights; Ctrl-C exits 130
naming the last complete checkpoint; a full disk is one line; configs that would hang or crash
the reader are refused.

CLI cases assert exit 2, one line naming the file or key, no traceback, and that nothing in the
folder changed (``tree_bytes``).
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import pytest
import torch

from elasticflow.modeling.checkpoint import load_checkpoint

RunCli = Callable[..., tuple[int, str]]
DIMS = ["model.action_dim=3", "model.state_dim=5"]


def _args(demo_file: Path, out: Path, *extra: str) -> list[str]:
    """``train`` of the tiny config on ``demo_file`` into ``out``, 2 steps, a checkpoint per
    step; ``extra`` flags (``--resume``) and overrides (later ones win)."""
    flags = [a for a in extra if a.startswith("--")]
    overrides = [a for a in extra if not a.startswith("--")]
    return ["train", "--config", "tiny", *DIMS, f"train.data=[{demo_file}]",
            f"train.out_dir={out}", "train.steps=2", "train.ckpt_every=1", *overrides,
            "--no-progress", *flags]  # fmt: skip


def _one_line(err: str) -> str:
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1, err
    return lines[0]


@pytest.fixture
def run_dir(
    tmp_path: Path, demo_file: Path, capsys: pytest.CaptureFixture[str], run_cli: RunCli
) -> Path:
    """A real, finished 2-step run: ckpt_0000001/, ckpt_0000002/, last/, log.csv, config.yaml."""
    out = tmp_path / "run"
    code, err = run_cli(_args(demo_file, out), capsys)
    assert code == 0, err
    return out


# ---------------------------------------------------------------------------------------------
# --overwrite: everything checked first, links never followed, the user's files kept
# ---------------------------------------------------------------------------------------------
def _link_last(out: Path, elsewhere: Path) -> None:
    (out / "last").rename(elsewhere)
    (out / "last").symlink_to(elsewhere, target_is_directory=True)


def _link_ckpt(out: Path, elsewhere: Path) -> None:
    (out / "ckpt_0000001").rename(elsewhere)
    (out / "ckpt_0000001").symlink_to(elsewhere, target_is_directory=True)


def _link_config(out: Path, elsewhere: Path) -> None:
    elsewhere.write_text("mine: true\n")
    (out / "config.yaml").unlink()
    (out / "config.yaml").symlink_to(elsewhere)


def _folder_log(out: Path, elsewhere: Path) -> None:
    (out / "log.csv").unlink()
    (out / "log.csv").mkdir()
    (out / "log.csv" / "notes.txt").write_text("mine")


def _user_file_in_ckpt(out: Path, elsewhere: Path) -> None:
    (out / "ckpt_0000002" / "notes.txt").write_text("mine")


def _user_log(out: Path, elsewhere: Path) -> None:
    (out / "log.csv").write_text("my,own,table\n")


@pytest.mark.parametrize(
    ("damage", "needle"),
    [
        (_link_last, "last is a symbolic link"),
        (_link_ckpt, "ckpt_0000001 is a symbolic link"),
        (_link_config, "config.yaml is a symbolic link"),
        (_folder_log, "log.csv is not a regular file"),
        (_user_file_in_ckpt, "holds 'notes.txt'"),
        (_user_log, "log.csv is not a training log"),
    ],
)
@pytest.mark.parametrize("mode", ["--overwrite", "--resume"])
def test_foreign_entry_refused_before_anything_is_removed(
    run_dir: Path,
    tmp_path: Path,
    demo_file: Path,
    damage: Callable[[Path, Path], None],
    needle: str,
    mode: str,
    capsys: pytest.CaptureFixture[str],
    run_cli: RunCli,
    tree_bytes: Callable[[Path], dict[str, bytes]],
) -> None:
    elsewhere = tmp_path / "elsewhere"
    damage(run_dir, elsewhere)
    before = tree_bytes(run_dir)
    outside = tree_bytes(elsewhere) if elsewhere.exists() else None
    names = sorted(p.name for p in run_dir.iterdir())
    code, err = run_cli(_args(demo_file, run_dir, mode, "train.steps=3"), capsys)
    assert code == 2 and needle in _one_line(err) and "nothing was changed" in err, err
    assert sorted(p.name for p in run_dir.iterdir()) == names
    assert tree_bytes(run_dir) == before
    if outside is not None:
        assert tree_bytes(elsewhere) == outside


def test_overwrite_replaces_the_run_and_keeps_the_users_files(
    run_dir: Path,
    demo_file: Path,
    capsys: pytest.CaptureFixture[str],
    run_cli: RunCli,
) -> None:
    (run_dir / "ckpt_notes").mkdir()
    (run_dir / "ckpt_notes" / "a.txt").write_text("mine")
    (run_dir / "notes.txt").write_text("mine")
    (run_dir / ".notes.tmp").write_text("mine")
    old_log = (run_dir / "log.csv").read_text()
    code, err = run_cli(_args(demo_file, run_dir, "--overwrite", "train.steps=1"), capsys)
    assert code == 0, err
    assert (run_dir / "ckpt_notes" / "a.txt").read_text() == "mine"
    assert (run_dir / "notes.txt").read_text() == "mine"
    assert (run_dir / ".notes.tmp").read_text() == "mine"
    assert not (run_dir / "ckpt_0000002").exists()  # the earlier run's, removed
    assert load_checkpoint(run_dir / "last")["step"] == 1
    assert (run_dir / "log.csv").read_text() != old_log


def test_overwrite_of_an_unmarked_folder(
    run_dir: Path,
    demo_file: Path,
    capsys: pytest.CaptureFixture[str],
    run_cli: RunCli,
    tree_bytes: Callable[[Path], dict[str, bytes]],
) -> None:
    """A run from before the marker (only run files) is replaced; an unmarked folder that also
    holds someone's file is not (nothing removed), as it may not be a run folder at all."""
    (run_dir / ".elasticflow").unlink()
    (run_dir / ".elasticflow.lock").unlink()
    (run_dir / "notes.txt").write_text("mine")
    before = tree_bytes(run_dir)
    code, err = run_cli(_args(demo_file, run_dir, "--overwrite"), capsys)
    assert code == 2 and "'notes.txt'" in _one_line(err) and "not marked" in err, err
    assert tree_bytes(run_dir) == before
    (run_dir / "notes.txt").unlink()
    code, err = run_cli(_args(demo_file, run_dir, "--overwrite", "train.steps=1"), capsys)
    assert code == 0, err
    assert (run_dir / ".elasticflow").is_file()
    assert not (run_dir / "ckpt_0000002").exists()


def test_resume_cleans_stale_temporaries_by_name_only(
    run_dir: Path,
    tmp_path: Path,
    demo_file: Path,
    capsys: pytest.CaptureFixture[str],
    run_cli: RunCli,
) -> None:
    """What SIGKILL leaves mid-save (``.ckpt_N.PID.tmp/``, ``.last.X.tmp/``, ``.last.X.old/``)
    goes on the next start; a link with such a name and the user's own dotfiles stay."""
    for name in (".ckpt_0000003.4242.tmp", ".last.abcd1234.tmp", ".last.4242.old"):
        (run_dir / name).mkdir()
        (run_dir / name / "model.safetensors").write_bytes(b"partial")
    (run_dir / ".config.yaml.x1y2.tmp").write_text("partial")
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "keep.txt").write_text("mine")
    (run_dir / ".last.link.tmp").symlink_to(mine, target_is_directory=True)
    code, err = run_cli(_args(demo_file, run_dir, "--resume", "train.steps=3"), capsys)
    assert code == 0, err
    left = sorted(p.name for p in run_dir.iterdir() if p.name.startswith(".") and
                  p.name not in (".elasticflow", ".elasticflow.lock"))  # fmt: skip
    assert left == [".last.link.tmp"]
    assert (mine / "keep.txt").read_text() == "mine"
    assert load_checkpoint(run_dir / "last")["step"] == 3


# ---------------------------------------------------------------------------------------------
# --resume: another config, a step at, past or before the range, NaN weights
# ---------------------------------------------------------------------------------------------
def _edit_step(ckpt: Path, step: int) -> None:
    meta = json.loads((ckpt / "config.json").read_text())
    meta["step"] = step
    (ckpt / "config.json").write_text(json.dumps(meta))


@pytest.mark.parametrize(
    ("extra", "code_", "needle"),
    [
        (["model.hidden=64"], 2, "model.hidden = 32 there, 64 here"),
        (["model.depth=3", "model.num_knots=4"], 2, "model.depth = 2 there, 3 here"),
        (["objective.kind=cfm"], 2, "objective.kind = 'meanflow' there, 'cfm' here"),
        (["train.steps=1"], 2, "train.steps: 1, but"),
        (["train.steps=2"], 0, "training is already complete"),
    ],
)
def test_resume_refuses_another_config_and_a_finished_run(
    run_dir: Path,
    demo_file: Path,
    extra: list[str],
    code_: int,
    needle: str,
    capsys: pytest.CaptureFixture[str],
    run_cli: RunCli,
    tree_bytes: Callable[[Path], dict[str, bytes]],
) -> None:
    before = tree_bytes(run_dir)
    from elasticflow.cli import main as cli_main

    code = cli_main(_args(demo_file, run_dir, "--resume", *extra))
    captured = capsys.readouterr()
    assert "Traceback" not in captured.err
    assert code == code_ and needle in _one_line(captured.err + captured.out), captured
    assert tree_bytes(run_dir) == before


def test_resume_refuses_a_negative_step_and_nan_weights(
    run_dir: Path,
    demo_file: Path,
    capsys: pytest.CaptureFixture[str],
    run_cli: RunCli,
    tree_bytes: Callable[[Path], dict[str, bytes]],
) -> None:
    from safetensors.torch import load_file, save_file

    _edit_step(run_dir / "last", -1)
    before = tree_bytes(run_dir)
    code, err = run_cli(_args(demo_file, run_dir, "--resume", "train.steps=3"), capsys)
    line = _one_line(err)  # refused by the checkpoint loader or by the resume
    assert code == 2 and "config.json" in line and "step" in line and "-1" in line, err
    assert tree_bytes(run_dir) == before
    _edit_step(run_dir / "last", 2)
    state_file = run_dir / "last" / "training_state.safetensors"
    tensors = load_file(state_file)
    name = next(k for k, v in tensors.items() if k.startswith("model.") and v.ndim == 2)
    tensors[name] = torch.full_like(tensors[name], float("nan"))
    save_file(tensors, str(state_file))
    before = tree_bytes(run_dir)
    code, err = run_cli(_args(demo_file, run_dir, "--resume", "train.steps=3"), capsys)
    line = _one_line(err)
    assert code == 2 and "training_state.safetensors" in line and "nan" in line.lower(), err
    assert "loss became" not in line
    assert tree_bytes(run_dir) == before


def test_resume_refuses_an_optimizer_step_that_is_not_a_number(
    run_dir: Path,
    demo_file: Path,
    capsys: pytest.CaptureFixture[str],
    run_cli: RunCli,
    tree_bytes: Callable[[Path], dict[str, bytes]],
) -> None:
    meta_file = run_dir / "last" / "training_state.json"
    good = meta_file.read_text()
    for bad, needle in (("ten", "0.step = 'ten' is not a finite number >= 0"),
                        (-3.0, "0.step = -3.0 is not a finite number >= 0"),
                        (True, "0.step = True is not a finite number")):  # fmt: skip
        meta = json.loads(good)
        entry = meta["state"]["0"]
        if "step" in entry["tensors"]:  # torch keeps AdamW's step as a tensor
            entry["tensors"].remove("step")
        entry["values"]["step"] = bad
        meta_file.write_text(json.dumps(meta))
        before = tree_bytes(run_dir)
        code, err = run_cli(_args(demo_file, run_dir, "--resume", "train.steps=3"), capsys)
        assert code == 2 and needle in _one_line(err), err
        assert tree_bytes(run_dir) == before


# ---------------------------------------------------------------------------------------------
# Full disk, Ctrl-C, the lock
# ---------------------------------------------------------------------------------------------
def test_full_disk_during_a_save_is_one_line_and_leaves_no_temporary(
    full_disk: Path,
    demo_file: Path,
    capsys: pytest.CaptureFixture[str],
    run_cli: RunCli,
) -> None:
    out = full_disk / "run"
    code, err = run_cli(_args(demo_file, out, "train.steps=4"), capsys)  # a checkpoint ~1.1 MB
    line = _one_line(err)
    assert code == 2 and "no space left on device" in line and str(out) in line, err
    assert not [p for p in out.iterdir() if p.name.endswith((".tmp", ".old"))]
    complete = [p for p in out.iterdir() if p.name.startswith("ckpt_")]
    for p in complete:  # the checkpoints before the failed save are intact
        assert load_checkpoint(p)["step"] >= 1
    if complete:
        assert str(complete[-1]) in line


def test_a_save_runs_to_its_end_through_ctrl_c() -> None:
    from elasticflow.training.train import _interrupt_deferred

    done = []
    before = signal.getsignal(signal.SIGINT)
    with pytest.raises(KeyboardInterrupt):
        with _interrupt_deferred():
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(0.05)
            done.append("saved")
    assert done == ["saved"]
    assert signal.getsignal(signal.SIGINT) == before


def test_ctrl_c_exits_130_and_a_second_run_is_locked_out(
    tmp_path: Path,
    demo_file: Path,
    capsys: pytest.CaptureFixture[str],
    run_cli: RunCli,
    tree_bytes: Callable[[Path], dict[str, bytes]],
) -> None:
    """A real ``elasticflow train`` in a subprocess: while it trains, a second run into its
    folder (``--resume`` or ``--overwrite``) is refused by the lock and changes nothing; SIGINT
    then ends it with exit 130, one line naming the last complete checkpoint, which loads."""
    out = tmp_path / "run"
    env = dict(os.environ, PYTHONWARNINGS="ignore", OMP_NUM_THREADS="1")
    args = _args(demo_file, out, "train.steps=1000000", "train.ckpt_every=3")
    # Ctrl-C as in a terminal: a shell starts background jobs (`cmd &`) with SIGINT ignored,
    # and a test suite run in the background would pass that on.
    proc = subprocess.Popen(
        [sys.executable, "-m", "elasticflow.cli", *args], env=env, stdout=subprocess.PIPE,
        stderr=subprocess.PIPE, text=True,
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )  # fmt: skip
    try:
        deadline = time.monotonic() + 120
        while not (out / "ckpt_0000003").is_dir():
            assert proc.poll() is None and time.monotonic() < deadline, proc.communicate()
            time.sleep(0.1)
        for mode in ("--resume", "--overwrite"):
            code, err = run_cli(_args(demo_file, out, mode, "train.steps=2000000"), capsys)
            assert code == 2 and "in use by another training run" in _one_line(err), err
        assert (out / "ckpt_0000003").is_dir() and (out / "log.csv").is_file()
        proc.send_signal(signal.SIGINT)
        stdout, stderr = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 130, stdout + stderr
    line = _one_line(stderr)
    assert "Traceback" not in stderr and "interrupted (Ctrl-C) at step" in line, stderr
    named = Path(line.rsplit("last complete checkpoint ", 1)[1])
    assert named.parent == out and named.name.startswith("ckpt_")
    assert load_checkpoint(named)["step"] == int(named.name[5:])
    assert load_checkpoint(out / "last")["step"] >= int(named.name[5:])
    assert not [p for p in out.iterdir() if p.name.endswith((".tmp", ".old"))]


# ---------------------------------------------------------------------------------------------
# Config and data inputs that would hang or crash the reader
# ---------------------------------------------------------------------------------------------
def _fifo(tmp_path: Path) -> Path:
    p = tmp_path / "fifo.yaml"
    os.mkfifo(p)
    return p


def _write(name: str, text: str | bytes) -> Callable[[Path], Path]:
    def make(tmp_path: Path) -> Path:
        p = tmp_path / name
        p.write_bytes(text if isinstance(text, bytes) else text.encode())
        return p

    return make


CONFIGS = [
    (_fifo, "is a FIFO, device or socket"),
    (lambda _: Path("/dev/zero"), "/dev/zero is a FIFO, device or socket"),
    (lambda tmp_path: tmp_path, "is a directory"),
    (_write("deep.yaml", "[" * 50_000 + "]" * 50_000), "nested deeper than 32 levels"),
    (_write("deepmap.yaml", "a: {" * 50_000), "nested deeper than 32 levels"),
    (_write("indent.yaml", "".join(" " * i + "a:\n" for i in range(200))), "nested deeper"),
    (_write("int.yaml", "model: 5\n"), "section 'model' must be a mapping of keys, got int"),
    (_write("list.yaml", "train: [1, 2]\n"), "section 'train' must be a mapping of keys"),
    (_write("top.yaml", "- model\n"), "must hold a mapping of sections, got list"),
    (_write("key.yaml", "model:\n  1: 2\n"), "key 1 of section 'model' is not a string"),
    (_write("big.yaml", "#" * (2 << 20)), "larger than 1048576 bytes"),
    (_write("bin.yaml", b"model:\n  hidden: \xff\xfe\n"), "is not UTF-8 text"),
    (_write("tag.yaml", "model: !!python/object:os.system {}\n"), "is not valid YAML"),
]


@pytest.mark.parametrize(("make", "needle"), CONFIGS)
def test_config_that_would_hang_or_crash_is_one_line(
    make: Callable[[Path], Path],
    needle: str,
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    run_cli: RunCli,
) -> None:
    path = make(tmp_path)
    out = tmp_path / "run"
    code, err = run_cli(["train", "--config", str(path), f"train.out_dir={out}"], capsys)
    assert code == 2 and needle in _one_line(err), err
    assert not out.exists()


def test_deep_override_and_empty_section(tmp_path: Path) -> None:
    from elasticflow.config import load_config

    with pytest.raises(ValueError, match=r"override train.data .*nested deeper"):
        load_config("tiny", ["train.data=" + "[" * 100_000])
    empty = tmp_path / "empty.yaml"
    empty.write_text("model:\ntrain:\n  steps: 3\n")
    assert load_config(empty, ["model.hidden=64"]).model.hidden == 64


@pytest.mark.parametrize("data", ["fifo", "/dev/zero", "dir-fifo"])
def test_data_file_that_would_hang_is_one_line(
    data: str, tmp_path: Path, capsys: pytest.CaptureFixture[str], run_cli: RunCli
) -> None:
    if data == "fifo":
        path = tmp_path / "demos.hdf5"
        os.mkfifo(path)
    elif data == "dir-fifo":
        (tmp_path / "d").mkdir()
        os.mkfifo(tmp_path / "d" / "demos.hdf5")
        path, data = tmp_path / "d", str(tmp_path / "d" / "demos.hdf5")
    else:
        path = Path(data)
    out = tmp_path / "run"
    code, err = run_cli(_args(path, out), capsys)
    assert code == 2 and "not a regular file" in _one_line(err), err
    assert not out.exists()
