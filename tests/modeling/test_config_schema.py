"""One schema for a checkpoint's ``config.json`` on every load path: each field deleted in
turn and each number at 0, negative, NaN, inf and huge (the cases are generated from the
config dataclasses, so a new field is covered automatically), through ``eval`` and ``export``;
checkpoints replaced only with ``--overwrite`` and only when they are this project's; full
disks; legacy files of the wrong shape for ``elasticflow convert``."""

from __future__ import annotations

import json
import math
import shutil
import typing
from collections.abc import Callable
from dataclasses import fields
from pathlib import Path
from typing import Any

import pytest
import torch

from elasticflow.config import (
    ADDED_FIELDS,
    RANGES,
    Config,
    ModelConfig,
    ObjectiveConfig,
    TrainConfig,
    replace,
)
from elasticflow.deploy.exported import ExportedPolicy
from elasticflow.modeling.checkpoint import (
    CheckpointError,
    load_checkpoint,
    parse_config_json,
    save_checkpoint,
)
from elasticflow.modeling.language import make_language_encoder
from elasticflow.modeling.loading import DEFAULT_MODEL, build_policy, load_policy
from elasticflow.outputs import MARKER_FILE, OutputError, write_marker

RunCli = Callable[..., tuple[int, str]]
SECTIONS = {"model": ModelConfig, "objective": ObjectiveConfig, "train": TrainConfig}
OPTIONAL = {"source", "operating_point"}  # the documented optional top-level keys


def _tiny_config() -> Config:
    return replace(
        Config(),
        model={"hidden": 16, "depth": 1, "heads": 2, "num_knots": 4, "action_dim": 3,
               "state_dim": 5, "fourier_freqs": 4, "language_encoder": "hash:8"},
    )  # fmt: skip


def _tiny_record(cfg: Config, net: torch.nn.Module) -> dict[str, Any]:
    stats = {"action_min": [-1.0] * 3, "action_max": [1.0] * 3, "state_mean": [0.0] * 5,
             "state_std": [1.0] * 5}  # fmt: skip
    record = {
        "config": cfg.to_dict(), "norm_stats": stats, "control_hz": 20.0,
        "language_encoder": "hash:8", "instructions": ["reach"], "weights": "ema", "step": 10,
        "train_seconds": 1.0, "commit": None, "source": None,
        "parameters": sum(p.numel() for p in net.parameters()),
        "operating_point": {"replan_every": 1, "blend_steps": 4, "guidance_scale": 1.0},
    }  # fmt: skip
    return record


