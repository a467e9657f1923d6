"""Export to TorchScript / pt2 (``elasticflow export``) and loading without training code."""

from __future__ import annotations

import json
import platform
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest
import torch

from elasticflow.deploy import export
from elasticflow.deploy.exported import (
    DEFAULT_EXPORTED_MODEL,
    ExportedPolicy,
    ModelFileError,
    foreign_build,
)
from elasticflow.modeling.checkpoint import load_checkpoint
from elasticflow.modeling.inference import ChunkPolicy
from elasticflow.modeling.loading import DEFAULT_MODEL
from elasticflow.modeling.mlp import MLPPolicy

pytestmark = [pytest.mark.slow]

INSTRUCTIONS = [
    "press the button from the top",
    "open the drawer",
    "push the puck all the way to the goal on the table",
]


@pytest.fixture(scope="module")
def exported(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """The shipped checkpoint exported as TorchScript, and as pt2 and AOTInductor (w = 2; the
    default format of an MLP policy, ``auto``, where a C++ compiler is found)."""
    d = tmp_path_factory.mktemp("export")
    ts = export.export_model(DEFAULT_MODEL, d / "m.pt", fmt="torchscript")
    pt2 = export.export_model(DEFAULT_MODEL, d / "m.pt2", fmt="pt2", guidance_scale=2.0)
    aoti = export.export_model(DEFAULT_MODEL, d / "m_aoti.pt2", fmt="aoti", guidance_scale=2.0)
    return {"torchscript": ts, "pt2": pt2, "aoti": aoti}


def _inputs(batch: int = 3) -> tuple[np.ndarray, torch.Tensor]:
    """States near the training data (the shipped model's state mean, +- 0.3 std), so the
    actions are not all clamped to the action bounds, and a fixed noise draw."""
    stats = load_checkpoint(DEFAULT_MODEL)["norm_stats"]
    mean, std = np.asarray(stats["state_mean"]), np.asarray(stats["state_std"])
    rng = np.random.default_rng(0)
    states = (mean + 0.3 * std * rng.normal(0.0, 1.0, (batch, 39))).astype(np.float32)
    noise = torch.randn(batch, 16, 4, generator=torch.Generator().manual_seed(1))
    return states, noise


def test_metadata_travels_inside_the_file(exported: dict[str, Path]) -> None:
    ck = load_checkpoint(DEFAULT_MODEL)
    metas = {}
    for kind, path in exported.items():
        with zipfile.ZipFile(path) as z:
            name = next(n for n in z.namelist() if n.endswith("extra/elasticflow.json"))
            meta = json.loads(z.read(name))
        assert meta["format"] == export.EXPORT_FORMAT and meta["export_format"] == kind
        assert (meta["action_dim"], meta["state_dim"], meta["num_knots"]) == (4, 39, 16)
        assert (meta["t_min_s"], meta["t_max_s"], meta["control_hz"]) == (0.2, 1.0, 80.0)
        assert meta["norm_stats"] == ck["norm_stats"]
        assert len(meta["fourier"]["b_t"]) == ck["config"]["model"]["fourier_freqs"]
        assert np.allclose(meta["fourier"]["b_t"], ck["ema"]["time_emb.ff_t.freqs"].numpy())
        assert meta["language_encoder"] == "minilm" and meta["lang_dim"] == 384
        assert meta["train_commit"] == ck["commit"] and meta["train_steps"] == ck["step"]
        assert meta["objective"] == "meanflow" and meta["nfe"] == 1
        metas[kind] = meta
    assert [metas[k]["guidance_scale"] for k in ("torchscript", "pt2", "aoti")] == [1.0, 2.0, 2.0]


@pytest.mark.parametrize(
    ("kind", "w"),
    [("torchscript", 1.0), ("torchscript", 2.0), ("pt2", 2.0), ("aoti", 2.0), ("aoti", 1.0)],
)
def test_exported_actions_equal_the_eager_model(
    exported: dict[str, Path], kind: str, w: float
) -> None:
    states, noise = _inputs()
    eager = ChunkPolicy(DEFAULT_MODEL, guidance_scale=w)(states, INSTRUCTIONS, noise=noise)
    model = ExportedPolicy(exported[kind], guidance_scale=w)
    # an aoti package compiled for w = 2 runs w = 1 on the TorchScript export it carries
    fallback = (kind, w) == ("aoti", 1.0)
    assert model.backend == ("torchscript (fallback: compiled for w = 2.0)" if fallback else kind)
    knots, horizon = model.plan_batch(states, INSTRUCTIONS, noise)
    assert knots.shape == (3, 16, 4)
    np.testing.assert_allclose(knots, eager.knots, atol=1e-5, rtol=0)
    np.testing.assert_allclose(horizon, eager.horizon_s, atol=1e-6, rtol=0)
    # batch 1 through plan(): the same row as in the batch
    p = model.plan(states[1], INSTRUCTIONS[1], noise=noise[1:2])
    np.testing.assert_allclose(p.knots, eager.knots[1], atol=1e-5, rtol=0)
    # a fixed horizon is honoured
    fixed = ExportedPolicy(exported[kind], guidance_scale=w, horizon_s=0.4)
    assert fixed.plan(states[0], INSTRUCTIONS[0]).horizon_s == pytest.approx(0.4)


def _copy_zip(src: Path, dst: Path, edit: dict[str, bytes | None]) -> Path:
    """``src`` with the members whose names end with a key of ``edit`` replaced (None: left
    out)."""
    with zipfile.ZipFile(src) as zin, zipfile.ZipFile(dst, "w") as zout:
        for item in zin.infolist():
            hit = [k for k in edit if item.filename.endswith(k)]
            if not hit:
                zout.writestr(item, zin.read(item.filename))
            elif edit[hit[0]] is not None:
                zout.writestr(item, edit[hit[0]])  # type: ignore[arg-type]
    return dst


def test_aoti_falls_back_to_its_torchscript_and_old_packages_load(
    exported: dict[str, Path], tmp_path: Path
) -> None:
    """A package whose native library does not load (another CPU or torch ABI: here a
    corrupt library) runs the TorchScript export it carries, with a warning and the same
    actions; a package written before the fallback existed still loads and acts the same."""
    states, noise = _inputs()
    ref = ExportedPolicy(exported["aoti"]).plan_batch(states, INSTRUCTIONS, noise)
    with zipfile.ZipFile(exported["aoti"]) as z:
        lib = next(n for n in z.namelist() if n.endswith(".so"))
    broken = _copy_zip(exported["aoti"], tmp_path / "broken.pt2", {lib: b"\x7fELF junk"})
    with pytest.warns(RuntimeWarning, match="compiled library did not load"):
        model = ExportedPolicy(broken, trust_native=True)  # another library: not made here
    assert model.backend.startswith("torchscript (fallback")
    got = model.plan_batch(states, INSTRUCTIONS, noise)
    np.testing.assert_allclose(got[0], ref[0], atol=1e-5, rtol=0)
    with zipfile.ZipFile(exported["aoti"]) as z:
        meta_name = next(n for n in z.namelist() if n.endswith("extra/elasticflow.json"))
        meta = json.loads(z.read(meta_name))
    assert meta["machine"] == platform.machine()
    other = _copy_zip(  # compiled on another CPU architecture: not even tried
        exported["aoti"], tmp_path / "other.pt2",
        {meta_name: json.dumps({**meta, "machine": "aarch64-or-so"}).encode()},
    )  # fmt: skip
    with pytest.warns(RuntimeWarning, match="compiled for aarch64-or-so"):
        assert ExportedPolicy(other).backend.startswith("torchscript (fallback")
    assert meta["cpu_capability"] == torch.backends.cpu.get_cpu_capability()
    wider = _copy_zip(  # compiled on a CPU with wider vectors: its kernels would not run here
        exported["aoti"], tmp_path / "wider.pt2",
        {meta_name: json.dumps({**meta, "cpu_capability": "AVX512"}).encode()},
    )  # fmt: skip
    if torch.backends.cpu.get_cpu_capability() != "AVX512":
        with pytest.warns(RuntimeWarning, match="compiled for AVX512 CPUs"):
            assert ExportedPolicy(wider).backend.startswith("torchscript (fallback")
    old = _copy_zip(exported["aoti"], tmp_path / "old.pt2", {export.TORCHSCRIPT_FALLBACK: None})
    model = ExportedPolicy(old)
    assert model.backend == "aoti"
    np.testing.assert_array_equal(model.plan_batch(states, INSTRUCTIONS, noise)[0], ref[0])
    with pytest.raises(ModelFileError, match="only its guided entry point"):
        ExportedPolicy(old, guidance_scale=1.0)
    # the standard torch loader still reads the package (the fallback is not under extra/)
    from torch._inductor import aoti_load_package

    assert aoti_load_package(str(exported["aoti"])) is not None


def test_a_package_runs_its_library_only_if_shipped_made_here_or_trusted(
    exported: dict[str, Path], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A package's native library is code: it runs where this machine compiled it (the export
    recorded its digest), for the shipped package, or with ``trust_native``; any other package
    runs the TorchScript export it carries (the same actions as the TorchScript file), and one
    without that export is refused with a line saying how to trust it."""
    from elasticflow.deploy import native_code

    states, noise = _inputs()
    assert ExportedPolicy(exported["aoti"]).backend == "aoti"  # compiled by the fixture
    assert native_code.library_digest(exported["aoti"]) in native_code.trust_file().read_text()
    monkeypatch.setenv(native_code.TRUST_ENV, str(tmp_path / "empty.txt"))  # another machine
    with pytest.warns(RuntimeWarning, match="not its compiled library"):
        foreign = ExportedPolicy(exported["aoti"], guidance_scale=2.0)
    assert foreign.backend == "torchscript (fallback: the compiled library is not trusted)"
    ts = ExportedPolicy(exported["torchscript"], guidance_scale=2.0)
    np.testing.assert_array_equal(
        foreign.plan_batch(states, INSTRUCTIONS, noise)[0],
        ts.plan_batch(states, INSTRUCTIONS, noise)[0],
    )
    assert ExportedPolicy(exported["aoti"], trust_native=True).backend == "aoti"
    old = _copy_zip(exported["aoti"], tmp_path / "old.pt2", {export.TORCHSCRIPT_FALLBACK: None})
    with pytest.raises(ModelFileError, match="trust_native=True"):
        ExportedPolicy(old)
    assert native_code.trusted_because(DEFAULT_EXPORTED_MODEL, False) == "shipped"


def test_the_default_format_is_aoti_for_mlp_policies_where_a_compiler_is_found(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    """``auto`` (the default) compiles an MLP policy with AOTInductor, the fastest format that
    passes the equality tests above; a DiT policy, or a machine without a C++ compiler, gets
    TorchScript, and the reason says which."""
    import inspect

    assert inspect.signature(export.export_model).parameters["fmt"].default == "auto"
    assert export.resolve_format("auto", "mlp")[0] == "aoti"
    fmt, why = export.resolve_format("auto", "dit")
    assert fmt == "torchscript" and "dit" in why
    assert export.resolve_format("pt2", "mlp") == ("pt2", "asked for")
    monkeypatch.setenv("PATH", str(tmp_path))  # a PATH without any compiler
    monkeypatch.delenv("CXX", raising=False)
    fmt, why = export.resolve_format("auto", "mlp")
    assert fmt == "torchscript" and "no C++ compiler" in why


def test_backend_torchscript_runs_the_torchscript_inside_an_aoti_package(
    exported: dict[str, Path],
) -> None:
    """``backend="torchscript"``: an aoti package runs the TorchScript export it carries, whose
    actions are the TorchScript file's bit for bit; a pt2 file (none inside) and an unknown
    backend are refused."""
    states, noise = _inputs()
    ts = ExportedPolicy(exported["torchscript"], guidance_scale=2.0)
    forced = ExportedPolicy(exported["aoti"], guidance_scale=2.0, backend="torchscript")
    assert forced.backend == "torchscript (asked for)"
    a, ha = ts.plan_batch(states, INSTRUCTIONS, noise)
    b, hb = forced.plan_batch(states, INSTRUCTIONS, noise)
    assert np.array_equal(a, b) and np.array_equal(ha, hb)
    with pytest.raises(ModelFileError, match="no TorchScript inside"):
        ExportedPolicy(exported["pt2"], backend="torchscript")
    with pytest.raises(ModelFileError, match="backend: must be"):
        ExportedPolicy(exported["torchscript"], backend="onnx")


def test_an_aoti_package_is_rooted_at_its_own_name(exported: dict[str, Path]) -> None:
    """The archive's root folder is the file's stem, not the temporary name it was made as."""
    with zipfile.ZipFile(exported["aoti"]) as z:
        roots = {n.split("/")[0] for n in z.namelist()}
    assert roots == {"m_aoti"}, roots


def test_guidance_changes_the_actions(exported: dict[str, Path]) -> None:
    states, noise = _inputs(1)
    a = ExportedPolicy(exported["torchscript"], guidance_scale=1.0).plan(
        states[0], INSTRUCTIONS[0], noise
    )
    b = ExportedPolicy(exported["torchscript"], guidance_scale=3.0).plan(
        states[0], INSTRUCTIONS[0], noise
    )
    assert np.abs(a.knots - b.knots).max() > 1e-3


def test_instruction_embedding_is_computed_once(exported: dict[str, Path]) -> None:
    model = ExportedPolicy(exported["torchscript"])
    model.embed(INSTRUCTIONS[0])
    calls = []
    encode = model._language.encode

    def counting(texts: list[str]) -> tuple[torch.Tensor, torch.Tensor]:
        calls.append(texts)
        return encode(texts)  # type: ignore[no-any-return]

    model._language.encode = counting
    for _ in range(5):
        model.plan(np.zeros(39, np.float32), INSTRUCTIONS[0])
    model.plan(np.zeros(39, np.float32), INSTRUCTIONS[1])
    assert calls == [[INSTRUCTIONS[1]]]


def test_loading_needs_no_training_code(exported: dict[str, Path]) -> None:
    code = f"""
import sys
# The networks' own modules load with the elasticflow.modeling package (its language encoder is
# imported for the instruction); the objectives, samplers, eager inference, the exporter and
# every training module stay unloaded.
for name in ("elasticflow.modeling.objectives",
             "elasticflow.modeling.inference", "elasticflow.deploy.export",
             "elasticflow.training.train", "elasticflow.training.chunks",
             "elasticflow.training.demo_file"):
    sys.modules[name] = None  # importing any of them now raises ImportError
from elasticflow.deploy.exported import ExportedPolicy
p = ExportedPolicy({str(exported["torchscript"])!r})
plan = p.plan([0.0] * 39, "open the drawer")
print(plan.knots.shape, round(plan.horizon_s, 3))
"""
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    assert "(16, 4)" in out.stdout


def test_bad_model_files_are_clear_errors(exported: dict[str, Path], tmp_path: Path) -> None:
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"\x00not a model at all" * 100)
    with pytest.raises(ModelFileError, match="not a readable model file"):
        ExportedPolicy(junk)
    foreign = tmp_path / "foreign.pt"
    torch.save({"weights": torch.zeros(3)}, foreign)
    with pytest.raises(ModelFileError, match="not an exported ElasticFlow model"):
        ExportedPolicy(foreign)
    with pytest.raises(ModelFileError, match="elasticflow export"):
        ExportedPolicy(DEFAULT_MODEL)  # a checkpoint folder, not an export
    one_file = tmp_path / "policy.safetensors"
    MLPPolicy.from_pretrained(DEFAULT_MODEL).save_pretrained(one_file)
    with pytest.raises(ModelFileError, match="elasticflow export"):
        ExportedPolicy(one_file)  # a one-file checkpoint, not an export
    truncated = tmp_path / "truncated.pt"
    truncated.write_bytes(exported["torchscript"].read_bytes()[:200_000])
    with pytest.raises(ModelFileError):
        ExportedPolicy(truncated)
    with pytest.raises(ModelFileError, match="no file"):
        ExportedPolicy(tmp_path / "missing.pt")
    with pytest.raises(ModelFileError, match=r"horizon: 3.0 s is outside the model's range"):
        ExportedPolicy(exported["torchscript"], horizon_s=3.0)
    with pytest.raises(ModelFileError, match="only its guided entry point"):
        ExportedPolicy(exported["pt2"], guidance_scale=1.0)
    with pytest.raises(ModelFileError, match="guidance_scale"):
        ExportedPolicy(exported["torchscript"], guidance_scale=0.0)
    model = ExportedPolicy(exported["torchscript"])
    for blank in ("  ", "\u200b"):
        with pytest.raises(ValueError, match="empty instruction"):
            model.plan(np.zeros(39), blank)
    with pytest.raises(ValueError, match="state: expected 39 values, got 7"):
        model.plan(np.zeros(7), "open the drawer")


def test_export_cli(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "a" / "m.pt"
    assert export.main([str(DEFAULT_MODEL), "--out", str(out), "--format", "torchscript"]) == 0
    assert "torchscript" in capsys.readouterr().out and out.is_file()
    with pytest.raises(SystemExit) as bad:  # argparse refuses it, before any work
        export.main([str(DEFAULT_MODEL), "--out", str(out), "--guidance-scale", "-1"])
    assert bad.value.code == 2
    assert "--guidance-scale: must be > 0" in capsys.readouterr().err
    bogus = tmp_path / "bogus.pt"
    bogus.write_bytes(b"nope")
    assert export.main([str(bogus), "--out", str(tmp_path / "x.pt")]) == 2
    assert "not an ElasticFlow checkpoint" in capsys.readouterr().err
    assert not (tmp_path / "x.pt").exists()


def test_export_records_the_operating_point_it_is_given(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from elasticflow.modeling.checkpoint import load_checkpoint as read

    slim = tmp_path / "slim"
    assert export.main([str(DEFAULT_MODEL), "--out", str(slim), "--format", "checkpoint",
                        "--replan-every", "4", "--blend-steps", "2"]) == 0  # fmt: skip
    assert read(slim)["operating_point"] == {"replan_every": 4, "blend_steps": 2,
                                             "guidance_scale": 1.0}  # fmt: skip
    ts = tmp_path / "m.pt"  # an export keeps its checkpoint's, unless told
    assert export.main([str(slim), "--out", str(ts), "--format", "torchscript"]) == 0
    assert ExportedPolicy(ts).metadata["operating_point"]["replan_every"] == 4
    capsys.readouterr()
    with pytest.raises(SystemExit) as bad:  # argparse refuses it, before any work
        export.main([str(DEFAULT_MODEL), "--out", str(tmp_path / "x"), "--replan-every", "0"])
    assert bad.value.code == 2 and "--replan-every" in capsys.readouterr().err


def test_shipped_models_resolve_by_name(tmp_path: Path) -> None:
    from elasticflow.deploy.exported import ModelFileError, resolve_exported_path
    from elasticflow.modeling.loading import resolve_model_path
    from elasticflow.shipped import SHIPPED, shipped_checkpoint, shipped_export

    assert "elasticflow-multimodal" in SHIPPED
    for name in SHIPPED:
        assert resolve_exported_path(name) == shipped_export(name)
        assert resolve_model_path(name) == shipped_checkpoint(name)
        assert (shipped_checkpoint(name) / "config.json").is_file()  # type: ignore[operator]
    assert resolve_exported_path("default") == DEFAULT_EXPORTED_MODEL
    with pytest.raises(ModelFileError, match="the shipped models are default, elasticflow-mt50"):
        resolve_exported_path("elasticflow-mt5")
    with pytest.raises(FileNotFoundError, match="the shipped models are default"):
        resolve_model_path(tmp_path / "elasticflow-mt5")


def test_reports_name_the_horizon_a_model_really_runs_at() -> None:
    """``auto`` only where a horizon head chooses; the multimodal policy has none and runs at
    its range's middle, 0.6 s (models/README.md), in eval's and run's reports alike."""
    from elasticflow.deploy.exported import ExportedPolicy
    from elasticflow.modeling.inference import ChunkPolicy

    for name, want in (("default", "auto"), ("elasticflow-multimodal", 0.6)):
        assert ExportedPolicy(name).describe()["horizon_s"] == want
        assert ChunkPolicy(name).describe()["horizon_s"] == want
    fixed = ExportedPolicy("elasticflow-multimodal", horizon_s=0.4)
    assert fixed.describe()["horizon_s"] == 0.4 and "horizon=0.4" in repr(fixed)


def test_shipped_exported_default_matches_the_shipped_checkpoint() -> None:
    assert DEFAULT_EXPORTED_MODEL.is_file(), "models/ must ship the exported default policy"
    states, noise = _inputs()
    model = ExportedPolicy("default")
    # the shipped package's compiled library runs where it was compiled for (the pinned torch
    # of scripts/constraints.txt), and its TorchScript export elsewhere
    foreign = foreign_build(model.metadata)
    assert model.kind == "aoti"
    assert model.backend == "aoti" if foreign is None else model.backend.startswith("torchscript")
    eager = ChunkPolicy("default", guidance_scale=model.guidance_scale)(
        states, INSTRUCTIONS, noise=noise
    )
    knots, horizon = model.plan_batch(states, INSTRUCTIONS, noise)
    np.testing.assert_allclose(knots, eager.knots, atol=1e-5, rtol=0)
    np.testing.assert_allclose(horizon, eager.horizon_s, atol=1e-6, rtol=0)
    inside = ExportedPolicy("default", backend="torchscript")  # bit for bit the eager model's
    knots, horizon = inside.plan_batch(states, INSTRUCTIONS, noise)
    np.testing.assert_array_equal(knots, eager.knots)


def test_pt2_with_pickled_payloads_is_refused(exported: dict[str, Path], tmp_path: Path) -> None:
    """torch.export.load would unpickle such payloads (code could run): refused before torch
    reads the file, and the code never runs; the pt2 `elasticflow export` writes loads."""
    import os
    import pickle

    src = exported["pt2"]
    ExportedPolicy(src)
    with zipfile.ZipFile(src) as z:
        entries = {n: z.read(n) for n in z.namelist()}
    config_name = next(n for n in entries if n.endswith("_weights_config.json"))
    sample = next(n for n in entries if "/data/sample_inputs/" in n)
    marked = json.loads(entries[config_name])
    first = next(iter(marked["config"]))
    marked["config"][first]["use_pickle"] = True
    marker = tmp_path / "pwned"

    class Evil:
        def __reduce__(self) -> tuple[object, tuple[str]]:
            return (os.system, (f"touch {marker}",))

    cases = {
        "marked.pt2": {**entries, config_name: json.dumps(marked).encode()},
        "evil_inputs.pt2": {**entries, sample: pickle.dumps(Evil())},
        "opaque.pt2": {**entries, config_name.rsplit("/", 2)[0] + "/constants/opaque_obj_0": b""},
    }
    for name, files in cases.items():
        bad = tmp_path / name
        with zipfile.ZipFile(bad, "w") as z:
            for n, data in files.items():
                z.writestr(n, data)
        with pytest.raises(ModelFileError, match="unpickle code"):
            ExportedPolicy(bad)
        assert not marker.exists(), name
