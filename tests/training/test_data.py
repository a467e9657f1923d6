"""HDF5 demonstrations, normalisation statistics and training chunks
(``elasticflow.training.demo_file``, ``elasticflow.modeling.normalization``,
``elasticflow.training.chunks``)."""

from __future__ import annotations

import json
import pickle
import warnings
from pathlib import Path
from typing import Any

import h5py
import numpy as np
import pytest
import torch
from scipy.interpolate import CubicSpline

from elasticflow import _core
from elasticflow.modeling.normalization import NormStats
from elasticflow.training import chunks
from elasticflow.training.chunks import (
    ChunkSampler,
    chunk_knots,
    collate,
    interpolate_numpy,
    window_steps,
)
from elasticflow.training.demo_file import DemoDataset

HZ = 20.0
IMG = (8, 6, 3)  # H, W, C


def make_demo(length: int, seed: int = 0, dim: int = 3, **attrs: Any) -> dict[str, Any]:
    """A demo: smooth actions [L, dim], low-dim obs, one uint8 image key, demo attrs."""
    rng = np.random.default_rng(seed)
    t = np.arange(length)[:, None] / HZ
    actions = np.sin(t * rng.uniform(0.5, 3.0, dim) + rng.uniform(0, 3, dim)).astype(np.float32)
    obs = {
        "robot0_eef_pos": rng.normal(size=(length, 3)).astype(np.float32),
        "robot0_gripper_qpos": rng.normal(size=(length, 2)).astype(np.float64),
        "object": rng.normal(size=(length, 4)).astype(np.float32),
        "agentview_image": rng.integers(0, 255, (length, *IMG), dtype=np.uint8),
    }
    return {"actions": actions, "obs": obs, "attrs": attrs}


def write_file(
    path: Path,
    demos: dict[str, dict[str, Any]],
    data_attrs: dict[str, Any] | None = None,
    masks: dict[str, list[str]] | None = None,
) -> Path:
    """Writes the robomimic layout (data/demo_i/{actions,obs/*,rewards,dones}, mask/<split>)."""
    with h5py.File(path, "w") as f:
        grp = f.create_group("data")
        total = 0
        for name, d in demos.items():
            g = grp.create_group(name)
            g.create_dataset("actions", data=d["actions"])
            for key, value in d["obs"].items():
                g.create_dataset(f"obs/{key}", data=value)
            length = len(d["actions"])
            g.create_dataset("rewards", data=np.zeros(length))
            g.create_dataset("dones", data=np.zeros(length, dtype=np.int64))
            g.attrs["num_samples"] = length
            for k, v in d["attrs"].items():
                g.attrs[k] = v
            total += length
        grp.attrs["total"] = total
        grp.attrs["env_args"] = json.dumps({"env_name": "Lift", "type": 1, "env_kwargs": {}})
        for k, v in (data_attrs or {}).items():
            grp.attrs[k] = v
        for split, names in (masks or {}).items():
            f.create_dataset(f"mask/{split}", data=np.array(names, dtype="S"))
    return path


@pytest.fixture
def demo_file(tmp_path: Path) -> Path:
    demos = {
        "demo_10": make_demo(40, seed=3, instruction="stack the cubes"),
        "demo_0": make_demo(30, seed=1, instruction="lift the cube"),
        "demo_2": make_demo(25, seed=2, instruction="lift the cube"),
    }
    return write_file(
        tmp_path / "lift.hdf5", demos, {"control_hz": HZ}, masks={"train": ["demo_0", "demo_10"]}
    )


def loaded(path: Path, **kw: Any) -> DemoDataset:
    kw.setdefault("image_keys", ["agentview_image"])
    return DemoDataset(path, **kw)


# -- loading ----------------------------------------------------------------------------------