@pytest.fixture(scope="module")
def tiny(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A tiny MLP checkpoint (hash:8 language, 5-D state, 3-D actions, random weights)."""
    cfg = _tiny_config()
    torch.manual_seed(0)
    net = build_policy(cfg, make_language_encoder("hash:8"))
    state = net.state_dict()
    out = tmp_path_factory.mktemp("tiny") / "ck"
    return save_checkpoint(out, dict(_tiny_record(cfg, net), model=state, ema=state))


def _numeric(tp: Any) -> type | None:
    """int or float for a field annotation of that number type (Optional included)."""
    for t in (tp, *typing.get_args(tp)):
        if t in (int, float):
            return t  # type: ignore[no-any-return]
    return None


def _cases() -> list[tuple[str, Any]]:
    """``(key path, value)``; value ``DELETE`` removes the key."""
    cases: list[tuple[str, Any]] = [(k, DELETE) for k in
        ["config", "norm_stats", "control_hz", "language_encoder", "instructions", "weights",
         "step", "train_seconds", "commit", "parameters", "source", "operating_point", "format",
         *(f"norm_stats.{k}" for k in ("action_min", "action_max", "state_mean", "state_std")),
         *(f"config.{s}" for s in SECTIONS)]]  # fmt: skip
    for section, cls in SECTIONS.items():
        hints = typing.get_type_hints(cls)
        for f in fields(cls):
            cases.append((f"config.{section}.{f.name}", DELETE))
            kind = _numeric(hints[f.name])
            if kind is None:
                continue
            huge = 10**30 if kind is int else 1e300
            for v in (0, -1, math.nan, math.inf, huge):
                cases.append((f"config.{section}.{f.name}", v))
    for key in RANGES["checkpoint"]:
        for v in (0, -1, math.nan, math.inf, 10**30):
            cases.append((key, v))
    return cases


DELETE = object()
CASES = _cases()


def _edit(meta: dict[str, Any], key: str, value: Any) -> None:
    *parents, last = key.split(".")
    d = meta
    for k in parents:
        d = d[k]
    if value is DELETE:
        del d[last]
    else:
        d[last] = value


def _variant(src: Path, dst: Path, key: str, value: Any) -> Path:
    shutil.copytree(src, dst)
    meta = json.loads((dst / "config.json").read_text())
    _edit(meta, key, value)
    (dst / "config.json").write_text(json.dumps(meta))  # NaN / Infinity as Python writes them
    return dst


def test_every_number_of_the_config_has_a_range() -> None:
    for section, cls in SECTIONS.items():
        hints = typing.get_type_hints(cls)
        numbers = {f.name for f in fields(cls) if _numeric(hints[f.name])}
        assert numbers == set(RANGES[section]), section


def test_each_field_deleted_or_out_of_range_is_refused_or_works(
    tiny: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str], run_cli: RunCli
) -> None:
    """Every case exits 2 from ``export`` and ``eval`` with one line naming the key (or, where
    the config no longer fits the weights, the weight), writing nothing; or it is a valid
    value, and then the checkpoint loads and (a handful) exports to a file that loads."""
    refused = accepted = exported = 0
    for i, (key, value) in enumerate(CASES):
        ck = _variant(tiny, tmp_path / f"c{i}", key, value)
        out = tmp_path / f"c{i}.pt"
        leaf = key.split(".", 1)[1] if key.startswith("config.") else key
        if value is DELETE and key.startswith("config."):
            leaf = key.rsplit(".", 1)[-1]
        try:
            parse_config_json((ck / "config.json").read_text(), ck / "config.json")
        except CheckpointError as e:
            assert leaf in str(e) and str(ck) in str(e), (key, value, str(e))
            for args in (["export", str(ck), "--out", str(out)],
                         ["eval", "--model", str(ck), "--tasks", "reach", "--json",
                          str(out)]):  # fmt: skip
                code, err = run_cli(args, capsys)
                assert code == 2 and leaf in err, (key, value, args[0], err)
                assert err.strip().count("\n") == 0, err
                assert not out.exists()
            refused += 1
            continue
        if value is DELETE:  # only the documented optional keys may be missing
            assert key in OPTIONAL or tuple(key.split(".")[1:]) in ADDED_FIELDS, key
        try:
            load_policy(ck)
        except CheckpointError as e:  # a valid value that builds other weights than the file's
            assert "the config builds" in str(e) or "do not match" in str(e), (key, str(e))
            code, err = run_cli(["export", str(ck), "--out", str(out)], capsys)
            assert code == 2 and err.strip().count("\n") == 0 and not out.exists(), err
            refused += 1
            continue
        accepted += 1
        if accepted % 5 == 1 and exported < 6:  # a handful exported, and loaded again
            code, err = run_cli(
                ["export", str(ck), "--out", str(out), "--format", "torchscript"], capsys
            )
            assert code == 0, (key, value, err)
            ExportedPolicy(out).plan([0.0] * 5, "reach")
            exported += 1
    assert refused > 250 and accepted > 10 and exported >= 3, (refused, accepted, exported)


@pytest.mark.parametrize(
    ("key", "value", "needle"),
    [
        ("config.model.hidden", 16384, "parameters; the limit is 300,000,000"),
        ("config.model.hidden", 8192, "parameters; the limit is"),
        ("language_encoder", "hash:100000000", "language_encoder: must be <= 8192"),
        ("config.model.language_encoder", "hash:100000000", "must be <= 8192"),
        ("config.objective.diffusion_steps", 10**10, "objective.diffusion_steps: must be in"),
        ("config.objective.nfe", 5000, "objective.nfe: must be in [1, 1000], got 5000"),
        ("config.objective.nfe", 10**9, "objective.nfe: must be in [1, 1000]"),
        ("control_hz", 1e6, "control_hz: must be in (0, 10000], got 1000000.0"),
        ("control_hz", 1e308, "control_hz: must be in (0, 10000]"),
        ("config.model.t_max", 1e9, "model.t_max: must be in (0, 60]"),
        ("norm_stats.state_mean", [0.0] * 2, "norm_stats.state_mean: must be a list of 5"),
        ("norm_stats.action_min", [0.0], "norm_stats.action_min: must be a list of 3"),
        ("norm_stats.state_std", [], "norm_stats.state_std: must be a list of 5 numbers, got 0"),
        ("config.objective", DELETE, "config.objective: the section is missing"),
        ("config.objective.prediction", DELETE, "config.objective lacks ['prediction']"),
        ("config.train", DELETE, "config.train: the section is missing"),
        ("config.model", [], "config.model: must be an object"),
    ],
)
def test_the_issues_cases_are_one_line_naming_the_key(
    tiny: Path, tmp_path: Path, key: str, value: Any, needle: str,
    capsys: pytest.CaptureFixture[str], run_cli: RunCli,
) -> None:  # fmt: skip
    ck = _variant(tiny, tmp_path / "ck", key, value)
    code, err = run_cli(["export", str(ck), "--out", str(tmp_path / "x.pt")], capsys)
    assert code == 2 and needle in err and str(ck) in err, err
    assert err.strip().count("\n") == 0 and not (tmp_path / "x.pt").exists()


def test_the_shipped_model_without_a_section_is_refused_by_eval_and_export(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], run_cli: RunCli
) -> None:
    for key in ("config.objective", "config.objective.prediction", "config.train"):
        ck = _variant(DEFAULT_MODEL, tmp_path / key, key, DELETE)
        for args in (["export", str(ck), "--out", str(tmp_path / "x.pt")],
                     ["eval", "--model", str(ck), "--tasks", "reach",
                      "--json", str(tmp_path / "x.json")]):  # fmt: skip
            code, err = run_cli(args, capsys)
            assert code == 2 and key.rsplit(".", 1)[-1] in err, err
    assert not (tmp_path / "x.pt").exists() and not (tmp_path / "x.json").exists()


def test_bounded_parsing(tiny: Path, tmp_path: Path) -> None:
    deep = _variant(tiny, tmp_path / "deep", "commit", None)
    (deep / "config.json").write_text("[" * 100_000 + "]" * 100_000)
    with pytest.raises(CheckpointError, match="nested deeper than 32"):
        load_checkpoint(deep)
    big = _variant(tiny, tmp_path / "big", "instructions", ["x" * 1_100_000])
    with pytest.raises(CheckpointError, match="larger than 1,000,000 bytes"):
        load_checkpoint(big)


def test_weight_shapes_are_checked_from_the_header(tiny: Path, tmp_path: Path) -> None:
    """A config that builds other shapes than the file's fails before any tensor is read."""
    ck = _variant(tiny, tmp_path / "ck", "config.model.hidden", 32)
    w = ck / "model.safetensors"
    header_len = int.from_bytes(w.read_bytes()[:8], "little")
    raw = w.read_bytes()
    w.write_bytes(raw[: 8 + header_len] + b"\xff" * (len(raw) - 8 - header_len))  # NaN data
    with pytest.raises(
        CheckpointError, match=r"'null_lang' has shape \[1, 16\], the config builds \[1, 32\]"
    ):
        load_policy(ck)


# ------------------------------------------------------------------------------------------
# Never replace what the command did not write
# ------------------------------------------------------------------------------------------


def _hf_folder(path: Path) -> Path:
    path.mkdir()
    (path / "config.json").write_text(json.dumps({"model_type": "bert", "hidden_size": 8}))
    (path / "README.md").write_text("# a model card\n")
    (path / "pytorch_model.bin").write_bytes(b"weights")
    return path


def _other_run(path: Path, tiny: Path) -> Path:
    path.mkdir()
    write_marker(path, "run")
    (path / "log.csv").write_text("step,loss\n1,0.5\n")
    shutil.copytree(tiny, path / "last")
    (path / "last" / "training_state.json").write_text("{}")  # another run's training state
    return path


def test_export_checkpoint_never_replaces_what_it_did_not_write(
    tiny: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str], run_cli: RunCli,
    tree_bytes: Callable[[Path], dict[str, bytes]],
) -> None:  # fmt: skip
    hf, run = _hf_folder(tmp_path / "hf"), _other_run(tmp_path / "run", tiny)
    hf_before = tree_bytes(hf)
    for target in (hf, run, run / "last"):
        before = tree_bytes(target)
        for extra in ([], ["--overwrite"]):
            code, err = run_cli(["export", str(tiny), "--format", "checkpoint", "--out",
                                 str(target), *extra], capsys)  # fmt: skip
            assert code == 2 and "not replaced" in err, (target, extra, err)
            assert err.strip().count("\n") == 0
        assert tree_bytes(target) == before
    with pytest.raises(CheckpointError, match="not replaced"):
        load_policy(tiny).network.save_pretrained(hf, overwrite=True)
    assert tree_bytes(hf) == hf_before  # the Hugging Face folder, byte for byte
    assert sorted(p.name for p in tmp_path.iterdir()) == ["hf", "run"]  # no temporaries


