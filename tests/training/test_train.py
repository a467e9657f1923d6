"""The training CLI end to end, configs, checkpoints, resume, and DDP gradient sync."""

from __future__ import annotations

import csv
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from elasticflow.config import ModelConfig, load_config
from elasticflow.modeling.checkpoint import load_checkpoint
from elasticflow.modeling.dit import DiTPolicy
from elasticflow.training.train import train

ROOT = Path(__file__).resolve().parents[2]
DIMS = ["model.action_dim=3", "model.state_dim=5"]


def cli(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "elasticflow.cli", "train", *args],
        capture_output=True,
        text=True,
        timeout=600,
    )


def rows(path: Path) -> list[dict[str, str]]:
    with open(path) as f:
        return list(csv.DictReader(f))


@pytest.mark.slow
def test_cli_trains_logs_checkpoints_and_resumes(demo_file: Path, tmp_path: Path) -> None:
    out = tmp_path / "run"
    common = ["--config", "tiny", *DIMS, f"train.data=[{demo_file}]", f"train.out_dir={out}",
              "train.ckpt_every=10"]  # fmt: skip
    r = cli(*common, "--no-progress")
    assert r.returncode == 0, r.stdout + r.stderr
    assert "trained 30 steps" in r.stdout
    assert "Warning" not in r.stderr, r.stderr  # torch's jit deprecation is not the user's
    log = rows(out / "log.csv")
    assert [int(x["step"]) for x in log] == [5, 10, 15, 20, 25, 30]
    assert all(float(x["steps_per_s"]) > 0 for x in log)
    assert {p.name for p in out.iterdir() if p.is_dir()} == {
        "ckpt_0000010", "ckpt_0000020", "ckpt_0000030", "last"
    }  # fmt: skip
    assert {p.name for p in (out / "last").iterdir()} == {
        "model.safetensors", "config.json", "training_state.safetensors", "training_state.json",
        ".elasticflow",  # the checkpoint's marker (outputs.MARKER_FILE)
    }  # fmt: skip
    assert (out / ".elasticflow").is_file() and (out / ".elasticflow.lock").is_file()
    ck = load_checkpoint(out / "last")
    assert ck["step"] == 30 and ck["control_hz"] == 20.0
    assert set(ck["norm_stats"]) >= {"action_min", "action_max", "state_mean", "state_std"}
    assert len(ck["instructions"]) == 3
    # EMA weights differ from the raw weights after training.
    diff = [(ck["ema"][k] - v).abs().max() for k, v in ck["model"].items() if v.is_floating_point()]
    assert max(float(d) for d in diff) > 0
    # Resume to 40 steps: continues from step 30.
    r = cli(*common, "train.steps=40", "--resume", "--no-progress")
    assert r.returncode == 0, r.stdout + r.stderr
    assert [int(x["step"]) for x in rows(out / "log.csv")][-2:] == [35, 40]
    assert load_checkpoint(out / "last")["step"] == 40


@pytest.mark.slow
def test_loss_falls_and_progress_bar_is_shown(demo_file: Path, tmp_path: Path) -> None:
    out = tmp_path / "run"
    r = cli(
        "--config", "tiny", *DIMS, f"train.data=[{demo_file}]", f"train.out_dir={out}",
        "train.steps=150", "train.log_every=25", "train.ckpt_every=150", "train.batch_size=32",
    )  # fmt: skip
    assert r.returncode == 0, r.stdout + r.stderr
    assert "steps_s=" in r.stderr  # tqdm progress bar with loss and steps/s
    log = rows(out / "log.csv")
    assert float(log[-1]["mse"]) < 0.6 * float(log[0]["mse"])


@pytest.mark.slow
@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["model.hidden=33"], "model.hidden: 33 must be divisible by model.heads=2"),
        (["model.nope=1"], "model: unknown key(s) ['nope']"),
        (["train.steps=abc"], "train.steps: expected an integer"),
        (["model.action_dim=7"], "model.action_dim=7 but the data has 3-D actions"),
        (["train.horizon=9.0"], "train.horizon: 9.0 s is outside"),
    ],
)
def test_bad_configs_exit_cleanly(
    demo_file: Path, tmp_path: Path, args: list[str], message: str
) -> None:
    base = ["--config", "tiny", *DIMS, f"train.data=[{demo_file}]", f"train.out_dir={tmp_path}"]
    r = cli(*base, *args, "--no-progress")
    assert r.returncode == 2
    assert message in r.stderr
    assert "Traceback" not in r.stdout + r.stderr


