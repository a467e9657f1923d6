"""Checkpoints are safetensors + JSON: round trips, the one-file form, conversion of legacy
pickles, and every kind of bad file refused with a clear error and nothing executed."""

from __future__ import annotations

import json
import os
import pickle
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from elasticflow.benchmark import evaluate
from elasticflow.config import load_config
from elasticflow.deploy import export
from elasticflow.deploy.exported import DEFAULT_EXPORTED_MODEL
from elasticflow.modeling.base import PolicyBase
from elasticflow.modeling.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from elasticflow.modeling.convert import convert_legacy
from elasticflow.modeling.convert import main as convert_main
from elasticflow.modeling.dit import DiTPolicy
from elasticflow.modeling.inference import ChunkPolicy
from elasticflow.modeling.loading import DEFAULT_MODEL
from elasticflow.modeling.mlp import MLPPolicy
from elasticflow.training.train import train

ROOT = Path(__file__).resolve().parents[2]
ELASTICFLOW = [sys.executable, "-m", "elasticflow.cli"]
DIMS = ["model.action_dim=3", "model.state_dim=5"]


@pytest.fixture
def run_dir(demo_file: Path, tmp_path: Path) -> Path:
    """A tiny training run (30 steps, checkpoints every 10)."""
    out = tmp_path / "run"
    cfg = load_config("tiny", [*DIMS, f"train.data=[{demo_file}]", f"train.out_dir={out}"])
    train(cfg, progress=False)
    return out