def test_loads_the_robomimic_layout(demo_file: Path) -> None:
    ds = loaded(demo_file)
    assert [d.name for d in ds.demos] == ["demo_0", "demo_2", "demo_10"]  # natural order
    assert len(ds) == 3 and ds.num_steps == 95
    assert ds.control_hz == HZ and ds.action_dim == 3 and ds.state_dim == 9
    assert ds.instructions == ["lift the cube", "stack the cubes"]
    demo = ds.demos[0]
    assert demo.file == demo_file and demo.actions.dtype == np.float32
    assert demo.actions.shape == (30, 3)
    assert demo.obs["robot0_gripper_qpos"].dtype == np.float32  # stored float64
    img = demo.obs["agentview_image"]
    assert img.dtype == np.uint8 and img.shape == (30, *IMG)
    assert ds.image_shape == IMG
    lean = loaded(demo_file, load_images=False)
    assert "agentview_image" not in lean.demos[0].obs and lean.image_shape == IMG


def test_state_is_the_keys_concatenated_in_order(demo_file: Path) -> None:
    ds = loaded(demo_file)
    # None: every low-dim key, sorted (the image key is not one).
    assert ds.state_keys == ("object", "robot0_eef_pos", "robot0_gripper_qpos")
    raw = make_demo(30, seed=1)["obs"]
    want = np.concatenate([raw["object"], raw["robot0_eef_pos"], raw["robot0_gripper_qpos"]], 1)
    s = ds.state(0)
    assert s.dtype == np.float32 and s.shape == (30, 9)
    np.testing.assert_allclose(s, want, rtol=1e-6)
    ds2 = loaded(demo_file, state_keys=["robot0_gripper_qpos", "robot0_eef_pos"])
    assert ds2.state_dim == 5
    np.testing.assert_allclose(
        ds2.state(0), np.concatenate([raw["robot0_gripper_qpos"], raw["robot0_eef_pos"]], 1), 1e-6
    )
    assert loaded(demo_file, state_keys=[]).state(1).shape == (25, 0)


def test_instruction_precedence(tmp_path: Path) -> None:
    problem = json.dumps({"problem_name": "p", "language_instruction": "libero task"})
    demos = {
        "demo_0": make_demo(10, instruction="per demo", language_instruction="no"),
        "demo_1": make_demo(10, language_instruction=b"per demo language"),
        "demo_2": make_demo(10),
        "demo_3": make_demo(10, instruction="  "),  # blank: falls through
    }
    attrs = {"control_hz": HZ, "problem_info": problem, "instruction": "file attr"}
    ds = DemoDataset(write_file(tmp_path / "a.hdf5", demos, attrs))
    got = [d.instruction for d in ds.demos]
    assert got == ["per demo", "per demo language", "libero task", "libero task"]

    attrs = {"control_hz": HZ, "instruction": "file attr"}
    ds = DemoDataset(write_file(tmp_path / "b.hdf5", {"demo_0": make_demo(10)}, attrs))
    assert ds.demos[0].instruction == "file attr"

    bare = write_file(tmp_path / "c.hdf5", {"demo_0": make_demo(10)}, {"control_hz": HZ})
    with pytest.raises(ValueError, match=r"c\.hdf5: demo demo_0: no language instruction"):
        DemoDataset(bare)
    assert DemoDataset(bare, default_instruction="do it").instructions == ["do it"]


def test_filter_keys_select_demos(demo_file: Path) -> None:
    ds = loaded(demo_file, filter_key="train")
    assert [d.name for d in ds.demos] == ["demo_0", "demo_10"]
    with pytest.raises(ValueError, match=r"no filter key mask/valid; available filter keys: \['tr"):
        loaded(demo_file, filter_key="valid")