@pytest.mark.slow
def test_missing_data_and_unknown_config(tmp_path: Path) -> None:
    r = cli("--config", "tiny", "train.data=[/no/such/file.hdf5]", "--no-progress")
    assert r.returncode == 2 and "/no/such/file.hdf5" in r.stderr
    r = cli("--config", "no-such-config")
    assert r.returncode == 2 and "no built-in config" in r.stderr


def test_builtin_configs_load_and_paper_size_is_about_150m() -> None:
    for name in ("tiny", "paper", "metaworld", "metaworld-dit"):
        load_config(name)
    # The shipped Meta-World recipe is the MLP backbone; the recipe before it the DiT.
    assert load_config("metaworld").model.backbone == "mlp"
    assert load_config("metaworld-dit").model.backbone == "dit"
    cfg = load_config("paper")
    with torch.device("meta"):
        model = DiTPolicy(cfg.model, lang_dim=384)
    n = model.num_parameters()
    assert 130e6 < n < 170e6, n
    tiny = DiTPolicy(load_config("tiny").model, lang_dim=32)
    assert tiny.num_parameters() < 1e6


def test_python_api_returns_the_trained_model(demo_file: Path, tmp_path: Path) -> None:
    cfg = load_config("tiny", [*DIMS, f"train.data=[{demo_file}]", f"train.out_dir={tmp_path}"])
    result = train(cfg, progress=False)
    assert result.steps == 30 and result.checkpoint is not None
    assert isinstance(result.model.cfg, ModelConfig)


@pytest.mark.slow
def test_torchrun_ddp_synchronises_gradients_on_the_jvp_path(
    demo_file: Path, tmp_path: Path
) -> None:
    """Two gloo processes see different batches; with the all-reduce their parameters stay
    identical, without it they drift apart."""
    torchrun = str(Path(sys.executable).parent / "torchrun")
    results = {}
    for sync in (1, 0):
        out = tmp_path / f"sync{sync}"
        env = dict(os.environ, OMP_NUM_THREADS="1")
        r = subprocess.run(
            [torchrun, "--nproc_per_node", "2", "--master_port", str(29511 + sync),
             str(Path(__file__).with_name("ddp_worker.py")), str(demo_file), str(out), str(sync)],
            capture_output=True, text=True, timeout=600, env=env,
        )  # fmt: skip
        assert r.returncode == 0, r.stdout + r.stderr
        p0 = torch.load(out / "rank0.pt", weights_only=True)
        p1 = torch.load(out / "rank1.pt", weights_only=True)
        results[sync] = float((p0 - p1).abs().max())
    assert results[1] == 0.0, results
    assert results[0] > 1e-4, results


def test_compiled_training_follows_the_eager_run(demo_file: Path, tmp_path: Path) -> None:
    """``train.compile=true`` compiles the network under the JVP and trains the same model."""
    common = [
        *DIMS, f"train.data=[{demo_file}]", "model.backbone=mlp", "objective.kind=meanflow",
        "objective.prediction=x", "model.fourier_sigma=1", "train.steps=6", "train.log_every=1",
        "train.ckpt_every=6",
    ]  # fmt: skip
    losses = {}
    for flag in (False, True):
        out = tmp_path / f"compile-{flag}"
        cfg = load_config("tiny", [*common, f"train.compile={str(flag).lower()}",
                                   f"train.out_dir={out}"])  # fmt: skip
        result = train(cfg, progress=False)
        assert result.steps == 6
        losses[flag] = [float(r["loss"]) for r in rows(out / "log.csv")]
    assert len(losses[True]) == 6
    assert losses[True] == pytest.approx(losses[False], rel=1e-3, abs=1e-5)


