"""``--model lerobot:PATH`` and LeRobot checkpoint folders, in the main environment (no lerobot):
what is refused, and how. The working paths (LeRobot's own checkpoints loaded, exported, run
and evaluated) are tested in the LeRobot environment: plugins/lerobot_policy_elasticflow/tests.
"""

from __future__ import annotations

import importlib.util
import json
from collections.abc import Callable
from pathlib import Path

import pytest
import torch
from safetensors.torch import save_file

from elasticflow.modeling.checkpoint import CheckpointError, load_checkpoint

RunCli = Callable[[list[str], pytest.CaptureFixture[str]], tuple[int, str]]
NO_PLUGIN = importlib.util.find_spec("lerobot_policy_elasticflow") is None


def _lerobot_folder(root: Path, config: dict[str, object]) -> Path:
    root.mkdir(parents=True)
    (root / "config.json").write_text(json.dumps(config))
    save_file({"model.w": torch.zeros(2)}, str(root / "model.safetensors"))
    return root


def test_another_lerobot_policy_is_named_not_loaded(tmp_path: Path) -> None:
    folder = _lerobot_folder(tmp_path / "act", {"type": "act", "chunk_size": 8})
    with pytest.raises(CheckpointError, match="LeRobot 'act' policy") as e:
        load_checkpoint(folder)
    assert f"--model lerobot:{folder}" in str(e.value)


def test_an_elasticflow_folder_without_its_record_is_refused(tmp_path: Path) -> None:
    folder = _lerobot_folder(tmp_path / "ef", {"type": "elasticflow", "checkpoint_meta": ""})
    with pytest.raises(CheckpointError, match="no checkpoint_meta"):
        load_checkpoint(folder)
    bad = _lerobot_folder(tmp_path / "bad", {"type": "elasticflow", "checkpoint_meta": "{}"})
    # the record is checked like a config.json: its format first, naming the file
    with pytest.raises(CheckpointError, match=r"bad/config.json: format is None, expected "
                       r"'elasticflow-checkpoint-v2'"):  # fmt: skip
        load_checkpoint(bad)


def test_eval_and_run_refuse_before_any_work(
    tmp_path: Path, run_cli: RunCli, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "e.json"
    code, text = run_cli(["eval", "--model", f"lerobot:{tmp_path / 'nope'}", "--tasks",
                          "reach-v3", "--episodes", "1", "--json", str(out)], capsys)  # fmt: skip
    assert code == 2 and "no LeRobot config.json" in text and not out.exists()
    folder = _lerobot_folder(tmp_path / "act", {"type": "act"})
    args = ["eval", "--model", f"lerobot:{folder}", "--tasks", "reach-v3", "--episodes", "1"]
    code, text = run_cli([*args, "--noise", "zero", "--json", str(out)], capsys)
    assert code == 2 and "draws its own noise" in text
    if NO_PLUGIN:  # the main environment: the command names the LeRobot environment
        code, text = run_cli(["eval", "--model", f"lerobot:{folder}", "--tasks", "reach-v3",
                              "--episodes", "1", "--json", str(out)], capsys)  # fmt: skip
        assert code == 2 and "scripts/lerobot-env.sh" in text and not out.exists()


@pytest.mark.mujoco
@pytest.mark.skipif(not NO_PLUGIN, reason="the plugin is installed here")
def test_run_names_the_lerobot_environment(
    tmp_path: Path, run_cli: RunCli, capsys: pytest.CaptureFixture[str]
) -> None:
    folder = _lerobot_folder(tmp_path / "act", {"type": "act"})
    code, text = run_cli(["run", "--model", f"lerobot:{folder}", "--task", "reach-v3",
                          "--seconds", "1"], capsys)  # fmt: skip
    assert code == 2 and "scripts/lerobot-env.sh" in text