class _Evil:
    """Unpickling this object runs ``touch marker`` (``os.system``)."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self) -> tuple[Any, tuple[str]]:
        return (os.system, (f"touch {self.marker}",))


def _evil_files(tmp_path: Path) -> tuple[Path, list[Path]]:
    """A raw pickle and a ``torch.save`` zip whose unpickling would create ``marker``."""
    marker = tmp_path / "pwned"
    raw = tmp_path / "evil_raw.pt"
    raw.write_bytes(pickle.dumps({"format": "elasticflow-checkpoint-v1", "x": _Evil(marker)}))
    zipped = tmp_path / "evil_zip.pt"
    torch.save({"format": "elasticflow-checkpoint-v1", "x": _Evil(marker)}, zipped)
    assert not marker.exists()
    return marker, [raw, zipped]


def _cli(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([*ELASTICFLOW, *args], capture_output=True, text=True, timeout=600)


# ------------------------------------------------------------------------------------------
# Round trips
# ------------------------------------------------------------------------------------------


def test_save_pretrained_from_pretrained_gives_bitwise_identical_actions(tmp_path: Path) -> None:
    net = MLPPolicy.from_pretrained(DEFAULT_MODEL)
    assert isinstance(net, PolicyBase) and not net.training
    assert net.checkpoint_info is not None and net.checkpoint_info["control_hz"] == 80.0
    folder, one_file = tmp_path / "copy", tmp_path / "copy.safetensors"
    net.save_pretrained(folder)
    net.save_pretrained(one_file)
    names = {p.name for p in folder.iterdir()}
    assert names == {"model.safetensors", "config.json", ".elasticflow"}
    assert one_file.is_file()
    rng = np.random.default_rng(0)
    stats = load_checkpoint(DEFAULT_MODEL)["norm_stats"]
    states = np.asarray(stats["state_mean"]) + 0.3 * np.asarray(stats["state_std"]) * (
        rng.normal(size=(3, 39))
    )
    noise = torch.randn(3, 16, 4, generator=torch.Generator().manual_seed(1))
    texts = ["open the drawer", "press the button from the top", "close the door"]
    ref = ChunkPolicy(DEFAULT_MODEL)(states, texts, noise=noise)
    for blank in ("", " \t", "\u200b"):  # no visible character: refused, naming it
        with pytest.raises(ValueError, match=r"instruction: empty instruction \(.*no visible"):
            ChunkPolicy(DEFAULT_MODEL)(states, [texts[0], blank, texts[2]], noise=noise)
    for path in (folder, one_file):
        got = ChunkPolicy(path)(states, texts, noise=noise)
        np.testing.assert_array_equal(got.knots, ref.knots)
        np.testing.assert_array_equal(got.horizon_s, ref.horizon_s)
    # the weights themselves, bit for bit
    a, b = load_checkpoint(DEFAULT_MODEL)["ema"], load_checkpoint(one_file)["ema"]
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


def test_training_checkpoint_round_trips_optimizer_and_rng(run_dir: Path) -> None:
    ck = load_checkpoint(run_dir / "last")
    assert ck["step"] == 30 and "optimizer" in ck and "torch" in ck["rng"]
    cfg = load_config("tiny", DIMS)
    from elasticflow.modeling.language import make_language_encoder
    from elasticflow.modeling.loading import build_policy

    model = build_policy(cfg, make_language_encoder(cfg.model.language_encoder))
    model.load_state_dict(ck["model"])
    opt = torch.optim.AdamW(model.parameters(), lr=1e-3, betas=(0.9, 0.99))
    opt.load_state_dict(ck["optimizer"])
    again = opt.state_dict()
    for idx, slot in ck["optimizer"]["state"].items():
        for name, v in slot.items():
            assert torch.equal(torch.as_tensor(again["state"][idx][name]), torch.as_tensor(v))
    assert list(again["param_groups"][0]["betas"]) == [0.9, 0.99]
    # the train() result saves itself, and a policy folder has no training state to resume
    policy_only = run_dir / "policy"
    DiTPolicy.from_pretrained(run_dir / "last").save_pretrained(policy_only)
    assert "optimizer" not in load_checkpoint(policy_only)
    with pytest.raises(CheckpointError, match="only its ema weights"):
        ChunkPolicy(policy_only, weights="raw")


def test_save_never_replaces_something_that_is_not_a_checkpoint(tmp_path: Path) -> None:
    net = MLPPolicy.from_pretrained(DEFAULT_MODEL)
    keep = tmp_path / "keep"
    keep.mkdir()
    (keep / "notes.txt").write_text("mine")
    with pytest.raises(CheckpointError, match="not replaced"):
        net.save_pretrained(keep)
    assert (keep / "notes.txt").read_text() == "mine"
    a_file = tmp_path / "a_file"
    a_file.write_text("data")
    with pytest.raises(CheckpointError, match="not a folder"):
        net.save_pretrained(a_file)
    assert a_file.read_text() == "data"
    fresh = DiTPolicy(load_config("tiny", DIMS).model, lang_dim=32)
    with pytest.raises(CheckpointError, match="no checkpoint record"):
        fresh.save_pretrained(tmp_path / "fresh")


def test_convert_legacy_checkpoint(run_dir: Path, tmp_path: Path) -> None:
    ck = load_checkpoint(run_dir / "last")
    legacy = dict(ck, format="elasticflow-checkpoint-v1")
    old = tmp_path / "old.pt"
    torch.save(legacy, old)
    with pytest.raises(CheckpointError, match="elasticflow convert"):
        load_checkpoint(old)  # refused, with the command to convert it
    new = tmp_path / "new"
    assert convert_main([str(old), str(new)]) == 0
    back = load_checkpoint(new)
    assert back["step"] == 30 and "optimizer" in back
    assert all(torch.equal(back["ema"][k], v) for k, v in ck["ema"].items())
    assert all(torch.equal(back["model"][k], v) for k, v in ck["model"].items())
    assert convert_main([str(old), str(new)]) == 2  # never overwrites


# ------------------------------------------------------------------------------------------
# Malicious pickles: refused on every load path, the code never runs
# ------------------------------------------------------------------------------------------


@pytest.mark.slow
def test_malicious_pickle_runs_nowhere(demo_file: Path, tmp_path: Path) -> None:
    marker, evil = _evil_files(tmp_path)
    for path in evil:
        with pytest.raises(CheckpointError, match="pickle"):
            load_checkpoint(path)
        with pytest.raises(CheckpointError, match="pickle"):
            ChunkPolicy(path)
        with pytest.raises(CheckpointError, match="refused without running anything"):
            convert_legacy(path, tmp_path / f"{path.stem}_converted")
        cases = [
            (["eval", "--model", str(path), "--tasks", "reach", "--episodes", "1",
              "--json", str(tmp_path / "e.json")], "pickle"),
            (["export", str(path), "--out", str(tmp_path / "x.pt")], "pickle"),
            (["run", "--model", str(path), "--task", "reach-v3", "--seconds", "0.2"],
             "not a readable model file" if path.suffix == ".pt" and path.stem.endswith("raw")
             else "not an exported ElasticFlow model"),
            (["train", "--config", "tiny", *DIMS, f"train.data=[{demo_file}]",
              f"train.out_dir={tmp_path / 'r'}", "--resume", str(path), "--no-progress"],
             "pickle"),
            (["convert", str(path), str(tmp_path / "conv")], "refused"),
        ]  # fmt: skip
        for args, msg in cases:
            p = _cli(*args)
            assert p.returncode == 2, (args, p.stdout[-500:], p.stderr[-1500:])
            assert msg in p.stdout + p.stderr, (args, p.stdout[-500:], p.stderr[-1500:])
            assert "Traceback" not in p.stderr, args
            assert not marker.exists(), f"{args}: the pickle's code ran"
    assert not (tmp_path / "x.pt").exists() and not (tmp_path / "e.json").exists()


def test_no_weights_only_false_in_the_package() -> None:
    hits = [
        f"{p.relative_to(ROOT)}:{i}"
        for p in (ROOT / "python").rglob("*.py")
        for i, line in enumerate(p.read_text().splitlines(), 1)
        if "weights_only=False" in line
    ]
    assert hits == []


# ------------------------------------------------------------------------------------------
# Bad checkpoint files
# ------------------------------------------------------------------------------------------


def _copy_default(tmp_path: Path) -> Path:
    dst = tmp_path / "ck"
    MLPPolicy.from_pretrained(DEFAULT_MODEL).save_pretrained(dst)
    return dst


def _edit_config(folder: Path, edit: Any) -> None:
    meta = json.loads((folder / "config.json").read_text())
    edit(meta)
    (folder / "config.json").write_text(json.dumps(meta))


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (lambda m: m.update(surprise=1), "unknown key(s) ['surprise']"),
        (lambda m: m.pop("norm_stats"), "missing key 'norm_stats'"),
        (lambda m: m.update(control_hz="fast"), "'control_hz' must be int or float"),
        (lambda m: m.update(step=True), "'step' must be int"),
        (lambda m: m["config"]["model"].pop("hidden"), "config.model lacks ['hidden']"),
        (lambda m: m["config"]["model"].update(hidden="wide"), "model.hidden"),
        (lambda m: m["config"]["model"].update(colour="red"), "unknown key(s) ['colour']"),
        (lambda m: m["norm_stats"].update(state_std=[1.0, 2.0]), "state"),
        (lambda m: m.update(format="elasticflow-checkpoint-v9"), "format"),
        (lambda m: m["config"]["model"].update(hidden=512), "has shape"),
    ],
)
def test_bad_config_json_is_refused(tmp_path: Path, edit: Any, message: str) -> None:
    ck = _copy_default(tmp_path)
    _edit_config(ck, edit)
    with pytest.raises(CheckpointError, match=r"config\.json|ck") as e:
        ChunkPolicy(ck)
    assert message in str(e.value)
    assert str(ck) in str(e.value)


def test_bad_weights_and_folders(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    ck = _copy_default(tmp_path)
    w = ck / "model.safetensors"
    data = w.read_bytes()
    w.write_bytes(data[: len(data) // 2])  # truncated
    with pytest.raises(CheckpointError, match="truncated or corrupt"):
        ChunkPolicy(ck)
    w.write_bytes(b"\x08\x00\x00\x00\x00\x00\x00\x00{garbage" + data[100:200])  # corrupt header
    with pytest.raises(CheckpointError, match=r"model\.safetensors"):
        load_checkpoint(ck)
    w.unlink()
    with pytest.raises(CheckpointError, match=r"has no weights"):
        load_checkpoint(ck)
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(CheckpointError, match=r"without config\.json"):
        load_checkpoint(empty)
    # weights of another size than the config builds
    other = _copy_default(tmp_path / "o")
    state = load_checkpoint(other)
    state["ema"] = {k: torch.zeros(3) if k == "chunk_in.bias" else v
                    for k, v in state["ema"].items()}  # fmt: skip
    state["model"] = state["ema"]
    state.pop("format")
    save_checkpoint(other, state, overwrite=True)
    with pytest.raises(CheckpointError, match=r"'chunk_in\.bias' has shape"):
        ChunkPolicy(other)
    # the CLI: exit code 2, the file named, no traceback
    out = tmp_path / "x.json"
    assert evaluate.main(["--model", str(other), "--tasks", "reach", "--json", str(out)]) == 2
    err = capsys.readouterr().err
    assert str(other) in err and "chunk_in.bias" in err
    assert not out.exists()
    assert export.main([str(empty), "--out", str(tmp_path / "y.pt")]) == 2
    assert "config.json" in capsys.readouterr().err


@pytest.mark.slow
def test_exported_file_and_checkpoint_are_not_interchangeable(
    demo_file: Path, tmp_path: Path
) -> None:
    with pytest.raises(CheckpointError, match="exported model"):
        load_checkpoint(DEFAULT_EXPORTED_MODEL)
    p = _cli("eval", "--model", str(DEFAULT_EXPORTED_MODEL), "--tasks", "reach",
             "--json", str(tmp_path / "e.json"))  # fmt: skip
    assert p.returncode == 2 and "exported model" in p.stderr and "Traceback" not in p.stderr
    p = _cli("run", "--model", str(DEFAULT_MODEL), "--task", "reach-v3", "--seconds", "0.2")
    assert p.returncode == 2 and "elasticflow export" in p.stderr, p.stderr[-1000:]
    assert "Traceback" not in p.stderr
    p = _cli("train", "--config", "tiny", "--resume", str(DEFAULT_MODEL), "--no-progress",
             *DIMS, f"train.out_dir={tmp_path / 'r'}", f"train.data=[{demo_file}]")  # fmt: skip
    assert p.returncode == 2 and "no training state" in p.stderr, p.stderr[-1000:]
