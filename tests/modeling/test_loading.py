"""The one loader (``elasticflow.modeling.loading``): what "default" means, which network a
checkpoint builds, old checkpoints, the operating point a checkpoint records, and the shipped
recipe as the config's defaults."""

from __future__ import annotations

import ast
import json
import shutil
from dataclasses import asdict
from pathlib import Path

import pytest
import yaml

import elasticflow
from elasticflow.config import CONFIG_DIR, Config, ModelConfig, ObjectiveConfig, OperatingPoint
from elasticflow.modeling import DiTPolicy, MLPPolicy, PolicyBase, load_policy
from elasticflow.modeling.checkpoint import CheckpointError
from elasticflow.modeling.inference import ChunkPolicy
from elasticflow.modeling.loading import DEFAULT_MODEL, resolve_model_path
from elasticflow.shipped import MODELS_DIR

PACKAGE = Path(elasticflow.__file__).resolve().parent


def _copy_default(tmp_path: Path) -> Path:
    dst = tmp_path / "ck"
    shutil.copytree(DEFAULT_MODEL, dst)
    return dst


def _edit_config(folder: Path, edit: object) -> None:
    p = folder / "config.json"
    d = json.loads(p.read_text())
    edit(d)  # type: ignore[operator]
    p.write_text(json.dumps(d, indent=1))


def test_default_is_the_shipped_checkpoint_inside_the_package() -> None:
    assert resolve_model_path("default") == DEFAULT_MODEL
    assert DEFAULT_MODEL.parent == MODELS_DIR  # elasticflow/models/, what the wheel carries
    assert (DEFAULT_MODEL / "config.json").is_file()
    assert (DEFAULT_MODEL / "model.safetensors").is_file()
    with pytest.raises(FileNotFoundError, match="no checkpoint file or folder"):
        resolve_model_path("/no/such/policy")


def test_load_policy_builds_the_backbone_the_checkpoint_names() -> None:
    loaded = load_policy("default")
    assert isinstance(loaded.network, MLPPolicy) and not loaded.network.training
    assert loaded.network.backbone == "mlp" == loaded.config.model.backbone
    assert loaded.language.name == loaded.info["language_encoder"]
    assert loaded.info["weights"] == "ema" and "model" not in loaded.info
    assert loaded.operating_point == OperatingPoint(replan_every=1, blend_steps=4,
                                                    guidance_scale=1.0)  # fmt: skip


def test_from_pretrained_refuses_another_backbone() -> None:
    assert isinstance(PolicyBase.from_pretrained("default"), MLPPolicy)
    assert isinstance(MLPPolicy.from_pretrained("default"), MLPPolicy)
    with pytest.raises(TypeError, match=r"MLPPolicy \(model.backbone: mlp\)"):
        DiTPolicy.from_pretrained("default")


def test_an_old_checkpoint_still_loads(tmp_path: Path) -> None:
    """Written before the guidance scale's rename and before operating points: it loads, with
    the same guidance scale and the documented operating point."""
    ck = _copy_default(tmp_path)

    def to_old(d: dict) -> None:
        obj = d["config"]["objective"]
        obj["cfg_scale"] = obj.pop("guidance_scale")
        d.pop("operating_point")

    _edit_config(ck, to_old)
    policy = ChunkPolicy(ck)
    assert policy.config.objective.guidance_scale == 1.0
    assert policy.guidance_scale == 1.0
    assert policy.operating_point == OperatingPoint(1, 4, 1.0)

    _edit_config(ck, lambda d: d["config"]["objective"].update(guidance_scale=2.0))
    with pytest.raises(CheckpointError, match="'cfg_scale' is the old name of 'guidance_scale'"):
        load_policy(ck)


def test_the_shipped_config_stores_every_model_and_objective_field() -> None:
    """So an old checkpoint never depends on this version's defaults."""
    d = json.loads((DEFAULT_MODEL / "config.json").read_text())["config"]
    assert set(d["model"]) == {f for f in asdict(ModelConfig())}
    assert set(d["objective"]) == {f for f in asdict(ObjectiveConfig())}


def test_a_checkpoint_missing_a_model_field_is_refused(tmp_path: Path) -> None:
    ck = _copy_default(tmp_path)
    _edit_config(ck, lambda d: d["config"]["model"].pop("hidden"))
    with pytest.raises(CheckpointError, match=r"config.model lacks \['hidden'\]"):
        load_policy(ck)


@pytest.mark.parametrize(
    ("op", "needle"),
    [
        ({"replan_every": 0, "blend_steps": 4, "guidance_scale": 1.0}, "replan_every"),
        ({"replan_every": 1, "blend_steps": -1, "guidance_scale": 1.0}, "blend_steps"),
        ({"replan_every": 1, "blend_steps": 4, "guidance_scale": 0.0}, "guidance_scale"),
        ({"replan_every": 1, "blend_steps": 4}, "lacks"),
        ({"replan_every": 1, "blend_steps": 4, "guidance_scale": 1.0, "x": 1}, "unknown"),
        ({"replan_every": "1", "blend_steps": 4, "guidance_scale": 1.0}, "integer"),
    ],
)
def test_a_bad_operating_point_is_refused(op: dict, needle: str, tmp_path: Path) -> None:
    ck = _copy_default(tmp_path)
    _edit_config(ck, lambda d: d.update(operating_point=op))
    with pytest.raises(CheckpointError, match=needle):
        load_policy(ck)


def test_a_recorded_operating_point_is_the_default(tmp_path: Path) -> None:
    ck = _copy_default(tmp_path)
    op = {"replan_every": 3, "blend_steps": 2, "guidance_scale": 1.5}
    _edit_config(ck, lambda d: d.update(operating_point=op))
    policy = ChunkPolicy(ck)
    assert policy.operating_point == OperatingPoint(3, 2, 1.5)
    assert policy.guidance_scale == 1.5
    assert ChunkPolicy(ck, guidance_scale=1.0).guidance_scale == 1.0  # the argument overrides


def test_defaults_are_the_shipped_recipe() -> None:
    shipped = json.loads((DEFAULT_MODEL / "config.json").read_text())["config"]
    assert asdict(ModelConfig()) == shipped["model"]
    assert asdict(ObjectiveConfig()) == shipped["objective"]
    train = Config().train
    for key in ("steps", "batch_size", "lr", "warmup_steps", "ema_decay", "horizon"):
        assert getattr(train, key) == shipped["train"][key], key


@pytest.mark.parametrize("path", sorted(CONFIG_DIR.glob("*.yaml")), ids=lambda p: p.stem)
def test_every_builtin_config_names_its_backbone(path: Path) -> None:
    d = yaml.safe_load(path.read_text())
    assert d["model"]["backbone"] in ("mlp", "dit"), path.name


def test_networks_are_built_and_loaded_in_one_place() -> None:
    """Only the loader builds networks from a config or loads weights into them (training
    builds its fresh network through the same function, and ``--resume`` loads a checkpoint
    read by the loader's ``read_checkpoint`` into it)."""
    callers: dict[str, set[str]] = {}
    for path in PACKAGE.rglob("*.py"):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Call):
                name = getattr(node.func, "id", None) or getattr(node.func, "attr", None)
                if name in ("build_policy", "load_weights", "make_vision_encoder"):
                    callers.setdefault(name, set()).add(str(path.relative_to(PACKAGE)))
    assert callers["load_weights"] <= {"modeling/loading.py", "training/train.py"}
    assert callers["make_vision_encoder"] == {"modeling/loading.py"}
    assert callers["build_policy"] <= {"modeling/loading.py", "training/train.py"}