def test_overwrite_replaces_our_own_checkpoint(
    tiny: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str], run_cli: RunCli
) -> None:
    ours = tmp_path / "ours"
    export = ["export", str(tiny), "--format", "checkpoint", "--out", str(ours)]
    assert run_cli(export, capsys)[0] == 0 and (ours / MARKER_FILE).is_file()
    code, err = run_cli(export, capsys)
    assert code == 2 and "--overwrite" in err
    assert run_cli([*export, "--overwrite"], capsys)[0] == 0
    # a checkpoint folder written before the marker: its format and its files say it is ours
    (ours / MARKER_FILE).unlink()
    assert run_cli([*export, "--overwrite"], capsys)[0] == 0
    (ours / MARKER_FILE).unlink()
    (ours / "notes.txt").write_text("mine")
    assert run_cli([*export, "--overwrite"], capsys)[0] == 2
    assert (ours / "notes.txt").read_text() == "mine"
    net = load_policy(tiny).network
    one = tmp_path / "one.safetensors"
    net.save_pretrained(one)
    with pytest.raises(CheckpointError, match="overwrite=True"):
        net.save_pretrained(one)
    net.save_pretrained(one, overwrite=True)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["one.safetensors", "ours"]


@pytest.mark.parametrize("fmt", [None, "aoti", "torchscript", "checkpoint"])
def test_export_on_a_full_disk_is_one_line_and_leaves_nothing(
    fmt: str | None, full_disk: Path, capsys: pytest.CaptureFixture[str], run_cli: RunCli
) -> None:
    """``None``: the default format (aoti where a C++ compiler is found), whose compile once
    aborted the process (SIGABRT) on a full disk; it is now refused before it compiles."""
    out = full_disk / {"torchscript": "m.pt", "checkpoint": "ck"}.get(str(fmt), "m.pt2")
    flags = [] if fmt is None else ["--format", fmt]
    code, err = run_cli(["export", "default", *flags, "--out", str(out)], capsys)
    assert code == 2 and "no space left on device" in err and str(out) in err, err
    assert err.strip().count("\n") == 0
    assert list(full_disk.iterdir()) == []