def test_control_rate_sources_and_conflicts(tmp_path: Path) -> None:
    demos = {"demo_0": make_demo(10, instruction="x")}
    plain = write_file(tmp_path / "plain.hdf5", demos)
    with pytest.raises(ValueError, match=r"plain\.hdf5: control rate unknown"):
        DemoDataset(plain)
    assert DemoDataset(plain, control_hz=10.0).control_hz == 10.0
    env = json.dumps({"env_name": "Lift", "env_kwargs": {"control_freq": 20}})
    robomimic = write_file(tmp_path / "rm.hdf5", demos, {"env_args": env})
    assert DemoDataset(robomimic).control_hz == 20.0
    ours = write_file(tmp_path / "ours.hdf5", demos, {"control_hz": 10.0})
    with pytest.raises(ValueError, match=r"control rates disagree"):
        DemoDataset([robomimic, ours])
    with pytest.raises(ValueError, match=r"ours\.hdf5: control rate 10\.0 Hz .* argument 20"):
        DemoDataset(ours, control_hz=20.0)


def test_directory_expands_to_its_files(tmp_path: Path) -> None:
    demos = {"demo_0": make_demo(10, instruction="x")}
    write_file(tmp_path / "b.hdf5", demos, {"control_hz": HZ})
    write_file(tmp_path / "a.h5", demos, {"control_hz": HZ})
    ds = DemoDataset(tmp_path)
    assert [p.name for p in ds.files] == ["a.h5", "b.hdf5"]
    assert len(ds) == 2


# -- normalisation ----------------------------------------------------------------------------


def test_normalisation_round_trip_and_range(demo_file: Path) -> None:
    ds = loaded(demo_file)
    stats = NormStats.from_dataset(ds)
    all_a = np.concatenate([d.actions for d in ds.demos])
    n = stats.normalize_actions(all_a)
    assert n.dtype == np.float32
    assert n.min() >= -1.0 - 1e-6 and n.max() <= 1.0 + 1e-6
    np.testing.assert_allclose(n.min(0), -1.0, atol=1e-6)
    np.testing.assert_allclose(n.max(0), 1.0, atol=1e-6)
    np.testing.assert_allclose(stats.denormalize_actions(n), all_a, atol=1e-6)
    all_s = np.concatenate([ds.state(i) for i in range(len(ds))])
    z = stats.normalize_state(all_s)
    np.testing.assert_allclose(z.mean(0), 0.0, atol=1e-5)
    np.testing.assert_allclose(z.std(0), 1.0, atol=1e-4)
    np.testing.assert_allclose(stats.denormalize_state(z), all_s, atol=1e-5)
    # JSON round trip (the statistics travel in the model's metadata).
    back = NormStats.from_dict(json.loads(json.dumps(stats.to_dict())))
    for k in ("action_min", "action_max", "state_mean", "state_std"):
        np.testing.assert_array_equal(getattr(back, k), getattr(stats, k))
    # torch tensors keep their dtype / device.
    t = stats.normalize_actions(torch.from_numpy(all_a).double())
    assert t.dtype == torch.float64
    np.testing.assert_allclose(t.numpy(), n, atol=1e-6)


def test_constant_dimensions_do_not_divide_by_zero() -> None:
    a = np.array([[0.5, 1.0, -2.0], [0.5, 3.0, -2.0], [0.5, 2.0, -2.0]], np.float32)
    s = np.array([[1.0, 7.0], [1.0, 9.0]], np.float32)
    stats = NormStats.from_arrays(a, s)
    n = stats.normalize_actions(a)
    assert np.all(np.isfinite(n))
    np.testing.assert_array_equal(n[:, [0, 2]], 0.0)
    np.testing.assert_allclose(n[:, 1], [-1.0, 1.0, 0.0])
    np.testing.assert_allclose(stats.denormalize_actions(n), a)
    z = stats.normalize_state(s)
    assert np.all(np.isfinite(z)) and np.all(z[:, 0] == 0.0)
    assert stats.state_std[0] == 0.0
    with pytest.raises(ValueError, match=r"last dimension must be 3"):
        stats.normalize_actions(np.zeros((2, 4)))
    with pytest.raises(ValueError, match=r"lack \['state_std'\]"):
        NormStats.from_dict({"action_min": [0], "action_max": [1], "state_mean": [0]})


# -- interpolation ----------------------------------------------------------------------------


