"""``ControlTick``: the Rust path of one control step (pop, clamp, jerk, log)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from elasticflow import ActionScheduler, ControlTick, McapLogger, jerk
from elasticflow.deploy.logger import read_log


def test_pops_clamps_and_measures_jerk(tmp_path: Path) -> None:
    sched = ActionScheduler(2, 64, 80.0)
    rows = np.stack([np.linspace(-1.5, 1.5, 20), np.full(20, 0.5)], axis=1).astype(np.float32)
    sched.submit(rows, 0.0)
    log = McapLogger(tmp_path / "t.mcap")
    tick = ControlTick(sched, [-1.0, -1.0], [1.0, 0.25], log)
    out = np.zeros(2, np.float32)
    sent = []
    for k in range(24):
        fresh = tick.begin(k, out)
        assert fresh == (k < 20)
        sent.append(out.copy())
        tick.log_step(k, 1_000 + k, np.full(3, k, np.float32), k == 5, 1e-4, 5e-4, 3e-5)
    log.close()
    a = np.array(sent)
    np.testing.assert_array_equal(a[:20, 0], np.clip(rows[:, 0], -1, 1))
    assert np.all(a[:, 1] == 0.25) and np.all(a[20:] == a[19])  # clamped; held on underrun
    assert (tick.ticks, tick.fresh, sched.underruns) == (24, 20, 4)
    assert tick.jerk == pytest.approx(jerk(a, 1 / 80), rel=1e-6)
    contents = read_log(tmp_path / "t.mcap")
    obs = contents.topic("/observation")
    assert len(obs) == len(contents.topic("/action")) == len(contents.topic("/timing")) == 24
    assert obs[5].data == {"step": 6, "state": [5.0, 5.0, 5.0], "success": True}
    assert contents.topic("/timing")[0].data["late_ms"] == pytest.approx(0.1)
    assert contents.topic("/action")[3].data["action"] == pytest.approx(a[3].tolist())


def test_bad_arguments() -> None:
    sched = ActionScheduler(2, 8, 80.0)
    with pytest.raises(ValueError, match="low: expected 2 values"):
        ControlTick(sched, [0.0], [1.0])
    with pytest.raises(ValueError, match="low"):
        ControlTick(sched, [2.0, 0.0], [1.0, 1.0])
    tick = ControlTick(sched, [-1.0, -1.0], [1.0, 1.0])
    with pytest.raises(ValueError, match="out"):
        tick.begin(0, np.zeros(3, np.float32))
    tick.log_step(0, 0, [float("nan")], None, 0.0, 0.0, 0.0)  # no logger: nothing is checked
    log_tick = ControlTick(sched, [-1.0, -1.0], [1.0, 1.0], None)
    assert log_tick.dim == 2
