"""Bad settings to ``elasticflow train`` never crash, overwrite an earlier run or show a
traceback.

CLI cases assert exit code 2, a message naming the setting or file and no traceback; data-loss
cases assert that what was there is byte-for-byte unchanged.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import pytest

# ---------------------------------------------------------------------------------------------
# Commands: exit 2, the argument named, no traceback, nothing run
# ---------------------------------------------------------------------------------------------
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
    overrides: list[str],
    needle: str,
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    run_cli: Callable[..., tuple[int, str]],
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
    assert load_config("tiny", ["objective.guidance_scale=2e0"]).objective.guidance_scale == 2.0


def test_train_refuses_duplicate_yaml_sections(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], run_cli: Callable[..., tuple[int, str]]
) -> None:
    cfg = tmp_path / "dup.yaml"
    cfg.write_text("model:\n  hidden: 32\ntrain:\n  steps: 2\nmodel:\n  depth: 1\n")
    code, err = run_cli(["train", "--config", str(cfg)], capsys)
    assert code == 2 and "duplicate key 'model' on line 5 (first on line 1)" in err, err


def test_an_unknown_key_names_the_file_or_the_override_it_came_from(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], run_cli: Callable[..., tuple[int, str]]
) -> None:
    cfg = tmp_path / "bad.yaml"
    cfg.write_text("train:\n  stpes: 3\n")
    code, err = run_cli(["train", "--config", str(cfg)], capsys)
    assert code == 2 and f"config: {cfg}: train: unknown key(s) ['stpes']" in err, err
    assert len(err.strip().splitlines()) == 1
    code, err = run_cli(["train", "--config", "tiny", "train.stpes=3"], capsys)
    assert code == 2 and "override train.stpes: train: unknown key(s) ['stpes']" in err, err
    cfg.write_text("trian:\n  steps: 3\n")
    code, err = run_cli(["train", "--config", str(cfg)], capsys)
    assert code == 2 and f"config: {cfg}: unknown section 'trian'" in err, err
    # an old key name (objective.cfg_scale) is still a key, in a file as on the command line
    from elasticflow.config import load_config

    cfg.write_text("objective:\n  cfg_scale: 2.0\n")
    assert load_config(cfg).objective.guidance_scale == 2.0


def test_a_billion_laughs_config_is_refused_before_it_expands(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], run_cli: Callable[..., tuple[int, str]]
) -> None:
    """Nine levels of nine aliases: 486 bytes that expand to 9^9 (387 million) strings."""
    doc = "l0: &l0 [lol, lol, lol, lol, lol, lol, lol, lol, lol]\n"
    doc += "".join(f"l{i}: &l{i} [{', '.join([f'*l{i - 1}'] * 9)}]\n" for i in range(1, 9))
    cfg = tmp_path / "laughs.yaml"
    cfg.write_text(doc)
    code, err = run_cli(["train", "--config", str(cfg)], capsys)
    assert code == 2 and f"config: {cfg} is not valid YAML: expands to more than 100000" in err
    # an alias a config may really use (the same key list twice) still loads
    from elasticflow.config import load_config

    cfg.write_text("train:\n  state_keys: &k [state]\n  image_keys: *k\n")
    assert load_config(cfg).train.image_keys == ["state"]


def test_a_baselines_objective_takes_its_own_prediction() -> None:
    """``objective.prediction`` defaults to the kind's own, in code as in the shipped configs:
    switching a recipe's kind to a baseline needs no second override."""
    from elasticflow.config import CONFIG_DIR, ObjectiveConfig, load_config

    own = {"meanflow": "x", "imf": "x", "cfm": "x", "regression": "u", "diffusion": "u"}
    for kind, prediction in own.items():
        assert ObjectiveConfig(kind=kind).prediction == prediction  # type: ignore[arg-type]
        extra = ["model.guidance_input=true"] if kind == "imf" else []
        for cfg in sorted(CONFIG_DIR.glob("*.yaml")):
            loaded = load_config(cfg, [f"objective.kind={kind}", *extra]).objective
            assert loaded.prediction in ("u", "x"), cfg
    for cfg in ("metaworld", "libero-state"):
        assert load_config(cfg, ["objective.kind=regression"]).objective.prediction == "u"
        assert load_config(cfg).objective.prediction == "x"  # the recipe is unchanged
    with pytest.raises(ValueError, match=r"'x' applies to meanflow, imf and cfm, not 'diffusion'"):
        load_config("tiny", ["objective.kind=diffusion", "objective.prediction=x"])


def test_train_never_overwrites_an_earlier_run(
    tmp_path: Path,
    demo_file: Path,
    capsys: pytest.CaptureFixture[str],
    run_cli: Callable[..., tuple[int, str]],
    tree_bytes: Callable[[Path], dict[str, bytes]],
) -> None:
    out = tmp_path / "run"
    base = ["train", "--config", "tiny", f"train.data=[{demo_file}]", f"train.out_dir={out}",
            "train.steps=2", "model.language_encoder=hash:32", "model.state_dim=5",
            "model.action_dim=3", "--no-progress"]  # fmt: skip
    code, err = run_cli(base, capsys)
    assert code == 0, err
    before = tree_bytes(out)
    code, err = run_cli(base, capsys)
    assert code == 2 and "--resume" in err and "--overwrite" in err, err
    assert tree_bytes(out) == before
    code, err = run_cli([*base, "--overwrite", "--resume"], capsys)
    assert code == 2 and "--overwrite" in err
    assert tree_bytes(out) == before
    (out / "notes.txt").write_text("mine")
    code, err = run_cli(["train.steps=1" if a == "train.steps=2" else a for a in base]
                        + ["--overwrite"], capsys)  # fmt: skip
    assert code == 0, err
    assert (out / "notes.txt").read_text() == "mine"  # only the run's own files are replaced
    assert (out / "last" / "model.safetensors").exists()
    assert "steps: 1" in (out / "config.yaml").read_text()