def test_numpy_spline_equals_rust_and_scipy() -> None:
    rng = np.random.default_rng(5)
    values = np.cumsum(rng.normal(size=(11, 4)), axis=0).astype(np.float32)
    t = np.array([0.0, 0.01, 0.13, 0.26, 0.499, 0.5, -0.1, 0.7])
    spline = CubicSpline(np.linspace(0, 0.5, 11), values.astype(np.float64), bc_type="natural")
    ours = interpolate_numpy(values, 0.5, t)
    np.testing.assert_allclose(ours, spline(np.clip(t, 0, 0.5)), atol=1e-5)
    np.testing.assert_allclose(ours, _core.interpolate(values, 0.5, t), atol=1e-5)
    lin = interpolate_numpy(values, 0.5, t, method="linear")
    np.testing.assert_allclose(lin, _core.interpolate(values, 0.5, t, method="linear"), atol=1e-6)
    np.testing.assert_allclose(
        interpolate_numpy(values[:2], 0.5, t), _core.interpolate(values[:2], 0.5, t), atol=1e-6
    )


def test_chunk_knots_are_the_rust_spline_through_the_window() -> None:
    rng = np.random.default_rng(7)
    a = np.cumsum(rng.normal(0, 0.1, (50, 2)), axis=0).astype(np.float32)
    for horizon in (0.5, 0.37):  # on and off the 20 Hz grid
        n = window_steps(horizon, HZ)
        assert n == (10 if horizon == 0.5 else 8)
        knots = chunk_knots(a, 4, horizon, HZ, 6)
        assert knots.shape == (6, 2) and knots.dtype == np.float32
        window = a[4 : 4 + n + 1].astype(np.float64)
        spline = CubicSpline(np.arange(n + 1) / HZ, window, bc_type="natural")
        np.testing.assert_allclose(knots, spline(np.arange(6) * horizon / 5), atol=1e-5)
        np.testing.assert_allclose(chunk_knots(a, 4, horizon, HZ, 6, backend="numpy"), knots, 1e-5)
    # On the grid, the knots are ChunkResampler's samples of the window (plus the end sample):
    # a resampler at (K-1)/T Hz samples the window exactly at the knot times.
    res = _core.ChunkResampler(11, 0.5, 5 / 0.5)
    via_resampler = np.concatenate([res(a[4:15]), a[14:15]])
    np.testing.assert_allclose(chunk_knots(a, 4, 0.5, HZ, 6), via_resampler, atol=1e-6)


def test_a_linear_ramp_gives_knots_on_the_ramp() -> None:
    a = (np.arange(60, dtype=np.float32)[:, None] * np.array([[0.01, -0.02]], np.float32)).copy()
    for horizon in (1.0, 0.83):
        for method in ("cubic", "linear"):
            knots = chunk_knots(a, 3, horizon, HZ, 8, method=method)
            s = 3 + np.arange(8) * horizon / 7 * HZ  # in steps
            np.testing.assert_allclose(knots, s[:, None] * [0.01, -0.02], atol=1e-5)


def test_the_last_action_is_held_past_the_end() -> None:
    a = np.linspace(0, 1, 12, dtype=np.float32)[:, None]
    knots = chunk_knots(a, 11, 0.5, HZ, 5)  # the last step: every sample is the last action
    np.testing.assert_allclose(knots, np.ones((5, 1), np.float32), atol=1e-6)
    knots = chunk_knots(a, 8, 0.5, HZ, 5)  # window a[8..11] then 7 copies of a[11]
    window = np.concatenate([a[8:12, 0], np.full(7, a[11, 0])])
    spline = CubicSpline(np.arange(11) / HZ, window.astype(np.float64), bc_type="natural")
    np.testing.assert_allclose(knots[:, 0], spline(np.arange(5) * 0.5 / 4), atol=1e-6)


# -- the sampler --------------------------------------------------------------------------------