def test_uniform_horizon_batches_are_resampled_per_batch(demo_file: Path, tmp_path: Path) -> None:
    """Uniform-horizon training takes the precomputed path: each batch draws its horizons and
    its knots are those horizons' chunks (:meth:`ChunkSampler.knots_batch`), the same batches
    again for the same seed and epoch (what a resumed run sees)."""
    from elasticflow.modeling.language import make_language_encoder
    from elasticflow.training.chunks import chunk_knots
    from elasticflow.training.train import PrecomputedBatches, make_dataset

    over = [*DIMS, f"train.data=[{demo_file}]", f"train.out_dir={tmp_path}"]
    cfg = load_config("tiny", [*over, "train.horizon=uniform"])
    _, _, sampler = make_dataset(cfg)
    assert sampler.mode == "uniform"
    language = make_language_encoder(cfg.model.language_encoder)
    first = next(iter(PrecomputedBatches(sampler, language, 8, seed=5, start_epoch=2)))
    again = next(iter(PrecomputedBatches(sampler, language, 8, seed=5, start_epoch=2)))
    torch.testing.assert_close(first["actions"], again["actions"], rtol=0, atol=0)
    h = first["horizon"]
    assert h.shape == (8,) and len(set(h.tolist())) == 8
    assert cfg.model.t_min <= float(h.min()) and float(h.max()) <= cfg.model.t_max
    states = torch.from_numpy(sampler.states())
    for row in range(8):
        i = int(torch.nonzero((states == first["state"][row]).all(dim=1))[0, 0])
        j, step = sampler._locate(i)
        want = chunk_knots(sampler._actions[j], step, float(h[row]), sampler.control_hz,
                           cfg.model.num_knots)  # fmt: skip
        torch.testing.assert_close(first["actions"][row], torch.from_numpy(want), rtol=0, atol=0)
    result = train(cfg, progress=False)
    assert result.steps == 30 and torch.isfinite(torch.tensor(result.final_loss))


def test_head_labels_train_the_head_on_labels_beside_uniform_chunks(
    demo_file: Path, tmp_path: Path
) -> None:
    """``train.head_labels``: batches carry the label-mode targets, the head's loss is logged
    (0 without it), and the trained policy chooses its horizon at run time."""
    from elasticflow.deploy.export import export_metadata
    from elasticflow.modeling.inference import ChunkPolicy
    from elasticflow.modeling.language import make_language_encoder
    from elasticflow.modeling.loading import load_policy
    from elasticflow.training.train import PrecomputedBatches, make_dataset

    over = [*DIMS, f"train.data=[{demo_file}]", "train.horizon=uniform"]
    with pytest.raises(ValueError, match=r"head_labels: applies to train\.horizon 'uniform'"):
        load_config("tiny", [*DIMS, "train.head_labels=true"]).validate()
    cfg = load_config("tiny", [*over, "train.head_labels=true", f"train.out_dir={tmp_path / 'h'}"])
    assert cfg.train.elastic_horizon
    _, _, sampler = make_dataset(cfg)
    language = make_language_encoder(cfg.model.language_encoder)
    batch = next(iter(PrecomputedBatches(sampler, language, 8, seed=5)))
    states = torch.from_numpy(sampler.states())
    labels = sampler.horizon_labels()
    for row in range(8):
        i = int(torch.nonzero((states == batch["state"][row]).all(dim=1))[0, 0])
        assert float(batch["horizon_label"][row]) == float(labels[i])
    train(cfg, progress=False)
    logged = [float(r["horizon_loss"]) for r in rows(tmp_path / "h" / "log.csv")]
    assert logged and min(logged) > 0
    plain = load_config("tiny", [*over, f"train.out_dir={tmp_path / 'u'}"])
    train(plain, progress=False)
    assert all(float(r["horizon_loss"]) == 0 for r in rows(tmp_path / "u" / "log.csv"))
    assert ChunkPolicy(tmp_path / "h" / "last").elastic
    assert not ChunkPolicy(tmp_path / "u" / "last").elastic
    for name, elastic in (("h", True), ("u", False)):
        meta = export_metadata(load_policy(tmp_path / name / "last"), "torchscript", 1.0, 1)
        assert meta["elastic_horizon"] is elastic  # what the exported model tells the runner
