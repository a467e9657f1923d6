"""The model knows how it is deployed: ``elasticflow eval``, ``elasticflow run`` and the
``RealtimeRunner`` default to the operating point its checkpoint or export records, a flag
overrides it, and every report states the setting it used."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from elasticflow.benchmark import evaluate
from elasticflow.benchmark.metaworld import MetaWorldRobot
from elasticflow.benchmark.run import main as run_main
from elasticflow.deploy.export import export_model
from elasticflow.deploy.exported import ExportedPolicy, foreign_build
from elasticflow.deploy.runner import RealtimeRunner
from elasticflow.modeling.loading import DEFAULT_MODEL

pytestmark = [pytest.mark.mujoco]


def _eval(tmp_path: Path, *flags: str) -> dict:
    out = tmp_path / "eval.json"
    args = ["--model", "default", "--tasks", "reach-v3", "--episodes", "1", "--workers", "1",
            "--latency-calls", "1", "--json", str(out), *flags]  # fmt: skip
    assert evaluate.main(args) == 0
    config: dict = json.loads(out.read_text())["config"]
    return config


def test_eval_defaults_to_the_models_operating_point(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    config = _eval(tmp_path)
    assert (config["replan_every"], config["blend_steps"], config["guidance_scale"]) == (1, 4, 1.0)
    assert config["command"].endswith("--replan-every 1 --blend-steps 4 --guidance-scale 1")
    assert "replan every 1 steps, blend 4 steps, w = 1" in capsys.readouterr().err


def test_eval_flags_override_the_operating_point(tmp_path: Path) -> None:
    config = _eval(tmp_path, "--replan-every", "8", "--blend-steps", "2")
    assert (config["replan_every"], config["blend_steps"], config["guidance_scale"]) == (8, 2, 1.0)
    assert config["command"].count("--replan-every") == 1


@pytest.fixture(scope="module")
def replan3_export(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The shipped policy exported with a recorded operating point of replan 3, blend 2."""
    d = tmp_path_factory.mktemp("op")
    ck = d / "ck"
    shutil.copytree(DEFAULT_MODEL, ck)
    meta = json.loads((ck / "config.json").read_text())
    meta["operating_point"] = {"replan_every": 3, "blend_steps": 2, "guidance_scale": 1.0}
    (ck / "config.json").write_text(json.dumps(meta, indent=1))
    return export_model(ck, d / "replan3.pt", fmt="torchscript")


def test_runner_defaults_to_the_exports_operating_point(replan3_export: Path) -> None:
    model = ExportedPolicy(replan3_export)
    assert (model.operating_point.replan_every, model.operating_point.blend_steps) == (3, 2)
    robot = MetaWorldRobot("reach-v3", seed=0)
    try:
        runner = RealtimeRunner(model, robot)
        assert (runner.replan_every, runner.blend_steps) == (3, 2)
        runner = RealtimeRunner(model, robot, replan_every=1, blend_steps=4)
        assert (runner.replan_every, runner.blend_steps) == (1, 4)
        shipped = RealtimeRunner("default", robot)
        assert (shipped.replan_every, shipped.blend_steps) == (1, 4)
    finally:
        robot.close()


@pytest.mark.realtime
def test_run_reports_the_setting_it_used(
    replan3_export: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    code = run_main(["--model", str(replan3_export), "--task", "reach-v3", "--seconds", "0.3"])
    assert code == 0
    assert "replan every 3, blend 2)" in capsys.readouterr().out


@pytest.mark.realtime
def test_run_runs_a_foreign_packages_library_only_with_trust_native(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """A copy of the shipped package is a file from elsewhere: ``elasticflow run`` runs the
    TorchScript export inside it, saying so, and its compiled library only with
    ``--trust-native``."""
    from elasticflow.deploy.exported import DEFAULT_EXPORTED_MODEL

    copy = tmp_path / "theirs.pt2"
    shutil.copyfile(DEFAULT_EXPORTED_MODEL, copy)
    backends, said = [], []
    for flags in ([], ["--trust-native"]):
        out = tmp_path / f"run{len(flags)}.json"
        args = ["--model", str(copy), "--task", "reach-v3", "--seconds", "0.3", "--json",
                str(out), *flags]  # fmt: skip
        assert run_main(args) == 0
        backends.append(json.loads(out.read_text())["model"]["backend"])
        said.append("warning: model:" in capsys.readouterr().err)
    assert backends[0] == "torchscript (fallback: the compiled library is not trusted)"
    if foreign_build(ExportedPolicy(copy, backend="torchscript").metadata) is None:
        assert backends[1] == "aoti" and said == [True, False]
    else:  # trusted, but compiled for another torch: the TorchScript export runs, saying why
        assert backends[1].startswith("torchscript (fallback: the compiled library did not")