def test_chunk_samples_have_the_documented_shapes(demo_file: Path) -> None:
    ds = loaded(demo_file)
    stats = NormStats.from_dataset(ds)
    sampler = ChunkSampler(ds, stats, num_knots=8, horizon=0.5)
    assert len(sampler) == 95 and sampler.num_skipped == 0 and sampler.t_max == 0.5
    s = sampler[31]  # demo_2, step 1
    assert (s["demo"], s["step"]) == (1, 1) and s["instruction"] == "lift the cube"
    assert s["state"].shape == (9,) and s["state"].dtype == np.float32
    assert s["actions"].shape == (8, 3) and s["actions"].dtype == np.float32
    assert s["horizon"] == np.float32(0.5) and s["horizon"].dtype == np.float32
    assert s["images"].shape == (1, 3, 8, 6) and s["images"].dtype == np.uint8
    np.testing.assert_array_equal(
        s["images"][0], ds.demos[1].obs["agentview_image"][1].transpose(2, 0, 1)
    )
    np.testing.assert_allclose(s["state"], stats.normalize_state(ds.state(1)[1]), atol=1e-6)
    want = chunk_knots(stats.normalize_actions(ds.demos[1].actions), 1, 0.5, HZ, 8)
    np.testing.assert_array_equal(s["actions"], want)
    assert sampler[-1]["step"] == 39 and sampler.locate(94) == (2, 39)
    with pytest.raises(IndexError):
        sampler[95]
    lean = ChunkSampler(loaded(demo_file, load_images=False), stats, 8, 0.5)
    assert "images" not in lean[0]


def test_uniform_horizons_stay_in_range_and_vary(demo_file: Path) -> None:
    ds = loaded(demo_file, image_keys=[])
    sampler = ChunkSampler(ds, NormStats.from_dataset(ds), 8, (0.2, 0.8), seed=3)
    hs = np.array([sampler[i]["horizon"] for i in range(40)])
    assert hs.min() >= 0.2 and hs.max() <= 0.8 and len(np.unique(hs)) > 30
    assert ChunkSampler(ds, NormStats.from_dataset(ds), 8, [0.2, 0.8]).mode == "uniform"  # YAML
    copy = pickle.loads(pickle.dumps(sampler))  # what a spawned DataLoader worker gets
    assert len(copy) == len(sampler)
    with pytest.raises(ValueError, match=r"outside t_min\.\.t_max"):
        ChunkSampler(ds, NormStats.from_dataset(ds), 8, (0.2, 0.8), t_max=0.6)


def test_head_labels_give_uniform_chunks_the_label_mode_targets(demo_file: Path) -> None:
    """``head_labels``: the chunk's ``T`` stays a uniform draw, and every sample also carries
    the elastic label that label mode would train on (the horizon head's target)."""
    ds = loaded(demo_file, image_keys=[])
    stats = NormStats.from_dataset(ds)
    both = ChunkSampler(ds, stats, 8, (0.2, 0.8), seed=3, head_labels=True)
    label = ChunkSampler(ds, stats, 8, "label", t_min=0.2, t_max=0.8)
    assert both.mode == "uniform" and len(both) == len(label)
    np.testing.assert_array_equal(both.horizon_labels(), label.horizon_labels())
    hs = [both[i]["horizon"] for i in range(40)]
    assert len(np.unique(hs)) > 30  # still drawn, not the label
    for i in (0, 17, len(both) - 1):
        assert both[i]["horizon_label"] == label[i]["horizon"]
        assert both[i]["horizon_label"].dtype == np.float32
    assert "horizon_label" not in ChunkSampler(ds, stats, 8, (0.2, 0.8))[0]
    with pytest.raises(ValueError, match="head_labels: applies to uniform"):
        ChunkSampler(ds, stats, 8, 0.5, head_labels=True)
    with pytest.raises(ValueError, match="computed no labels"):
        ChunkSampler(ds, stats, 8, (0.2, 0.8)).horizon_labels()