def test_convert_and_save_pretrained_on_a_full_disk(
    tiny: Path, tmp_path: Path, full_disk: Path, capsys: pytest.CaptureFixture[str],
    run_cli: RunCli,
) -> None:  # fmt: skip
    torch.save(_legacy(tiny), tmp_path / "old.pt")
    free = shutil.disk_usage(full_disk).free
    (full_disk / "filler").write_bytes(b"\0" * (free - 8192))  # what is left is 8 kB
    code, err = run_cli(["convert", str(tmp_path / "old.pt"), str(full_disk / "new")], capsys)
    assert code == 2 and "no space left on device" in err and err.strip().count("\n") == 0
    with pytest.raises(OutputError, match="no space left on device"):
        load_policy(DEFAULT_MODEL).network.save_pretrained(full_disk / "m.safetensors")
    assert [p.name for p in full_disk.iterdir()] == ["filler"]


# ------------------------------------------------------------------------------------------
# convert: legacy files of the wrong shape
# ------------------------------------------------------------------------------------------


def _legacy(tiny: Path) -> dict[str, Any]:
    ck = load_checkpoint(tiny)
    ck["format"] = "elasticflow-checkpoint-v1"
    return ck


def _set(d: dict[str, Any], key: str, value: Any) -> None:
    _edit(d, key, value)


LEGACY_CASES = [
    ("norm_stats", DELETE, "'norm_stats'"),
    ("norm_stats", [1.0, 2.0], "'norm_stats' must be a dict"),
    ("norm_stats.state_mean", "abc", "norm_stats.state_mean"),
    ("norm_stats.action_max", DELETE, "'action_max'"),
    ("ema", DELETE, "'ema'"),
    ("ema", [1, 2], "'ema' must be a non-empty dict"),
    ("ema", {"chunk_in.weight": "abc"}, "ema['chunk_in.weight'] must be a tensor"),
    ("model", "weights", "'model' must be a non-empty dict"),
    ("optimizer", {"param_groups": []}, "'optimizer' must be a dict with a dict 'state'"),
    ("optimizer", {"state": {0: []}, "param_groups": []}, "optimizer.state[0]"),
    ("rng", [1], "'rng' must be a dict"),
    ("config", [1], "'config' must be dict"),
    ("config.model", DELETE, "config.model"),
    ("control_hz", DELETE, "'control_hz'"),
    ("instructions", "reach", "'instructions' must be list"),
    ("parameters", 3, "parameters is 3, the config builds"),
    ("config.model.hidden", 48, "the config builds"),  # weights of another network
]


@pytest.mark.parametrize(("key", "value", "needle"), LEGACY_CASES)
def test_convert_refuses_a_legacy_file_of_the_wrong_shape(
    tiny: Path, tmp_path: Path, key: str, value: Any, needle: str,
    capsys: pytest.CaptureFixture[str], run_cli: RunCli,
) -> None:  # fmt: skip
    old = _legacy(tiny)
    if key in ("optimizer",):
        old["optimizer"] = value
    else:
        _set(old, key, value)
    torch.save(old, tmp_path / "old.pt")
    code, err = run_cli(["convert", str(tmp_path / "old.pt"), str(tmp_path / "new")], capsys)
    assert code == 2 and needle in err, err
    assert err.strip().count("\n") == 0
    assert sorted(p.name for p in tmp_path.iterdir()) == ["old.pt"]


def test_convert_refuses_nan_weights_and_converts_a_good_file(
    tiny: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str], run_cli: RunCli
) -> None:
    old = _legacy(tiny)
    torch.save(old, tmp_path / "good.pt")
    bad = dict(old, ema={k: v.clone() for k, v in old["ema"].items()})
    name = next(k for k, v in bad["ema"].items() if v.is_floating_point())
    bad["ema"][name].view(-1)[0] = float("nan")
    torch.save(bad, tmp_path / "nan.pt")
    code, err = run_cli(["convert", str(tmp_path / "nan.pt"), str(tmp_path / "n")], capsys)
    assert code == 2 and "NaN" in err and name in err, err
    assert not (tmp_path / "n").exists()
    code, err = run_cli(["convert", str(tmp_path / "good.pt"), str(tmp_path / "g")], capsys)
    assert code == 0, err
    assert (tmp_path / "g" / MARKER_FILE).is_file()
    load_policy(tmp_path / "g")
    code, err = run_cli(["convert", str(tmp_path / "good.pt"), str(tmp_path / "g")], capsys)
    assert code == 2 and "exists" in err