def test_knots_batch_equals_the_per_sample_chunks(
    demo_file: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The batched Rust resampling (what uniform-horizon training runs) gives every sample's
    ``chunk_knots`` bit for bit: on and off the control grid, near a demo's end, across demos."""
    ds = loaded(demo_file, image_keys=[])
    sampler = ChunkSampler(ds, NormStats.from_dataset(ds), 8, (0.2, 0.8), seed=3)
    rng = np.random.default_rng(0)
    idx = np.array([0, 1, 29, 30, 54, 69, len(sampler) - 1, 12])
    hs = sampler.draw_horizons(rng, len(idx))
    hs[-1] = np.float32(0.5)  # a whole number of 20 Hz steps
    assert hs.dtype == np.float32 and hs.min() >= 0.2 and hs.max() <= 0.8
    got = sampler.knots_batch(idx, hs)
    assert got.shape == (len(idx), 8, 3) and got.dtype == np.float32
    for row, (i, h) in enumerate(zip(idx, hs, strict=True)):
        j, step = sampler._locate(int(i))
        want = chunk_knots(sampler._actions[j], step, float(h), HZ, 8)
        np.testing.assert_array_equal(got[row], want)
    monkeypatch.setattr(chunks, "_rust_interpolate_windows", None)  # the NumPy mirror
    np.testing.assert_allclose(sampler.knots_batch(idx, hs), got, atol=1e-5)
    monkeypatch.undo()
    with pytest.raises(ValueError, match=r"need B >= 1 indices and B horizons, got 2 and 1"):
        sampler.knots_batch([0, 1], [0.3])
    with pytest.raises(IndexError, match=r"out of range for 95 samples"):
        sampler.knots_batch([95], [0.3])
    with pytest.raises(ValueError, match=r"at least one control step"):
        sampler.knots_batch([0], [0.01])
    with pytest.raises(ValueError, match=r"at least one control step"):
        sampler.knots_batch([0], [float("nan")])
    label = ChunkSampler(ds, NormStats.from_dataset(ds), 6, "label", t_min=0.2, t_max=1.0)
    with pytest.raises(ValueError, match=r"label mode"):
        label.draw_horizons(rng, 3)


def test_states_and_instructions_follow_the_sample_order(demo_file: Path) -> None:
    ds = loaded(demo_file, image_keys=[])
    sampler = ChunkSampler(ds, NormStats.from_dataset(ds), 8, (0.2, 0.8))
    states, texts = sampler.states(), sampler.instructions()
    assert states.shape == (len(sampler), 9) and len(texts) == len(sampler)
    for i in (0, 24, 25, 60, len(sampler) - 1):
        s = sampler[i]
        np.testing.assert_array_equal(states[i], s["state"])
        assert texts[i] == s["instruction"]


def test_interpolate_windows_binding_names_bad_arguments() -> None:
    w = np.zeros((2, 4, 1), np.float32)
    t = np.zeros((2, 3))
    assert _core.interpolate_windows(w, [4, 2], [1.0, 0.5], t).shape == (2, 3, 1)
    with pytest.raises(TypeError, match=r"rows: expected an integer array"):
        _core.interpolate_windows(w, [4.0, 2.0], [1.0, 0.5], t)
    with pytest.raises(ValueError, match=r"rows: entry 1 is negative"):
        _core.interpolate_windows(w, [4, -2], [1.0, 0.5], t)
    with pytest.raises(ValueError, match=r"rows: row 1: need 2..=4 knots, got 5"):
        _core.interpolate_windows(w, [4, 5], [1.0, 0.5], t)
    with pytest.raises(ValueError, match=r"expected 2 entries \(the windows' batch\)"):
        _core.interpolate_windows(w, [4, 2], [1.0], t)
    with pytest.raises(ValueError, match=r"windows: expected a 3-D array"):
        _core.interpolate_windows(w[0], [4], [1.0], t[:1])
    with pytest.raises(ValueError, match=r"span_s: must be > 0"):
        _core.interpolate_windows(w, [4, 2], [1.0, 0.0], t)


def test_label_horizons_come_from_horizon_labels(demo_file: Path) -> None:
    ds = loaded(demo_file, image_keys=[])
    stats = NormStats.from_dataset(ds)
    sampler = ChunkSampler(ds, stats, 6, "label", t_min=0.2, t_max=1.0, label_tol=0.01)
    assert sampler.grid is not None
    np.testing.assert_allclose(sampler.grid, [0.2, 0.35, 0.5, 0.7, 0.85, 1.0], atol=1e-7)
    for i in range(len(ds)):
        want = _core.horizon_labels(
            stats.normalize_actions(ds.demos[i].actions), 1 / HZ, 6, sampler.grid, 0.01
        )
        np.testing.assert_array_equal(sampler.labels[i], want)
    for idx in (0, 17, 60):
        s = sampler[idx]
        assert s["horizon"] == sampler.labels[s["demo"]][s["step"]]
    custom = ChunkSampler(ds, stats, 6, "label", label_grid=[0.3, 0.1])
    assert set(np.unique(np.concatenate(list(custom.labels.values())))) <= {
        np.float32(0.1),
        np.float32(0.3),
    }
    with pytest.raises(ValueError, match=r"needs label_grid or both t_min and t_max"):
        ChunkSampler(ds, stats, 6, "label")


def test_dataloader_with_collate(demo_file: Path) -> None:
    ds = loaded(demo_file)
    sampler = ChunkSampler(ds, NormStats.from_dataset(ds), 8, (0.2, 0.6))
    loader = torch.utils.data.DataLoader(sampler, batch_size=7, shuffle=True, collate_fn=collate)
    batch = next(iter(loader))
    assert batch["state"].shape == (7, 9) and batch["state"].dtype == torch.float32
    assert batch["actions"].shape == (7, 8, 3) and batch["horizon"].shape == (7,)
    assert batch["images"].shape == (7, 1, 3, 8, 6) and batch["images"].dtype == torch.uint8
    assert batch["demo"].dtype == torch.int64 and batch["step"].shape == (7,)
    assert isinstance(batch["instruction"], list) and len(batch["instruction"]) == 7
    assert all(isinstance(x, str) for x in batch["instruction"])


# -- errors -----------------------------------------------------------------------------------


def test_short_demos_are_skipped_with_a_count_or_rejected(tmp_path: Path) -> None:
    demos = {
        "demo_0": make_demo(30, instruction="x"),
        "demo_1": make_demo(10, instruction="x"),  # 10 steps < 0.5 s * 20 Hz + 1
        "demo_2": make_demo(11, instruction="x"),  # exactly one window
    }
    ds = DemoDataset(write_file(tmp_path / "s.hdf5", demos, {"control_hz": HZ}))
    stats = NormStats.from_dataset(ds)
    with pytest.warns(UserWarning, match=r"skipped 1 of 3 demos shorter than 11 steps.*demo_1"):
        sampler = ChunkSampler(ds, stats, 8, 0.5)
    assert sampler.num_skipped == 1 and sampler.skipped[0][1] == "demo_1"
    assert len(sampler) == 41 and {sampler[i]["demo"] for i in range(41)} == {0, 2}
    with pytest.raises(ValueError, match=r"s\.hdf5: demo demo_1: 10 steps, shorter than one chunk"):
        ChunkSampler(ds, stats, 8, 0.5, short_demos="error")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        with pytest.raises(ValueError, match=r"every demo is shorter"):
            ChunkSampler(ds, stats, 8, 5.0)


def test_missing_keys_are_named_with_what_is_available(tmp_path: Path, demo_file: Path) -> None:
    with pytest.raises(ValueError, match=r"demo demo_0: obs key 'wrist' missing; available obs ke"):
        loaded(demo_file, state_keys=["wrist"])
    with pytest.raises(ValueError, match=r"'agentview_image', 'object', 'robot0_eef_pos'"):
        loaded(demo_file, image_keys=["eye_in_hand_image"])
    with h5py.File(tmp_path / "nodata.hdf5", "w") as f:
        f.create_group("demos")
    with pytest.raises(ValueError, match=r"nodata\.hdf5: no 'data' group.*\['demos'\]"):
        DemoDataset(tmp_path / "nodata.hdf5", control_hz=HZ)
    with h5py.File(tmp_path / "noact.hdf5", "w") as f:
        f.create_dataset("data/demo_0/obs/x", data=np.zeros((3, 2)))
    with pytest.raises(ValueError, match=r"noact\.hdf5: demo demo_0: no 'actions'.*\['obs'\]"):
        DemoDataset(tmp_path / "noact.hdf5", control_hz=HZ)
    with pytest.raises(FileNotFoundError, match=r"absent\.hdf5"):
        DemoDataset(tmp_path / "absent.hdf5")


def test_truncated_file_names_the_file(demo_file: Path, tmp_path: Path) -> None:
    raw = demo_file.read_bytes()
    for cut in (len(raw) // 2, 100):
        bad = tmp_path / f"cut{cut}.hdf5"
        bad.write_bytes(raw[:cut])
        with pytest.raises(ValueError, match=rf"cut{cut}\.hdf5: .*(truncated|corrupt)"):
            loaded(bad)
    # Same length, second half overwritten: h5py's KeyError / RuntimeError become ValueErrors.
    damaged = tmp_path / "damaged.hdf5"
    damaged.write_bytes(raw[: len(raw) // 2] + b"\xff" * (len(raw) - len(raw) // 2))
    with pytest.raises(ValueError, match=r"damaged\.hdf5: .*(truncated|corrupt)"):
        loaded(damaged)


def test_non_finite_values_name_file_demo_and_step(tmp_path: Path) -> None:
    d = make_demo(20, instruction="x")
    d["actions"][7, 1] = np.nan
    d["actions"][9, 0] = np.inf
    path = write_file(
        tmp_path / "nan.hdf5",
        {"demo_0": make_demo(20, instruction="x"), "demo_1": d},
        {"control_hz": HZ},
    )
    with pytest.raises(
        ValueError, match=r"nan\.hdf5: demo demo_1: actions .*NaN/inf, first at step 7 \(2 bad"
    ):
        DemoDataset(path)
    d = make_demo(20, instruction="x")
    d["obs"]["object"][4, 0] = np.nan
    path = write_file(tmp_path / "nans.hdf5", {"demo_0": d}, {"control_hz": HZ})
    with pytest.raises(ValueError, match=r"demo demo_0: state obs/object .*first at step 4"):
        DemoDataset(path)
    DemoDataset(path, state_keys=["robot0_eef_pos"])  # the bad key is not used


def test_inconsistent_shapes_are_errors(tmp_path: Path) -> None:
    a = write_file(
        tmp_path / "a.hdf5", {"demo_0": make_demo(10, instruction="x")}, {"control_hz": HZ}
    )
    b = write_file(
        tmp_path / "b.hdf5", {"demo_0": make_demo(10, dim=4, instruction="x")}, {"control_hz": HZ}
    )
    with pytest.raises(
        ValueError, match=r"b\.hdf5: demo demo_0: action dimension 4 differs from 3"
    ):
        DemoDataset([a, b])
    d = make_demo(10, instruction="x")
    d["obs"]["object"] = d["obs"]["object"][:8]
    c = write_file(tmp_path / "c.hdf5", {"demo_0": d}, {"control_hz": HZ})
    with pytest.raises(ValueError, match=r"c\.hdf5: demo demo_0: obs/object has 8 steps but"):
        DemoDataset(c)
    with h5py.File(c, "a") as f:
        del f["data/demo_0/obs/object"]
        f["data/demo_0"].attrs["num_samples"] = 12
    with pytest.raises(ValueError, match=r"num_samples'\] = 12 but actions has 10 rows"):
        DemoDataset(c)


def test_module_uses_the_rust_interpolation() -> None:
    assert chunks._rust_interpolate is _core.interpolate
    assert chunks._rust_interpolate_windows is _core.interpolate_windows
